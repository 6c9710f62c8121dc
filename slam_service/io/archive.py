"""Safe, read-only access to a sequence stored as a folder, .zip, .tar or .tar.gz.

One interface, :class:`SequenceSource`, lists the regular files of the sequence and reads their bytes.
Archives are read in place and never extracted. Everything that could make reading unsafe is refused
with an :class:`ArchiveError` naming the member and the limit (:class:`ArchiveLimits`):

- only regular files: symbolic links, hard links, devices, FIFOs and sparse files are refused
  (directories are simply structure). A folder is the caller's own (``slam-service run`` reads the one
  named on its command line; the service only ever opens archives), so symbolic links inside it are
  followed by default: their targets must be regular files or folders, within the limits, and a link
  to a folder that contains it (a cycle) is refused; ``follow_symlinks=False`` refuses them as archives
  do, for a folder that is not trusted;
- no absolute names (``/x``, ``C:x``), no ``..`` components, no backslashes, no NUL, no duplicates;
- bounded member size, total size, member count and compression ratio; zip members that overlap
  (the "overlapping files" zip bomb) are refused.

A sequence may sit at the root of the archive or inside one top-level folder; that folder is detected
and stripped (``prefix``): ``rgb.txt`` names the same file whether the zip holds ``rgb.txt`` or
``seq/rgb.txt``; error messages name the full member (``/path/seq.zip/seq/rgb.txt``). ``__MACOSX/``
resource-fork members are ignored.

Thread safety: Python's ``zipfile`` and ``tarfile`` readers keep one file position per handle and are
not safe to use from several threads at once. Every read of a zip or tar member therefore holds a
per-source lock, so one source may be shared by threads (reads are serialised); open one source per
thread for parallel reads. Folder reads do not share state and take no lock. Do not share a source
across processes.

tar.gz: a gzip stream has no random access; naively, reading a member restarts decompression from the
start of the file, which makes reading all members in an order other than the archive's O(n^2). On open
the whole stream is decompressed once (it has to be, to list and check the members), and every
``span`` bytes of output a copy of the zlib state is kept (a checkpoint, as zlib's ``zran.c``: about
40 KB each). A member read then resumes at the nearest checkpoint before it and decompresses at most
``span`` bytes it does not need. ``span`` is ``max(1 MiB, compressed size / 1024)``, so the index of
any archive holds at most ~1024 checkpoints (~40 MB, 4 % of the data below 1 GB); a 1 GB tar.gz costs
one full decompression on open (~10 s) and then at most 1 MiB (~10 ms) of extra decompression per
member read (benchmarks/RESULTS.md has the times on a real sequence).
"""

from __future__ import annotations

import bisect
import functools
import itertools
import os
import re
import stat
import tarfile
import threading
import zipfile
import zlib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import IO, BinaryIO, Literal, cast

from slam_service.messages import ImageRef

MiB = 1 << 20
GiB = 1 << 30

SourceKind = Literal["folder", "zip", "tar", "tar.gz"]

GZIP_MIN_SPAN = 1 * MiB  # bytes of decompressed output between two tar.gz checkpoints (at least)
GZIP_MAX_CHECKPOINTS = 1024  # the span grows with the archive so that the index stays this small
_READ_CHUNK = 64 * 1024
_SKIP_CHUNK = 1 * MiB


class ArchiveError(ValueError):
    """An archive or folder that is unsafe, corrupt or over an :class:`ArchiveLimits` bound."""


