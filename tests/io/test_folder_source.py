"""slam_service.io.folder_source: symbolic links followed (or refused), cycles and unreadable links named,
and files changed after the listing refused.

Oracles: the bytes written to disk by the standard library, read back here.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

from slam_service.io.archive import open_source
from slam_service.io.folder_source import FolderSource
from slam_service.io.sequence_source import ArchiveError, ArchiveLimits
from tests.support.trees import random_tree


def test_folder_with_symlink_is_refused_when_links_are_not_followed(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    random_tree(root)
    os.symlink("/etc/passwd", root / "rgb" / "2.png")
    with pytest.raises(ArchiveError, match=r"'rgb/2.png' is a symbolic link"):
        FolderSource(root, ArchiveLimits(), follow_symlinks=False)
    with pytest.raises(ArchiveError, match=r"'rgb/2.png' is a symbolic link"):
        open_source(root, follow_symlinks=False)


def test_folder_symlinks_to_files_and_folders_are_followed(tmp_path: Path) -> None:
    """A dataset kept as links into a shared store reads as if the files were there."""
    store = tmp_path / "store"
    files = random_tree(store)
    seq = tmp_path / "seq"
    (seq / "rgb").mkdir(parents=True)
    os.symlink(store / "rgb.txt", seq / "rgb.txt")
    for name in ("0.png", "1.png"):
        os.symlink(os.path.relpath(store / "rgb" / name, seq / "rgb"), seq / "rgb" / name)  # relative
    os.symlink(store / "depth", seq / "depth")  # a link to a folder
    (seq / "empty.txt").write_bytes(b"")
    src = open_source(seq)
    assert sorted(src.names()) == sorted(files)
    for name, data in files.items():
        assert src.read_bytes(name) == data
    assert src.size("depth/a/b/0.png") == 100


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (
            lambda seq: os.symlink(seq / "missing.png", seq / "rgb" / "2.png"),
            r"'rgb/2.png' is a symbolic link to",
        ),
        (lambda seq: os.symlink(seq, seq / "rgb" / "loop"), r"'rgb/loop' links to a folder that contains it"),
        (lambda seq: os.symlink("/dev/null", seq / "rgb" / "2.png"), r"'rgb/2.png' is not a regular file"),
    ],
    ids=["broken link", "cycle", "link to a device"],
)
def test_followed_folder_links_that_cannot_be_read_are_named(
    tmp_path: Path, make: Callable[[Path], None], message: str
) -> None:
    seq = tmp_path / "seq"
    random_tree(seq)
    make(seq)
    with pytest.raises(ArchiveError, match=message):
        open_source(seq)


def test_followed_links_count_against_the_limits(tmp_path: Path) -> None:
    store = tmp_path / "store"
    random_tree(store, big=4096)
    seq = tmp_path / "seq"
    seq.mkdir()
    os.symlink(store / "big.bin", seq / "big.bin")
    with pytest.raises(ArchiveError, match=r"'big.bin'.*max_member_bytes"):
        open_source(seq, ArchiveLimits(max_member_bytes=1024))


def test_folder_file_replaced_by_a_link_after_listing_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    random_tree(root)
    src = open_source(root, follow_symlinks=False)
    (root / "rgb" / "0.png").unlink()
    os.symlink("/etc/passwd", root / "rgb" / "0.png")
    with pytest.raises(ArchiveError, match="cannot open"):
        src.read_bytes("rgb/0.png")


def test_folder_file_that_grew_after_listing_is_an_error(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    random_tree(root)
    src = open_source(root)
    with open(root / "rgb.txt", "ab") as fh:
        fh.write(b"more\n")
    with pytest.raises(ArchiveError, match="expected"):
        src.read_bytes("rgb.txt")
