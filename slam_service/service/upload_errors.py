"""Why an upload cannot become a session: :class:`UploadError` with a google.rpc code.

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

from typing import Final

# google.rpc.Code values (api.schemas.RpcCode; this layer does not import the API).
CANCELLED: Final = 1
INVALID_ARGUMENT: Final = 3
DEADLINE_EXCEEDED: Final = 4
FAILED_PRECONDITION: Final = 9
ABORTED: Final = 10
INTERNAL: Final = 13


class UploadError(Exception):
    """An upload that cannot become a session: ``code`` (google.rpc.Code) and a message naming what was
    wrong (the archive member, the field, the limit)."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
