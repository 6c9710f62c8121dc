"""Fixtures shared by test modules of several packages (import them as ``tests.support.<module>``)."""
