"""The errors of a ``SessionEngine`` (``engine.py``), apart so that every service module can raise them."""

from __future__ import annotations


class EngineError(Exception):
    """An engine cannot do what was asked; the message names the session, field or worker."""


class EngineTimeout(EngineError):
    """A request to the engine got no answer within its timeout."""


class WorkerDied(EngineError):
    """The engine's worker is gone (killed, crashed or closed); its session is restorable."""
