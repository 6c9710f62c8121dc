"""slam_service.io.archive: one interface over folder / zip / tar / tar.gz, and its safety limits.

Oracles: the bytes written to disk / into the archive by the standard library, read back here.
"""

from __future__ import annotations

import gzip
import io
import os
import random
import stat
import struct
import tarfile
import threading
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from slam_service.io.archive import (
    ArchiveError,
    ArchiveLimits,
    FolderSource,
    SequenceSource,
    TarSource,
    open_source,
    safe_member_name,
)

MiB = 1 << 20


def _tree(root: Path, seed: int = 0, big: int = 0) -> dict[str, bytes]:
    """A small sequence-like tree of random files; ``big`` adds an incompressible file of that size."""
    rng = np.random.default_rng(seed)
    files = {
        "rgb.txt": b"# colour\n0.0 rgb/0.png\n0.1 rgb/1.png\n",
        "rgb/0.png": rng.bytes(3000),
        "rgb/1.png": rng.bytes(5000),
        "depth/a/b/0.png": rng.bytes(100),
        "empty.txt": b"",
    }
    if big:
        files["big.bin"] = rng.bytes(big)
    for name, data in files.items():
        p = root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    return files


def _zip(folder: Path, out: Path, top: str = "", method: int = zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(out, "w", method) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, top + p.relative_to(folder).as_posix())
    return out


def _tar(folder: Path, out: Path, top: str = "", mode: str = "w") -> Path:
    with tarfile.open(out, mode) as tf:  # type: ignore[call-overload]
        tf.add(folder, arcname=top.rstrip("/") or ".")
    return out


