"""A session's frame segment: one append-only file holding every frame's parts (DESIGN.md, "Process model":
a frame is acknowledged only after its bytes are fsynced and its row committed).

Each frame is one record, appended by one ``pwritev`` and made durable by one ``fdatasync``::

    magic  b"SSF1" (a live record) | b"SSFX" (a void one: its put failed after the append)
    u32    header length (big endian)
    header JSON: {"seq", "t_ns", "sha256", "parts": [[name, size], ...], "written_ns"}
    u32    CRC-32 of the header
    the parts' bytes, in the header's order

The record carries everything the frame's row in the index holds, so the segment, not the SQLite row, is
what makes an acknowledged frame durable: the row is committed without its own WAL fsync and, should a
power loss take it, start-up recovery re-indexes the record (:func:`scan`). An acknowledgement thus waits
for one disk flush instead of four (two part files, their directory, the WAL); on a loaded machine each
blocking flush can wait for a scheduler tick, so the count of flushes sets the acknowledgement's latency.

Writers of one segment are serialised: by a lock per file within the process (held by the caller across
append, flush and row commit, so a session's records are in commit order) and by ``flock`` around the
append itself across processes (offsets never overlap). A torn record can only be the last one; the scan
stops there and the caller truncates it away.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import struct
import threading
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

MAGIC: Final = b"SSF1"
VOID: Final = b"SSFX"
_PREFIX: Final = struct.Struct(">4sI")  # magic, header length
_CRC: Final = struct.Struct(">I")
_MAX_HEADER: Final = 1 << 16  # a header is ~200 bytes; anything larger is a torn or foreign record


class SegmentError(Exception):
    """A segment cannot be written or read; the message names the file and the offset."""


@dataclass(frozen=True)
class Record:
    """One frame record: where it starts, its header and where each part's bytes are."""

    offset: int  # of the magic
    end: int  # one past the last payload byte
    live: bool  # False: voided (its put failed after the append)
    seq: int
    t_ns: int
    sha256: str
    written_ns: int
    parts: dict[str, tuple[int, int]]  # name -> (offset, size) in the file


_locks: dict[str, threading.Lock] = {}
_locks_guard = threading.Lock()


def writer_lock(path: Path) -> threading.Lock:
    """The process-wide lock of the segment ``path`` (module docstring: writers are serialised). Keyed by
    the path as given: callers name segments under a resolved data directory (data_dir.DataDir)."""
    key = str(path)
    with _locks_guard:
        return _locks.setdefault(key, threading.Lock())


def forget_writer_lock(path: Path) -> None:
    """Drop the lock of a segment that is gone (its session deleted), unless a writer holds it."""
    key = str(path)
    with _locks_guard:
        lock = _locks.get(key)
        if lock is not None and not lock.locked():
            del _locks[key]


def encode_header(
    seq: int, t_ns: int, sha256: str, sizes: Sequence[tuple[str, int]], written_ns: int
) -> bytes:
    header = json.dumps(
        {
            "seq": seq,
            "t_ns": t_ns,
            "sha256": sha256,
            "parts": [list(p) for p in sizes],
            "written_ns": written_ns,
        },
        separators=(",", ":"),
    ).encode()
    return _PREFIX.pack(MAGIC, len(header)) + header + _CRC.pack(zlib.crc32(header))


def append(fd: int, seq: int, t_ns: int, sha256: str, parts: Mapping[str, bytes], written_ns: int) -> Record:
    """Append one record to the open segment ``fd`` and flush it to disk (``fdatasync``); returns it.

    The offset is the file's size, read under an exclusive ``flock``; a failed write leaves at worst a
    torn tail, which :func:`scan` stops at."""
    names = sorted(parts)
    sizes = [(n, len(parts[n])) for n in names]
    head = encode_header(seq, t_ns, sha256, sizes, written_ns)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        offset = os.fstat(fd).st_size
        buffers = [head, *(parts[n] for n in names)]
        total = sum(len(b) for b in buffers)
        try:
            written = os.pwritev(fd, buffers, offset)
            if written != total:  # a short write (a full disk): retry the rest, raise what the OS says
                rest = b"".join(buffers)[written:]
                while rest:
                    n = os.pwrite(fd, rest, offset + written)
                    written += n
                    rest = rest[n:]
        except BaseException:
            # Take the partial record back, so that the next one does not follow garbage (scan() would
            # skip it, but a segment of whole records is simpler to read).
            with contextlib.suppress(OSError):
                os.ftruncate(fd, offset)
            raise
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
    os.fdatasync(fd)
    at = offset + len(head)
    spans = {}
    for name, size in sizes:
        spans[name] = (at, size)
        at += size
    return Record(offset, at, True, seq, t_ns, sha256, written_ns, spans)


