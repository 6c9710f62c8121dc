"""A sequence in a .zip, .tar or .tar.gz archive, read in place and never extracted, and
:func:`open_source` for any sequence (a folder or an archive, recognised by content).

The checks are :mod:`.sequence_source`'s; archives add: links of any kind are refused, zip members that
overlap (the "overlapping files" zip bomb) are refused, and ``__MACOSX/`` resource-fork members are
ignored.

Thread safety: Python's ``zipfile`` and ``tarfile`` readers keep one file position per handle and are
not safe to use from several threads at once. Every read of a zip or tar member therefore holds a
per-source lock, so one source may be shared by threads (reads are serialised); open one source per
thread for parallel reads. Folder reads do not share state and take no lock. Do not share a source
across processes.

tar.gz: a gzip stream has no random access; naively, reading a member restarts decompression from the
start of the file, which makes reading all members in an order other than the archive's O(n^2). On open
the whole stream is decompressed once (it has to be, to list and check the members), and every
``span`` bytes of output a copy of the zlib state is kept (a checkpoint, as zlib's ``zran.c``). A member
read then resumes at the nearest checkpoint before it and decompresses at most ``span`` bytes it does
not need. ``span`` is ``max(1 MiB, compressed size / 1024)``, so the index of any archive holds at most
~1024 checkpoints (benchmarks/RESULTS.md has the costs on a real sequence).
"""

from __future__ import annotations

import bisect
import itertools
import os
import stat
import tarfile
import threading
import zipfile
import zlib
from pathlib import Path
from typing import IO, BinaryIO, cast

from slam_service.io.folder_source import FolderSource
from slam_service.io.sequence_source import (
    ArchiveError,
    ArchiveLimits,
    Member,
    MiB,
    SequenceSource,
    SourceKind,
    check_dir_name,
    safe_member_name,
)

GZIP_MIN_SPAN = 1 * MiB  # bytes of decompressed output between two tar.gz checkpoints (at least)
GZIP_MAX_CHECKPOINTS = 1024  # the span grows with the archive so that the index stays this small
_READ_CHUNK = 64 * 1024
_SKIP_CHUNK = 1 * MiB


class ZipSource(SequenceSource):
    """A sequence in a .zip, read in place; member reads are serialised by a lock (see module doc)."""

    kind: SourceKind = "zip"

    def __init__(self, path: Path, limits: ArchiveLimits) -> None:
        super().__init__(path, limits)
        self._lock = threading.Lock()
        try:
            self._zf = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, OSError, ValueError) as e:
            raise ArchiveError(f"{path}: not a readable zip archive ({e})") from None
        try:
            self._set_index(self._scan())
        except BaseException:
            self._zf.close()
            raise

    def _scan(self) -> list[Member]:
        label = str(self.path)
        archive_size = self.path.stat().st_size
        members: list[Member] = []
        spans: list[tuple[int, int, str]] = []
        for info in self._zf.infolist():
            if info.filename.startswith("__MACOSX/"):
                continue
            if info.is_dir():
                check_dir_name(info.filename, label)
                continue
            name = safe_member_name(info.filename, label)
            mode = info.external_attr >> 16
            if stat.S_IFMT(mode) and not stat.S_ISREG(mode):
                what = "a symbolic link" if stat.S_ISLNK(mode) else "not a regular file"
                raise ArchiveError(f"{label}: member {name!r} is {what}; only regular files are read")
            if info.flag_bits & 0x1:
                raise ArchiveError(f"{label}: member {name!r} is encrypted")
            if info.compress_type not in (
                zipfile.ZIP_STORED,
                zipfile.ZIP_DEFLATED,
                zipfile.ZIP_BZIP2,
                zipfile.ZIP_LZMA,
            ):
                raise ArchiveError(
                    f"{label}: member {name!r} uses unsupported compression {info.compress_type}"
                )
            self._check_member(name, info.file_size)
            lim = self.limits
            if info.file_size >= lim.ratio_min_bytes and info.file_size > lim.max_compression_ratio * max(
                info.compress_size, 1
            ):
                raise ArchiveError(
                    f"{label}: member {name!r} expands {info.file_size} bytes from {info.compress_size} "
                    f"(ratio {info.file_size / max(info.compress_size, 1):.0f}), over "
                    f"ArchiveLimits.max_compression_ratio = {lim.max_compression_ratio:g}"
                )
            spans.append((info.header_offset, info.compress_size, name))
            members.append(Member(name, info.file_size, info=info))
            self._check_count(len(members), name)
        # Overlapping members (one compressed kernel referenced many times) are a known zip bomb:
        # each local header is >= 30 bytes followed by its own compressed data.
        spans.sort()
        for (off_a, size_a, name_a), (off_b, _, name_b) in itertools.pairwise(spans):
            if off_a + 30 + size_a > off_b:
                raise ArchiveError(f"{label}: members {name_a!r} and {name_b!r} overlap (zip bomb?)")
        if spans and spans[-1][0] + spans[-1][1] > archive_size:
            raise ArchiveError(f"{label}: member {spans[-1][2]!r} extends past the end of the archive")
        return members

    def _read(self, m: Member) -> bytes:
        assert m.info is not None
        label = self.describe(m.full_name[len(self.prefix) :])
        with self._lock:
            try:
                with self._zf.open(m.info) as fh:
                    return fh.read(m.size + 1)
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as e:
                raise ArchiveError(f"{label}: corrupt zip member ({e})") from None

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self._zf.close()