@pytest.fixture()
def tree(tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    root = tmp_path / "seq"
    return root, _tree(root)


@pytest.mark.parametrize("kind", ["folder", "zip", "zip-stored", "tar", "tar.gz", "zip-top", "tar.gz-top"])
def test_every_kind_lists_and_reads_the_same_files(
    tree: tuple[Path, dict[str, bytes]], tmp_path: Path, kind: str
) -> None:
    root, files = tree
    path = {
        "folder": lambda: root,
        "zip": lambda: _zip(root, tmp_path / "a.zip"),
        "zip-stored": lambda: _zip(root, tmp_path / "a.zip", method=zipfile.ZIP_STORED),
        "tar": lambda: _tar(root, tmp_path / "a.tar"),
        "tar.gz": lambda: _tar(root, tmp_path / "a.tgz", mode="w:gz"),
        "zip-top": lambda: _zip(root, tmp_path / "a.zip", top="seq/"),
        "tar.gz-top": lambda: _tar(root, tmp_path / "a.tar.gz", top="seq", mode="w:gz"),
    }[kind]()
    with open_source(path) as src:
        assert src.kind == {"zip-stored": "zip", "zip-top": "zip", "tar.gz-top": "tar.gz"}.get(kind, kind)
        assert src.names() == sorted(files)
        assert src.prefix == ("seq/" if kind.endswith("-top") else "")
        for name, data in files.items():
            assert src.read_bytes(name) == data
            assert src.size(name) == len(data)
            assert name in src
        assert src.is_dir("rgb") and src.is_dir("depth/a") and src.is_dir("") and not src.is_dir("rgb.txt")
        assert src.list_dir("rgb") == ["rgb/0.png", "rgb/1.png"]
        assert src.list_dir("depth") == []  # only direct children that are files
        assert src.read_text("rgb.txt").splitlines()[1] == "0.0 rgb/0.png"
        ref = src.image_ref("rgb/1.png")
        assert ref.load() == files["rgb/1.png"]
        assert ref.name.endswith("rgb/1.png") and str(path) in ref.name
        with pytest.raises(ArchiveError, match="no such file"):
            src.read_bytes("nope.txt")
    with pytest.raises(ArchiveError, match="has been closed"):
        ref.load()  # an ImageRef outliving its source fails clearly


def test_kind_is_recognised_by_content_not_by_name(
    tree: tuple[Path, dict[str, bytes]], tmp_path: Path
) -> None:
    root, _ = tree
    z = _zip(root, tmp_path / "really_a_zip.tar")
    t = _tar(root, tmp_path / "really_a_targz.zip", mode="w:gz")
    assert open_source(z).kind == "zip"
    assert open_source(t).kind == "tar.gz"


def test_top_level_folder_is_not_stripped_when_the_root_has_files(tmp_path: Path) -> None:
    p = tmp_path / "a.zip"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("seq/rgb.txt", "x")
        zf.writestr("README.md", "y")
        zf.writestr("__MACOSX/seq/._rgb.txt", "resource fork")
    src = open_source(p)
    assert src.prefix == "" and src.names() == ["README.md", "seq/rgb.txt"]
    q = tmp_path / "b.zip"
    with zipfile.ZipFile(q, "w") as zf:
        zf.writestr("seq/", "")  # directory entry
        zf.writestr("seq/rgb.txt", "x")
        zf.writestr("__MACOSX/seq/._rgb.txt", "resource fork")
    src = open_source(q)
    assert src.prefix == "seq/" and src.names() == ["rgb.txt"]
    assert src.describe("rgb.txt") == f"{q}/seq/rgb.txt"


def test_tar_gz_random_access_uses_checkpoints_and_multi_member_gzip(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    files = _tree(root, seed=3, big=3 * MiB)  # incompressible: ~3 checkpoints of 1 MiB
    plain = _tar(root, tmp_path / "a.tar")
    data = plain.read_bytes()
    # the same tar split over two gzip members (as `cat a.gz b.gz`), plus zero padding at the end
    cut = len(data) // 3
    (tmp_path / "m.tgz").write_bytes(gzip.compress(data[:cut]) + gzip.compress(data[cut:]) + b"\0" * 100)
    for name in ("m.tgz",):
        src = open_source(tmp_path / name)
        assert isinstance(src, TarSource) and src.kind == "tar.gz"
        assert src.gzip_checkpoints >= 3
        order = sorted(files)
        random.Random(1).shuffle(order)
        for n in order + order[::-1]:
            assert src.read_bytes(n) == files[n]


def test_concurrent_reads_from_one_source_are_correct(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    files = _tree(root, seed=5, big=2 * MiB)
    for path in (_zip(root, tmp_path / "a.zip"), _tar(root, tmp_path / "a.tgz", mode="w:gz")):
        src = open_source(path)
        errors: list[str] = []

        def worker(seed: int, src: SequenceSource = src, errors: list[str] = errors) -> None:
            order = sorted(files)
            random.Random(seed).shuffle(order)
            try:
                for _ in range(3):
                    for n in order:
                        if src.read_bytes(n) != files[n]:
                            errors.append(n)
            except Exception as e:  # an exception in a thread must fail the test too
                errors.append(repr(e))

        threads = [threading.Thread(target=worker, args=(s,)) for s in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert errors == []


# ------------------------------------------------------------------------------------- unsafe names
@pytest.mark.parametrize(
    ("raw", "what"),
    [
        ("../evil.txt", "traversal"),
        ("a/../../evil.txt", "traversal"),
        ("/etc/passwd", "absolute"),
        ("C:/windows/evil", "absolute"),
        ("a\\..\\evil", "backslash"),
        ("a\x00b", "NUL"),
        ("./", "empty"),
    ],
)
def test_unsafe_member_names_are_refused(raw: str, what: str) -> None:
    with pytest.raises(ArchiveError, match=what):
        safe_member_name(raw, "x.zip")


def test_member_names_are_normalised() -> None:
    assert safe_member_name("./a//b/./c.png", "x") == "a/b/c.png"


def test_zip_with_path_traversal_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "evil.zip"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("rgb.txt", "x")
        zf.writestr("../../evil.sh", "rm -rf /")
    with pytest.raises(ArchiveError, match=r"'\.\./\.\./evil\.sh'.*traversal"):
        open_source(p)


def test_tar_with_absolute_path_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "evil.tar"
    with tarfile.open(p, "w") as tf:
        ti = tarfile.TarInfo("/etc/cron.d/evil")
        ti.size = 1
        tf.addfile(ti, io.BytesIO(b"x"))
    with pytest.raises(ArchiveError, match="absolute"):
        open_source(p)


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        (tarfile.SYMTYPE, "symbolic link"),
        (tarfile.LNKTYPE, "hard link"),
        (tarfile.CHRTYPE, "not a regular file"),
        (tarfile.BLKTYPE, "not a regular file"),
        (tarfile.FIFOTYPE, "not a regular file"),
    ],
)
@pytest.mark.parametrize("mode", ["w", "w:gz"])
def test_tar_links_and_devices_are_refused(tmp_path: Path, kind: bytes, message: str, mode: str) -> None:
    p = tmp_path / "evil.tar"
    with tarfile.open(p, mode) as tf:  # type: ignore[call-overload]
        ok = tarfile.TarInfo("rgb.txt")
        ok.size = 1
        tf.addfile(ok, io.BytesIO(b"x"))
        ti = tarfile.TarInfo("rgb/0.png")
        ti.type = kind
        ti.linkname = "/etc/passwd" if kind in (tarfile.SYMTYPE, tarfile.LNKTYPE) else ""
        tf.addfile(ti)
    with pytest.raises(ArchiveError, match=rf"'rgb/0.png' is .*{message}"):
        open_source(p)


def test_zip_symlink_member_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "evil.zip"
    with zipfile.ZipFile(p, "w") as zf:
        info = zipfile.ZipInfo("rgb/0.png")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(ArchiveError, match=r"'rgb/0.png' is a symbolic link"):
        open_source(p)


def test_folder_with_symlink_is_refused_when_links_are_not_followed(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    _tree(root)
    os.symlink("/etc/passwd", root / "rgb" / "2.png")
    with pytest.raises(ArchiveError, match=r"'rgb/2.png' is a symbolic link"):
        FolderSource(root, ArchiveLimits(), follow_symlinks=False)
    with pytest.raises(ArchiveError, match=r"'rgb/2.png' is a symbolic link"):
        open_source(root, follow_symlinks=False)


def test_folder_symlinks_to_files_and_folders_are_followed(tmp_path: Path) -> None:
    """A dataset kept as links into a shared store reads as if the files were there."""
    store = tmp_path / "store"
    files = _tree(store)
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
    _tree(seq)
    make(seq)
    with pytest.raises(ArchiveError, match=message):
        open_source(seq)


def test_followed_links_count_against_the_limits(tmp_path: Path) -> None:
    store = tmp_path / "store"
    _tree(store, big=4096)
    seq = tmp_path / "seq"
    seq.mkdir()
    os.symlink(store / "big.bin", seq / "big.bin")
    with pytest.raises(ArchiveError, match=r"'big.bin'.*max_member_bytes"):
        open_source(seq, ArchiveLimits(max_member_bytes=1024))


def test_folder_file_replaced_by_a_link_after_listing_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    _tree(root)
    src = open_source(root, follow_symlinks=False)
    (root / "rgb" / "0.png").unlink()
    os.symlink("/etc/passwd", root / "rgb" / "0.png")
    with pytest.raises(ArchiveError, match="cannot open"):
        src.read_bytes("rgb/0.png")


def test_folder_file_that_grew_after_listing_is_an_error(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    _tree(root)
    src = open_source(root)
    with open(root / "rgb.txt", "ab") as fh:
        fh.write(b"more\n")
    with pytest.raises(ArchiveError, match="expected"):
        src.read_bytes("rgb.txt")


# -------------------------------------------------------------------------------------- size limits
def test_zip_bomb_by_compression_ratio_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "bomb.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("rgb.txt", "x")
        zf.writestr("depth/0.png", bytes(8 * MiB))  # ~8 KB compressed: ratio ~1000
    with pytest.raises(ArchiveError, match=r"'depth/0.png'.*max_compression_ratio = 100"):
        open_source(p)
    # the same archive passes with a looser limit, and a small member is never a bomb
    assert open_source(p, ArchiveLimits(max_compression_ratio=5000)).size("depth/0.png") == 8 * MiB
    q = tmp_path / "small.zip"
    with zipfile.ZipFile(q, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("zeros.txt", bytes(MiB - 1))
    assert open_source(q).size("zeros.txt") == MiB - 1


def test_tar_gz_bomb_by_compression_ratio_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "bomb.tgz"
    with tarfile.open(p, "w:gz") as tf:
        ti = tarfile.TarInfo("zeros.bin")
        ti.size = 64 * MiB  # ~64 KB of gzip
        tf.addfile(ti, io.BytesIO(bytes(ti.size)))
    assert p.stat().st_size < MiB
    with pytest.raises(ArchiveError, match="max_compression_ratio"):
        open_source(p)


def test_overlapping_zip_members_are_refused(tmp_path: Path) -> None:
    """Fifield's non-recursive zip bomb: central directory entries that share one compressed kernel."""
    p = tmp_path / "overlap.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("a.png", b"A" * 1000)
        zf.writestr("b.png", b"B" * 1000)
    data = bytearray(p.read_bytes())
    cd = [i for i in range(len(data)) if data[i : i + 4] == b"PK\x01\x02"]
    first_offset = data[cd[0] + 42 : cd[0] + 46]
    data[cd[1] + 42 : cd[1] + 46] = first_offset  # b.png now points at a.png's local header
    p.write_bytes(bytes(data))
    with pytest.raises(ArchiveError, match="overlap"):
        open_source(p)


def test_encrypted_zip_member_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "enc.zip"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("a.txt", "secret")
    data = bytearray(p.read_bytes())
    cd = data.index(b"PK\x01\x02")
    flags = struct.unpack_from("<H", data, cd + 8)[0] | 0x1
    struct.pack_into("<H", data, cd + 8, flags)
    p.write_bytes(bytes(data))
    with pytest.raises(ArchiveError, match=r"'a.txt' is encrypted"):
        open_source(p)


@pytest.mark.parametrize("kind", ["folder", "zip", "tar", "tar.gz"])
def test_member_count_size_and_total_limits(tmp_path: Path, kind: str) -> None:
    root = tmp_path / "seq"
    files = _tree(root)  # 5 files, largest 5000 bytes, total ~8.1 kB
    total = sum(len(v) for v in files.values())
    path = {
        "folder": lambda: root,
        "zip": lambda: _zip(root, tmp_path / "a.zip"),
        "tar": lambda: _tar(root, tmp_path / "a.tar"),
        "tar.gz": lambda: _tar(root, tmp_path / "a.tgz", mode="w:gz"),
    }[kind]()
    with pytest.raises(ArchiveError, match="max_members = 4"):
        open_source(path, ArchiveLimits(max_members=4))
    with pytest.raises(
        ArchiveError, match=r"'rgb/1.png' is 5000 bytes, over ArchiveLimits.max_member_bytes = 4999"
    ):
        open_source(path, ArchiveLimits(max_member_bytes=4999))
    with pytest.raises(ArchiveError, match=f"total size {total} bytes exceeds ArchiveLimits.max_total_bytes"):
        open_source(path, ArchiveLimits(max_total_bytes=total - 1))
    assert (
        len(open_source(path, ArchiveLimits(max_members=5, max_member_bytes=5000, max_total_bytes=total)))
        == 5
    )


def test_duplicate_members_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "dup.tar"
    with tarfile.open(p, "w") as tf:
        for data in (b"first", b"second"):
            ti = tarfile.TarInfo("rgb.txt")
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    with pytest.raises(ArchiveError, match=r"'rgb.txt' appears twice"):
        open_source(p)


def test_limits_are_validated() -> None:
    with pytest.raises(ArchiveError, match="max_members"):
        ArchiveLimits(max_members=0)
    with pytest.raises(ArchiveError, match="max_compression_ratio"):
        ArchiveLimits(max_compression_ratio=0.5)
    d = ArchiveLimits()
    assert d.max_total_bytes >= 8 * (1 << 30) and d.max_members >= 10_000  # a few-GB sequence fits


# ----------------------------------------------------------------------------------- corrupt input
def test_corrupt_zip_member_fails_on_read(tmp_path: Path) -> None:
    p = tmp_path / "crc.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("a.txt", b"hello world")
    data = bytearray(p.read_bytes())
    i = data.index(b"hello world")
    data[i] ^= 0xFF
    p.write_bytes(bytes(data))
    src = open_source(p)
    with pytest.raises(ArchiveError, match=r"a.txt: corrupt zip member.*CRC"):
        src.read_bytes("a.txt")


def test_truncated_tar_gz_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    _tree(root, big=MiB)
    p = _tar(root, tmp_path / "a.tgz", mode="w:gz")
    (tmp_path / "cut.tgz").write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ArchiveError, match=r"truncated|corrupt|unexpected end"):
        open_source(tmp_path / "cut.tgz")


def test_tar_gz_with_trailing_garbage_after_the_tar_still_reads(tmp_path: Path) -> None:
    """tarfile stops at the end-of-archive blocks, so bytes after them are never looked at."""
    root = tmp_path / "seq"
    files = _tree(root)
    p = _tar(root, tmp_path / "a.tgz", mode="w:gz")
    (tmp_path / "g.tgz").write_bytes(p.read_bytes() + b"garbage")
    src = open_source(tmp_path / "g.tgz")
    assert src.read_bytes("rgb/1.png") == files["rgb/1.png"]


@pytest.mark.parametrize(("mode", "match"), [("w:bz2", "bzip2/xz"), ("w:xz", "bzip2/xz")])
def test_other_compressions_are_refused(tmp_path: Path, mode: str, match: str) -> None:
    root = tmp_path / "seq"
    _tree(root)
    with pytest.raises(ArchiveError, match=match):
        open_source(_tar(root, tmp_path / "a.tar.x", mode=mode))


def test_unknown_files_and_missing_paths(tmp_path: Path) -> None:
    (tmp_path / "x.bin").write_bytes(b"\x00\x01garbage" * 100)
    with pytest.raises(ArchiveError, match=r"not a folder, \.zip, \.tar or \.tar\.gz"):
        open_source(tmp_path / "x.bin")
    with pytest.raises(ArchiveError, match="no such file or folder"):
        open_source(tmp_path / "missing.zip")
    (tmp_path / "bad.zip").write_bytes(b"PK\x03\x04" + b"\x00" * 40)
    with pytest.raises(ArchiveError, match="not a readable zip"):
        open_source(tmp_path / "bad.zip")


def test_read_text_names_the_line_of_invalid_utf8(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    root.mkdir()
    (root / "rgb.txt").write_bytes(b"line one\nline two\nbad \xff here\n")
    with pytest.raises(ArchiveError, match=r"rgb.txt:3: not UTF-8"):
        open_source(root).read_text("rgb.txt")
