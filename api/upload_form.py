"""The body of ``POST /v1/uploads``, read as it streams in (``api.routes_uploads``): a ``multipart/form-data``
parser whose ``archive`` part is spooled to a file (hashed on the way, never held in memory) and whose small
parts stay in memory within their limits; the route's own body limit; and the archive kind by its first
bytes. Every problem of the form is collected as one 422.
"""

from __future__ import annotations

import asyncio
import hashlib
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import IO, Any, Final

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header

from api.problems import ApiError

_FIELDS: Final = {
    "sensor": 64,
    "format": 64,
    "odometry": 8,
    "gps": 8,
    "camera": 1024 * 1024,
}  # in-memory parts and their limits
_MAX_HEADER_BYTES: Final = 8 * 1024
_MAX_PARTS: Final = 16
_FLUSH_BYTES: Final = 1024 * 1024
_HEAD_BYTES: Final = 512


# ------------------------------------------------------------------------------ streaming multipart
@dataclass
class _Part:
    name: str = ""
    filename: str | None = None
    data: bytearray = field(default_factory=bytearray)
    target: str = "drop"  # "archive" (spooled), "field" (in memory) or "drop"


class UploadForm:
    """A streaming ``multipart/form-data`` reader for uploads: the ``archive`` part goes to a file (in
    ``_FLUSH_BYTES`` writes from a worker thread, hashed on the way), the small parts stay in memory within
    their limits; every problem is collected as a 422 item."""

    def __init__(self, boundary: bytes, spool: IO[bytes]) -> None:
        self.fields: dict[str, bytes] = {}
        self.has_archive = False
        self.archive_filename: str | None = None
        self.archive_bytes = 0
        self.archive_head = bytearray()
        self.errors: list[dict[str, Any]] = []
        self._spool = spool
        self._sha = hashlib.sha256()
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._seen: set[str] = set()
        self._parts = 0
        self._part = _Part()
        self._header_name = b""
        self._header_value = b""
        self._disposition = b""
        self._header_bytes = 0
        self._ended = False
        self._parser = MultipartParser(
            boundary,
            {
                "on_part_begin": self._on_part_begin,
                "on_part_data": self._on_part_data,
                "on_part_end": self._on_part_end,
                "on_header_field": self._on_header_field,
                "on_header_value": self._on_header_value,
                "on_header_end": self._on_header_end,
                "on_headers_finished": self._on_headers_finished,
                "on_end": self._on_end,
            },
        )

    @property
    def archive_sha256(self) -> str:
        return self._sha.hexdigest()

    def _error(self, name: str, msg: str) -> None:
        self.errors.append({"loc": ["body", name], "msg": msg})

    # -- callbacks (synchronous, on the event loop: they only move bytes) ----------------------------------
    def _on_part_begin(self) -> None:
        self._part = _Part()
        self._disposition = b""
        self._header_bytes = 0
        self._parts += 1
        if self._parts > _MAX_PARTS:
            raise ApiError.unprocessable(f"more than {_MAX_PARTS} parts in the upload form")

    def _on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_name += data[start:end]
        self._count_header(end - start)

    def _on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]
        self._count_header(end - start)

    def _count_header(self, n: int) -> None:
        self._header_bytes += n
        if self._header_bytes > _MAX_HEADER_BYTES:
            raise ApiError.unprocessable(f"a part's headers are longer than {_MAX_HEADER_BYTES} bytes")

    def _on_header_end(self) -> None:
        if self._header_name.lower() == b"content-disposition":
            self._disposition = self._header_value
        self._header_name, self._header_value = b"", b""

    def _on_headers_finished(self) -> None:
        _, options = parse_options_header(self._disposition)
        raw_name = options.get(b"name")
        if raw_name is None:
            self._error("(part)", "a part has no name in its Content-Disposition header")
            return
        name = raw_name.decode("utf-8", "replace")
        raw_filename = options.get(b"filename")
        self._part.name = name
        self._part.filename = None if raw_filename is None else raw_filename.decode("utf-8", "replace")
        if name in self._seen:
            self._error(name, f"part {name!r} is given more than once")
        elif name == "archive":
            self._part.target = "archive"
            self.has_archive = True
            self.archive_filename = self._part.filename
        elif name in _FIELDS:
            self._part.target = "field"
        else:
            self._error(
                name,
                f"unknown part {name!r}: an upload takes archive (file), sensor, format, odometry, gps and camera (file)",
            )
        self._seen.add(name)

    def _on_part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        part = self._part
        if part.target == "archive":
            if len(self.archive_head) < _HEAD_BYTES:
                self.archive_head += chunk[: _HEAD_BYTES - len(self.archive_head)]
            self.archive_bytes += len(chunk)
            self._pending.append(chunk)
            self._pending_bytes += len(chunk)
        elif part.target == "field":
            limit = _FIELDS[part.name]
            if len(part.data) + len(chunk) > limit:
                self._error(part.name, f"part {part.name!r} is larger than {limit} bytes")
                part.target = "drop"
                part.data.clear()
            else:
                part.data += chunk

    def _on_end(self) -> None:
        self._ended = True

    def _on_part_end(self) -> None:
        if self._part.target == "field":
            self.fields[self._part.name] = bytes(self._part.data)

    # -- driving ------------------------------------------------------------------------------------------
    def _write(self, chunks: list[bytes]) -> None:
        for c in chunks:
            self._sha.update(c)  # hashlib releases the GIL on large buffers
            self._spool.write(c)

    async def _flush(self) -> None:
        if self._pending:
            chunks, self._pending, self._pending_bytes = self._pending, [], 0
            await asyncio.to_thread(self._write, chunks)

    async def read(self, stream: AsyncIterator[bytes]) -> None:
        """Parse the whole body (raises the body limiter's 413, or 400 for a malformed body)."""
        try:
            async for chunk in stream:
                self._parser.write(chunk)
                if self._pending_bytes >= _FLUSH_BYTES:
                    await self._flush()
            self._parser.finalize()
        except FormParserError as e:
            raise ApiError.bad_request(f"the multipart body is malformed: {e}") from None
        if not self._ended:
            raise ApiError.bad_request("the multipart body ends before its closing boundary (truncated?)")
        await self._flush()