class _GzipStream:
    """A seekable view of a gzip file's decompressed bytes with zlib checkpoints (see module doc).

    Only ``read``, ``seek`` and ``tell`` (what ``tarfile`` uses). The first pass over new output checks
    the compression ratio (uncompressed / compressed consumed so far) against the limits.
    """

    def __init__(self, raw: BinaryIO, compressed_size: int, limits: ArchiveLimits, label: str) -> None:
        self._raw = raw
        self._limits = limits
        self._label = label
        self.span = max(GZIP_MIN_SPAN, compressed_size // GZIP_MAX_CHECKPOINTS)
        self._d = zlib.decompressobj(16 + zlib.MAX_WBITS)
        self._ck_out: list[int] = [0]  # checkpoint: output offset, input offset, zlib state
        self._ck_in: list[int] = [0]
        self._ck_state = [self._d.copy()]
        self._out = 0  # output offset of the decompressor
        self._in = 0  # next raw offset to read
        self._tail = b""  # input read but not consumed (output limit reached)
        self._done = False  # end of the last gzip member
        self._max_out = 0
        self._pos = 0  # logical position of the reader

    @property
    def checkpoints(self) -> int:
        return len(self._ck_out)

    def tell(self) -> int:
        return self._pos

    def seek(self, pos: int, whence: int = 0) -> int:
        if whence == 1:
            pos += self._pos
        elif whence != 0:
            raise ArchiveError(f"{self._label}: a gzip stream supports only absolute seeks")
        self._pos = max(0, pos)
        return self._pos

    def read(self, n: int = -1) -> bytes:
        self._goto(self._pos)
        if n < 0:
            parts = []
            while chunk := self._produce(_SKIP_CHUNK):
                parts.append(chunk)
            data = b"".join(parts)
        else:
            data = self._produce(n)
        self._pos += len(data)
        return data

    def _goto(self, pos: int) -> None:
        if pos < self._out or pos - self._out > self.span:
            i = bisect.bisect_right(self._ck_out, pos) - 1
            if pos < self._out or self._ck_out[i] > self._out:
                self._d = self._ck_state[i].copy()
                self._out, self._in, self._tail, self._done = self._ck_out[i], self._ck_in[i], b"", False
        while self._out < pos:
            if not self._produce(min(pos - self._out, _SKIP_CHUNK)):
                break  # past the end: reads return b""

    def _produce(self, n: int) -> bytes:
        parts: list[bytes] = []
        need = n
        while need > 0 and not self._done:
            if self._d.eof:
                self._next_member()
                continue
            if self._tail:
                data_in = self._tail
            else:
                self._raw.seek(self._in)
                data_in = self._raw.read(_READ_CHUNK)
                self._in += len(data_in)
                if not data_in:
                    raise ArchiveError(f"{self._label}: truncated gzip stream")
            try:
                out = self._d.decompress(data_in, need)
            except zlib.error as e:
                raise ArchiveError(f"{self._label}: corrupt gzip stream ({e})") from None
            self._tail = self._d.unconsumed_tail
            self._out += len(out)
            need -= len(out)
            parts.append(out)
            if self._out > self._max_out:
                self._max_out = self._out
                self._check_ratio()
                if self._out >= self._ck_out[-1] + self.span and not self._d.eof:
                    self._ck_out.append(self._out)
                    self._ck_in.append(self._in - len(self._tail))
                    self._ck_state.append(self._d.copy())
        return b"".join(parts)

    def _check_ratio(self) -> None:
        lim = self._limits
        consumed = max(self._in - len(self._tail), 1)
        if self._out >= lim.ratio_min_bytes and self._out > lim.max_compression_ratio * consumed:
            raise ArchiveError(
                f"{self._label}: gzip stream expands to {self._out} bytes from {consumed} "
                f"(ratio {self._out / consumed:.0f}), over ArchiveLimits.max_compression_ratio "
                f"= {lim.max_compression_ratio:g}"
            )

    def _next_member(self) -> None:
        """After one gzip member ends: start the next one, or stop at EOF / zero padding."""
        self._in -= len(self._d.unused_data)
        self._tail = b""
        self._raw.seek(self._in)
        head = self._raw.read(2)
        if head == b"\x1f\x8b":
            self._d = zlib.decompressobj(16 + zlib.MAX_WBITS)
            return
        while head:  # as gzip.GzipFile: trailing zero padding is allowed, anything else is not
            if head.strip(b"\x00"):
                raise ArchiveError(f"{self._label}: trailing garbage after the gzip stream")
            head = self._raw.read(_READ_CHUNK)
        self._done = True


class TarSource(SequenceSource):
    """A sequence in a .tar or .tar.gz, read in place; reads are serialised by a lock (module doc)."""

    def __init__(self, path: Path, limits: ArchiveLimits, gzipped: bool) -> None:
        super().__init__(path, limits)
        self.kind = "tar.gz" if gzipped else "tar"
        self._lock = threading.Lock()
        try:
            self._raw: BinaryIO = open(path, "rb")  # closed in close()
        except OSError as e:
            raise ArchiveError(f"{path}: cannot open ({e.strerror})") from None
        self._gz: _GzipStream | None = None
        self._stream: _GzipStream | BinaryIO = self._raw
        if gzipped:
            self._gz = _GzipStream(self._raw, path.stat().st_size, limits, str(path))
            self._stream = self._gz
        try:
            self._set_index(self._scan())
        except BaseException:
            self._raw.close()
            raise

    def _scan(self) -> list[Member]:
        label = str(self.path)
        members: list[Member] = []
        last = "(start)"
        try:
            tf = tarfile.open(fileobj=cast(IO[bytes], self._stream), mode="r:")
            while True:
                try:
                    ti = tf.next()
                except ArchiveError as e:
                    raise ArchiveError(f"{e} (after member {last!r})") from None
                if ti is None:
                    break
                if ti.name.startswith("__MACOSX/"):
                    continue
                if ti.isdir():
                    check_dir_name(ti.name, label)
                    continue
                name = safe_member_name(ti.name, label)
                last = name
                if ti.issym() or ti.islnk():
                    kind = "a symbolic link" if ti.issym() else "a hard link"
                    raise ArchiveError(f"{label}: member {name!r} is {kind}; only regular files are read")
                if not ti.isreg() or ti.issparse():
                    raise ArchiveError(
                        f"{label}: member {name!r} is not a regular file (device, FIFO or sparse)"
                    )
                # checked before tarfile seeks past the data, so a huge declared size is never read
                self._check_member(name, ti.size)
                members.append(Member(name, ti.size, offset=ti.offset_data))
                self._check_count(len(members), name)
        except tarfile.TarError as e:
            raise ArchiveError(f"{label}: not a readable tar archive ({e}; after member {last!r})") from None
        except (EOFError, zlib.error) as e:
            raise ArchiveError(f"{label}: truncated or corrupt archive ({e}; after {last!r})") from None
        return members

    @property
    def gzip_checkpoints(self) -> int:
        """Number of zlib checkpoints in the tar.gz index (0 for a plain tar)."""
        return 0 if self._gz is None else self._gz.checkpoints

    def _read(self, m: Member) -> bytes:
        with self._lock:
            self._stream.seek(m.offset)
            return self._stream.read(m.size)

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self._raw.close()


def open_source(
    path: str | os.PathLike[str], limits: ArchiveLimits | None = None, *, follow_symlinks: bool = True
) -> SequenceSource:
    """Open a folder, .zip, .tar or .tar.gz/.tgz (recognised by content, not by name) for reading.
    ``follow_symlinks`` applies to a folder (module docstring); links in archives are always refused."""
    p = Path(path)
    lim = limits if limits is not None else ArchiveLimits()
    if p.is_dir():
        return FolderSource(p, lim, follow_symlinks=follow_symlinks)
    if not p.is_file():
        raise ArchiveError(f"{p}: no such file or folder")
    with open(p, "rb") as fh:
        head = fh.read(512)
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return ZipSource(p, lim)
    if head[:2] == b"\x1f\x8b":
        return TarSource(p, lim, gzipped=True)
    if head[257:262] == b"ustar":
        return TarSource(p, lim, gzipped=False)
    if head[:3] == b"BZh" or head[:6] == b"\xfd7zXZ\x00":
        raise ArchiveError(f"{p}: bzip2/xz compression is not supported (use .zip, .tar or .tar.gz)")
    raise ArchiveError(f"{p}: not a folder, .zip, .tar or .tar.gz archive")