def void(fd: int, record: Record) -> None:
    """Mark ``record`` void (its put failed after the append), so recovery never indexes it."""
    os.pwrite(fd, VOID, record.offset)
    os.fdatasync(fd)


def read_span(path: Path, offset: int, size: int) -> bytes:
    """``size`` bytes of ``path`` at ``offset``; fewer bytes there is an error naming both."""
    with open(path, "rb") as f:
        data = os.pread(f.fileno(), size, offset)
    if len(data) != size:
        raise SegmentError(f"{path}: {len(data)} bytes at offset {offset}, the index says {size}")
    return data


def scan(path: Path, start: int = 0) -> tuple[list[Record], list[tuple[int, int]]]:
    """Every whole record of the segment in file order and the (offset, length) of any bytes between
    records that are not one
    (a write that failed and could not be taken back): the scan resumes at the next valid header there.
    Payloads are not read (their digest is the caller's check). ``start``: scan from this offset on."""
    records: list[Record] = []
    gaps: list[tuple[int, int]] = []
    with open(path, "rb") as f:
        fd = f.fileno()
        size = os.fstat(fd).st_size
        offset = start
        while offset < size:
            record = _record_at(fd, offset, size)
            if record is not None:
                records.append(record)
                offset = record.end
                continue
            resume = _next_record(fd, offset + 1, size)
            if resume is None:
                break  # a torn tail
            gaps.append((offset, resume - offset))
            offset = resume
    return records, gaps


def _record_at(fd: int, offset: int, size: int) -> Record | None:
    """The whole record starting at ``offset``, or None."""
    if offset + _PREFIX.size > size:
        return None
    magic, n = _PREFIX.unpack(os.pread(fd, _PREFIX.size, offset))
    if magic not in (MAGIC, VOID) or n > _MAX_HEADER:
        return None
    raw = os.pread(fd, n + _CRC.size, offset + _PREFIX.size)
    if len(raw) != n + _CRC.size:
        return None
    header, (crc,) = raw[:n], _CRC.unpack(raw[n:])
    if zlib.crc32(header) != crc:
        return None
    try:
        h = json.loads(header)
        seq, t_ns, sha, written = int(h["seq"]), int(h["t_ns"]), str(h["sha256"]), int(h["written_ns"])
        sizes = [(str(name), int(sz)) for name, sz in h["parts"]]
    except (ValueError, KeyError, TypeError):
        return None
    at = offset + _PREFIX.size + n + _CRC.size
    spans = {}
    for name, sz in sizes:
        spans[name] = (at, sz)
        at += sz
    if at > size:  # a torn payload
        return None
    return Record(offset, at, magic == MAGIC, seq, t_ns, sha, written, spans)


def _next_record(fd: int, start: int, size: int, chunk: int = 1 << 20) -> int | None:
    """The offset of the next whole record at or after ``start`` (a header whose CRC matches), or None."""
    at = start
    while at < size:
        block = os.pread(fd, chunk + len(MAGIC) - 1, at)
        found = sorted(i for magic in (MAGIC, VOID) for i in _occurrences(block, magic) if i < chunk)
        for i in found:
            if _record_at(fd, at + i, size) is not None:
                return at + i
        at += chunk
    return None


def _occurrences(block: bytes, needle: bytes) -> list[int]:
    out, i = [], block.find(needle)
    while i != -1:
        out.append(i)
        i = block.find(needle, i + 1)
    return out