@dataclass(frozen=True)
class ArchiveLimits:
    """Bounds on a sequence's folder or archive; every violation raises :class:`ArchiveError`.

    The defaults fit sequences of a few GB: the rendered EuRoC V1_02 is 764 MB in 3.3 k images, KITTI
    odometry 00 (stereo grayscale) about 9 k images and 4.5 GB, a TUM RGB-D sequence a few thousand
    images; the largest single files are ground-truth / IMU csv files of a few MB.
    """

    max_member_bytes: int = 512 * MiB  # one file, uncompressed
    max_total_bytes: int = 16 * GiB  # all files, uncompressed
    max_members: int = 200_000  # regular files (directories are not counted)
    max_compression_ratio: float = 100.0  # uncompressed / compressed (JPEG/PNG ~1, csv/text ~3-10)
    ratio_min_bytes: int = 1 * MiB  # the ratio is checked only once this many bytes are uncompressed

    def __post_init__(self) -> None:
        for name in ("max_member_bytes", "max_total_bytes", "max_members", "ratio_min_bytes"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ArchiveError(f"ArchiveLimits.{name} must be a positive int (got {value!r})")
        if not self.max_compression_ratio >= 1.0:
            raise ArchiveError(
                f"ArchiveLimits.max_compression_ratio must be >= 1 (got {self.max_compression_ratio!r})"
            )


@dataclass(frozen=True)
class _Member:
    """One regular file: its full name in the container, size, and where its bytes are."""

    full_name: str
    size: int
    offset: int = 0  # tar: offset of the data in the (decompressed) tar stream
    info: zipfile.ZipInfo | None = None


_DRIVE = re.compile(r"^[A-Za-z]:")


def safe_member_name(raw: str, label: str) -> str:
    """Normalised relative name of an archive member; raises ArchiveError for an unsafe name."""
    if "\x00" in raw:
        raise ArchiveError(f"{label}: member {raw!r} has a NUL character in its name")
    if "\\" in raw:
        raise ArchiveError(f"{label}: member {raw!r} uses a backslash (ambiguous path separator)")
    if raw.startswith("/") or _DRIVE.match(raw):
        raise ArchiveError(f"{label}: member {raw!r} has an absolute path")
    parts = [p for p in raw.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise ArchiveError(f"{label}: member {raw!r} has a '..' component (path traversal)")
    if not parts:
        raise ArchiveError(f"{label}: member {raw!r} has an empty name")
    return "/".join(parts)


def _check_dir_name(raw: str, label: str) -> None:
    """A directory entry is never created, but an absolute or '..' one marks a hostile archive."""
    if "\x00" in raw or raw.startswith("/") or _DRIVE.match(raw) or ".." in raw.split("/"):
        raise ArchiveError(f"{label}: directory entry {raw!r} has an absolute path or a '..' component")


class SequenceSource(ABC):
    """The regular files of a sequence in a folder or an archive, by name relative to its root."""

    kind: SourceKind

    def __init__(self, path: Path, limits: ArchiveLimits) -> None:
        self.path = path
        self.limits = limits
        self.prefix = ""  # the stripped top-level folder ("" or "name/")
        self._members: dict[str, _Member] = {}
        self._dirs: dict[str, list[str]] = {}
        self.closed = False

    # -- index --------------------------------------------------------------------------------------
    def _set_index(self, members: list[_Member]) -> None:
        """Check the member list against the limits, strip one top-level folder and index it."""
        label = str(self.path)
        seen: set[str] = set()
        total = 0
        for m in members:
            if m.full_name in seen:
                raise ArchiveError(f"{label}: member {m.full_name!r} appears twice")
            seen.add(m.full_name)
            total += m.size
        if total > self.limits.max_total_bytes:
            raise ArchiveError(
                f"{label}: total size {total} bytes exceeds ArchiveLimits.max_total_bytes "
                f"= {self.limits.max_total_bytes}"
            )
        tops = {m.full_name.split("/", 1)[0] if "/" in m.full_name else "" for m in members}
        if len(tops) == 1 and "" not in tops:
            self.prefix = next(iter(tops)) + "/"
        n = len(self.prefix)
        self._members = {m.full_name[n:]: m for m in members}
        dirs: dict[str, list[str]] = {}
        for name in sorted(self._members):
            parent = name.rsplit("/", 1)[0] if "/" in name else ""
            dirs.setdefault(parent, []).append(name)
            while parent:  # register every ancestor, so empty intermediate folders are folders too
                up = parent.rsplit("/", 1)[0] if "/" in parent else ""
                dirs.setdefault(up, [])
                parent = up
        self._dirs = dirs

    def _check_member(self, name: str, size: int) -> None:
        if size > self.limits.max_member_bytes:
            raise ArchiveError(
                f"{self.path}: member {name!r} is {size} bytes, over ArchiveLimits.max_member_bytes "
                f"= {self.limits.max_member_bytes}"
            )

    def _check_count(self, count: int, name: str) -> None:
        if count > self.limits.max_members:
            raise ArchiveError(
                f"{self.path}: more than ArchiveLimits.max_members = {self.limits.max_members} files "
                f"(at member {name!r})"
            )

    # -- queries ------------------------------------------------------------------------------------
    def names(self) -> list[str]:
        """All regular files, sorted, relative to the sequence root."""
        return sorted(self._members)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._members

    def __len__(self) -> int:
        return len(self._members)

    def is_dir(self, name: str) -> bool:
        """True if ``name`` (relative, no trailing slash; "" is the root) is a folder of the sequence."""
        return name.strip("/") in self._dirs

    def list_dir(self, name: str) -> list[str]:
        """Regular files directly inside folder ``name`` (full relative names, sorted)."""
        return list(self._dirs.get(name.strip("/"), []))

    def size(self, name: str) -> int:
        """Uncompressed size in bytes of member ``name``."""
        return self._member(name).size

    def describe(self, name: str) -> str:
        """How errors name member ``name``: the archive (or folder) path joined with its full name."""
        return f"{self.path}/{self.prefix}{name}"

    def _member(self, name: str) -> _Member:
        try:
            return self._members[name]
        except KeyError:
            raise ArchiveError(f"{self.describe(name)}: no such file in the sequence") from None

    # -- reads --------------------------------------------------------------------------------------
    def read_bytes(self, name: str) -> bytes:
        """The bytes of member ``name`` (checked against its listed size)."""
        m = self._member(name)
        if self.closed:
            raise ArchiveError(f"{self.describe(name)}: the sequence source has been closed")
        data = self._read(m)
        if len(data) != m.size:
            raise ArchiveError(
                f"{self.describe(name)}: read {len(data)} bytes, expected {m.size} (truncated?)"
            )
        return data

    def read_text(self, name: str) -> str:
        """Member ``name`` decoded as UTF-8 (a BOM is dropped); bad bytes are an error with their line."""
        data = self.read_bytes(name)
        try:
            return data.decode("utf-8-sig")
        except UnicodeDecodeError as e:
            line = data[: e.start].count(b"\n") + 1
            raise ArchiveError(f"{self.describe(name)}:{line}: not UTF-8 text ({e.reason})") from None

    def image_ref(self, name: str) -> ImageRef:
        """A lazy reference to member ``name``: ``load()`` reads its encoded bytes when needed."""
        self._member(name)
        return ImageRef(name=self.describe(name), load=functools.partial(self.read_bytes, name))

    @abstractmethod
    def _read(self, m: _Member) -> bytes: ...

    @abstractmethod
    def close(self) -> None:
        """Release the open file handles (folders hold none)."""

    def __enter__(self) -> SequenceSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, prefix={self.prefix!r}, files={len(self)})"


class FolderSource(SequenceSource):
    """A sequence in a folder; regular files, and symbolic links to regular files or folders unless
    ``follow_symlinks`` is False (module docstring)."""

    kind: SourceKind = "folder"

    def __init__(self, path: Path, limits: ArchiveLimits, *, follow_symlinks: bool = True) -> None:
        super().__init__(path, limits)
        self.follow_symlinks = follow_symlinks
        members: list[_Member] = []
        root = os.stat(path)
        self._walk(path, "", members, {(root.st_dev, root.st_ino)})
        self._set_index(members)

    def _walk(self, folder: Path, rel: str, out: list[_Member], ancestors: set[tuple[int, int]]) -> None:
        """List ``folder`` into ``out``; ``ancestors`` are the (device, inode) of the folders above it, so
        that a link back to one of them is seen (a listing without end otherwise)."""
        with os.scandir(folder) as it:
            entries = sorted(it, key=lambda e: e.name)
        for e in entries:
            name = f"{rel}{e.name}"
            st = e.stat(follow_symlinks=False)
            if stat.S_ISLNK(st.st_mode):
                if not self.follow_symlinks:
                    raise ArchiveError(
                        f"{self.path}: {name!r} is a symbolic link; only regular files are read"
                    )
                try:
                    st = os.stat(e.path)
                except OSError as err:
                    raise ArchiveError(
                        f"{self.path}: {name!r} is a symbolic link to {os.readlink(e.path)!r}, which cannot "
                        f"be read ({err.strerror})"
                    ) from None
            if stat.S_ISDIR(st.st_mode):
                key = (st.st_dev, st.st_ino)
                if key in ancestors:
                    raise ArchiveError(f"{self.path}: {name!r} links to a folder that contains it (a cycle)")
                self._walk(Path(e.path), name + "/", out, ancestors | {key})
            elif stat.S_ISREG(st.st_mode):
                self._check_member(name, st.st_size)
                out.append(_Member(name, st.st_size))
                self._check_count(len(out), name)
            else:
                raise ArchiveError(f"{self.path}: {name!r} is not a regular file (device, FIFO or socket)")

    def describe(self, name: str) -> str:
        return str(self.path / (self.prefix + name))

    def close(self) -> None:
        self.closed = True

    def _read(self, m: _Member) -> bytes:
        # fstat: the file read is a regular file of the listed size; without links, O_NOFOLLOW also keeps
        # a link swapped in after the listing from being read.
        nofollow = 0 if self.follow_symlinks else getattr(os, "O_NOFOLLOW", 0)
        flags = os.O_RDONLY | nofollow | getattr(os, "O_NONBLOCK", 0)
        label = self.describe(m.full_name[len(self.prefix) :])
        try:
            fd = os.open(self.path / m.full_name, flags)
        except OSError as e:
            raise ArchiveError(f"{label}: cannot open ({e.strerror})") from None
        with os.fdopen(fd, "rb") as fh:
            st = os.fstat(fh.fileno())
            if not stat.S_ISREG(st.st_mode):
                raise ArchiveError(f"{label}: is no longer a regular file")
            self._check_member(m.full_name, st.st_size)
            return fh.read(m.size + 1)  # one byte more shows a file that grew since it was listed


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

    def _scan(self) -> list[_Member]:
        label = str(self.path)
        archive_size = self.path.stat().st_size
        members: list[_Member] = []
        spans: list[tuple[int, int, str]] = []
        for info in self._zf.infolist():
            if info.filename.startswith("__MACOSX/"):
                continue
            if info.is_dir():
                _check_dir_name(info.filename, label)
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
            members.append(_Member(name, info.file_size, info=info))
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

    def _read(self, m: _Member) -> bytes:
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

    def _scan(self) -> list[_Member]:
        label = str(self.path)
        members: list[_Member] = []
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
                    _check_dir_name(ti.name, label)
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
                members.append(_Member(name, ti.size, offset=ti.offset_data))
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

    def _read(self, m: _Member) -> bytes:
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
