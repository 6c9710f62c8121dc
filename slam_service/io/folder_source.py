"""A sequence in a folder, as a :class:`~.sequence_source.SequenceSource`.

A folder is the caller's own (``slam-service run`` reads the one named on its command line; the service
only ever opens archives), so symbolic links inside it are followed by default: their targets must be
regular files or folders, within the limits, and a link to a folder that contains it (a cycle) is
refused; ``follow_symlinks=False`` refuses them as archives do, for a folder that is not trusted.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from slam_service.io.sequence_source import ArchiveError, ArchiveLimits, Member, SequenceSource, SourceKind


class FolderSource(SequenceSource):
    """A sequence in a folder; regular files, and symbolic links to regular files or folders unless
    ``follow_symlinks`` is False (module docstring)."""

    kind: SourceKind = "folder"

    def __init__(self, path: Path, limits: ArchiveLimits, *, follow_symlinks: bool = True) -> None:
        super().__init__(path, limits)
        self.follow_symlinks = follow_symlinks
        members: list[Member] = []
        root = os.stat(path)
        self._walk(path, "", members, {(root.st_dev, root.st_ino)})
        self._set_index(members)

    def _walk(self, folder: Path, rel: str, out: list[Member], ancestors: set[tuple[int, int]]) -> None:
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
                out.append(Member(name, st.st_size))
                self._check_count(len(out), name)
            else:
                raise ArchiveError(f"{self.path}: {name!r} is not a regular file (device, FIFO or socket)")

    def describe(self, name: str) -> str:
        return str(self.path / (self.prefix + name))

    def close(self) -> None:
        self.closed = True

    def _read(self, m: Member) -> bytes:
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
