"""The errors of a ``SessionEngine`` (``engine.py``), apart so that every service module can raise them."""

from __future__ import annotations


class EngineError(Exception):
    """An engine cannot do what was asked; the message names the session, field or worker."""


class EngineTimeout(EngineError):
    """A request to the engine got no answer within its timeout."""


class WorkerDied(EngineError):
    """The engine's worker is gone (killed, crashed or closed); its session is restorable."""


START_MAP_REFUSED = "the start map does not fit"
"""What a worker's open error says when the session's start map (``setup.map_id``) cannot be taken: the
session can never run, so the manager marks it failed (``sessions.SessionManager``)."""
