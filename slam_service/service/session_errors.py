"""Why the session manager cannot do what was asked: :class:`SessionError` and its kinds.

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

from slam_service.service.store import NotFoundError


class SessionError(Exception):
    """The manager cannot do what was asked for a session; the message names the session and the reason."""


class CapacityError(SessionError):
    """Every live session is busy and the cap is reached (retry later)."""


class FrameOrderError(SessionError):
    """A frame's seq is below the last one stored: frames are processed in seq order."""


class SessionFailedError(SessionError):
    """The session's worker kept dying; the session is marked failed."""


class ServiceStoppingError(SessionError):
    """The service is stopping: a dead worker is not restarted (what waited for it resumes at the next
    start)."""


class SessionDeletedError(NotFoundError):
    """The session is being deleted (``session_deleted``): no worker starts for it again, so a caller still
    running for it (a batch upload, a frame hand-over) stops instead of reopening it."""
