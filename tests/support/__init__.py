"""Test helpers shared by several test packages (import as ``tests.support.<module>``)."""
