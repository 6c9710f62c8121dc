"""The sequence-source interface (:class:`SequenceSource`: the regular files of a sequence, by name
relative to its root) and what every source checks, with an :class:`ArchiveError` naming the member and
the limit (:class:`ArchiveLimits`):

- only regular files: symbolic links, hard links, devices, FIFOs and sparse files are refused
  (directories are simply structure; a folder may follow its links, :mod:`.folder_source`);
- no absolute names (``/x``, ``C:x``), no ``..`` components, no backslashes, no NUL, no duplicates;
- bounded member size, total size, member count and compression ratio.

A sequence may sit at the root of the archive or inside one top-level folder; that folder is detected
and stripped (``prefix``): ``rgb.txt`` names the same file whether the zip holds ``rgb.txt`` or
``seq/rgb.txt``; error messages name the full member (``/path/seq.zip/seq/rgb.txt``).
"""

from __future__ import annotations

import functools
import re
import zipfile
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from slam_service.messages import ImageRef

MiB = 1 << 20
GiB = 1 << 30

SourceKind = Literal["folder", "zip", "tar", "tar.gz"]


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
class Member:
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


def check_dir_name(raw: str, label: str) -> None:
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
        self._members: dict[str, Member] = {}
        self._dirs: dict[str, list[str]] = {}
        self.closed = False

    # -- index --------------------------------------------------------------------------------------
    def _set_index(self, members: list[Member]) -> None:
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

    def _member(self, name: str) -> Member:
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
    def _read(self, m: Member) -> bytes: ...

    @abstractmethod
    def close(self) -> None:
        """Release the open file handles (folders hold none)."""

    def __enter__(self) -> SequenceSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, prefix={self.prefix!r}, files={len(self)})"
