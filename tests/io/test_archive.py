"""slam_service.io.archive: zip, tar and tar.gz read in place within the limits, and open_source over every
kind of sequence source (a folder too).

Oracles: the bytes written to disk / into the archive by the standard library, read back here.
"""

from __future__ import annotations

import gzip
import io
import random
import stat
import struct
import tarfile
import threading
import zipfile
from pathlib import Path

import pytest

from slam_service.io.archive import TarSource, open_source
from slam_service.io.sequence_source import ArchiveError, ArchiveLimits, SequenceSource
from tests.support.trees import random_tree

MiB = 1 << 20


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
    return root, random_tree(root)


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
    files = random_tree(root, seed=3, big=3 * MiB)  # incompressible: ~3 checkpoints of 1 MiB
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
    files = random_tree(root, seed=5, big=2 * MiB)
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
    files = random_tree(root)  # 5 files, largest 5000 bytes, total ~8.1 kB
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
    random_tree(root, big=MiB)
    p = _tar(root, tmp_path / "a.tgz", mode="w:gz")
    (tmp_path / "cut.tgz").write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ArchiveError, match=r"truncated|corrupt|unexpected end"):
        open_source(tmp_path / "cut.tgz")


def test_tar_gz_with_trailing_garbage_after_the_tar_still_reads(tmp_path: Path) -> None:
    """tarfile stops at the end-of-archive blocks, so bytes after them are never looked at."""
    root = tmp_path / "seq"
    files = random_tree(root)
    p = _tar(root, tmp_path / "a.tgz", mode="w:gz")
    (tmp_path / "g.tgz").write_bytes(p.read_bytes() + b"garbage")
    src = open_source(tmp_path / "g.tgz")
    assert src.read_bytes("rgb/1.png") == files["rgb/1.png"]


@pytest.mark.parametrize(("mode", "match"), [("w:bz2", "bzip2/xz"), ("w:xz", "bzip2/xz")])
def test_other_compressions_are_refused(tmp_path: Path, mode: str, match: str) -> None:
    root = tmp_path / "seq"
    random_tree(root)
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