def too_large(limit_bytes: int) -> ApiError:
    """The 413 the body limiter gives (``problems.ProblemBodyMiddleware``), closing the connection as it does."""
    error = ApiError.content_too_large(limit_bytes)
    error.headers["Connection"] = "close"
    return error


async def limited(stream: AsyncIterator[bytes], limit_bytes: int) -> AsyncIterator[bytes]:
    """``stream``'s chunks, then 413 as soon as they add up to more than ``limit_bytes``."""
    total = 0
    async for chunk in stream:
        total += len(chunk)
        if total > limit_bytes:
            raise too_large(limit_bytes)
        yield chunk


def archive_kind(head: bytes) -> str | None:
    """zip / tar.gz / tar by the first bytes (as ``io.archive.open_source``), else None."""
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
    if head[:2] == b"\x1f\x8b":
        return "tar.gz"
    if head[257:262] == b"ustar":
        return "tar"
    return None


def check_archive_head(head: bytes, size: int) -> None:
    if size == 0:
        raise ApiError.unprocessable(
            "archive: the part is empty", [{"loc": ["body", "archive"], "msg": "empty"}]
        )
    if archive_kind(head) is None:
        why = (
            "bzip2 / xz compression is not supported"
            if head[:3] == b"BZh" or head[:6] == b"\xfd7zXZ\x00"
            else f"it starts with {head[:8]!r}"
        )
        msg = f"not a zip, tar or tar.gz archive ({why})"
        raise ApiError.unprocessable(f"archive: {msg}", [{"loc": ["body", "archive"], "msg": msg}])
