"""slam_service.service.files: data directory layout, write_durable's fsync/rename order (observed through
os), put_frame's idempotency (same bytes -> duplicate, other bytes -> ConflictError, racing threads -> one
'created'), files-before-row (checked from an independent sqlite3 connection), recover() and crash
tests: child processes killed with SIGKILL at random and at chosen points, then recovered."""

from __future__ import annotations

import hashlib
import inspect
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from slam_service.service import files as files_module
from slam_service.service.files import (
    DataDir,
    FrameStore,
    RecoveryReport,
    content_sha256,
    sniff_extension,
    write_durable,
)
from slam_service.service.store import ANY_OWNER, ConflictError, NotFoundError, StoreError

REPO = Path(__file__).resolve().parents[2]
PNG = b"\x89PNG\r\n\x1a\n"
JPG = b"\xff\xd8\xff\xe0"


def frame_parts(seed: int, seq: int) -> dict[str, bytes]:
    """Deterministic stereo frame bytes (also run inside the crash-test children, by source)."""
    rng = np.random.default_rng([seed, seq])
    return {
        "image": b"\x89PNG\r\n\x1a\n" + rng.bytes(int(rng.integers(1_000, 200_000))),
        "right": rng.bytes(int(rng.integers(1, 50_000))),
    }


def oracle_sha256(parts: dict[str, bytes]) -> str:
    """The documented framing, spelled out independently: name NUL u64-be length bytes, names sorted."""
    blob = b"".join(n.encode() + b"\x00" + len(parts[n]).to_bytes(8, "big") + parts[n] for n in sorted(parts))
    return hashlib.sha256(blob).hexdigest()


@pytest.fixture
def fs(tmp_path: Path) -> Iterator[FrameStore]:
    f = FrameStore.open(tmp_path / "data")
    yield f
    f.close()


def _files_under(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


def _frame_files(fs: FrameStore) -> set[str]:
    return _files_under(fs.data_dir.root) - {"slam.db", "slam.db-wal", "slam.db-shm"}


# -- helpers and layout ------------------------------------------------------------------------------


def test_sniff_extension_and_content_digest() -> None:
    assert [sniff_extension(b) for b in (PNG + b"x", JPG + b"x", b"P5\n1 1\n255\n\x00", b"??")] == [
        "png",
        "jpg",
        "pgm",
        "bin",
    ]
    parts = {"right": b"\x00\x01", "image": PNG}
    assert content_sha256(parts) == oracle_sha256(parts)
    # The framing keeps part boundaries: moving a byte from one part to the other changes the digest.
    assert content_sha256({"image": b"ab", "right": b"c"}) != content_sha256({"image": b"a", "right": b"bc"})


def test_data_dir_paths_and_session_id_check(tmp_path: Path) -> None:
    d = DataDir(tmp_path)
    root = tmp_path.resolve()
    assert d.db_path == root / "slam.db"
    digest = "0123456789abcdef" * 4
    assert (
        d.frame_path("s1", 42, "depth", "png", digest)
        == root / "sessions/s1/frames/0000000042.depth.0123456789abcdef.png"
    )
    assert d.snapshots_dir("s1") == root / "sessions/s1/snapshots"
    assert d.logs_dir("s1") == root / "sessions/s1/logs"
    assert d.exports_dir("s1") == root / "sessions/s1/exports"
    for bad in ("../etc", "a/b", "", "x" * 65, "a b"):
        with pytest.raises(StoreError, match="session id must match"):
            d.session_dir(bad)
    with pytest.raises(StoreError, match="escapes the data directory"):
        d.resolve("../outside")


def test_write_durable_fsyncs_file_then_renames_then_fsyncs_dir(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "deep" / "dir" / "out.bin"
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src: str | Path, dst: str | Path) -> None:
        events.append(("replace", f"{src} -> {dst}"))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    write_durable(target, b"first")
    write_durable(target, b"second")
    assert target.read_bytes() == b"second"
    assert os.listdir(target.parent) == ["out.bin"]  # no temporary file left
    last = events[-3:]
    assert last[0][0] == "fsync" and ".out.bin.tmp-" in last[0][1]  # the data, under its temporary name
    assert last[1][0] == "replace" and last[1][1].endswith(f"-> {target}")
    assert last[2] == ("fsync", str(target.parent))  # the rename itself made durable
    # The directories created on the way were fsynced in their parents.
    assert ("fsync", str(tmp_path)) in events and ("fsync", str(tmp_path / "deep")) in events


# -- put_frame --------------------------------------------------------------------------------------------


def test_put_frame_layout_bytes_and_digest(fs: FrameStore) -> None:
    s = fs.store.create_session("rgbd", {}, owner_key_id=None)
    parts = {"image": JPG + b"rgb", "depth": PNG + b"\x00\x10" * 50}
    r = fs.put_frame(s.id, 3, 1_305_031_102_175_304_000, parts)
    assert r.status == "created"
    rec = r.record
    name = oracle_sha256(parts)[:16]  # files are named by the frame's content digest
    assert rec.parts["image"].path == f"sessions/{s.id}/frames/0000000003.image.{name}.jpg"
    assert rec.parts["depth"].path == f"sessions/{s.id}/frames/0000000003.depth.{name}.png"
    assert {k: p.size for k, p in rec.parts.items()} == {"image": 7, "depth": 108}
    assert rec.sha256 == oracle_sha256(parts)
    root = fs.data_dir.root
    assert (root / rec.parts["image"].path).read_bytes() == parts["image"]
    assert (root / rec.parts["depth"].path).read_bytes() == parts["depth"]
    assert fs.store.get_frame(s.id, 3) == rec
    assert fs.read_frame(s.id, 3).parts == parts
    msg = fs.frame_message(rec)
    assert (msg.seq, msg.t_ns, msg.right) == (3, 1_305_031_102_175_304_000, None)
    assert msg.image.load() == parts["image"]
    assert msg.depth is not None and msg.depth.load() == parts["depth"]


def test_put_frame_is_idempotent(fs: FrameStore) -> None:
    s = fs.store.create_session("stereo", {}, owner_key_id=None)
    parts = frame_parts(0, 5)
    first = fs.put_frame(s.id, 5, 100, parts)
    files_before = {p: (fs.data_dir.root / p).stat().st_mtime_ns for p in _frame_files(fs)}
    again = fs.put_frame(s.id, 5, 100, dict(parts))
    assert (first.status, again.status) == ("created", "duplicate")
    assert again.record == first.record
    with pytest.raises(ConflictError, match=rf"frame seq 5 of session '{s.id}'.*content sha256"):
        fs.put_frame(s.id, 5, 100, {"image": parts["image"], "right": parts["right"] + b"!"})
    with pytest.raises(ConflictError, match=rf"frame seq 5 of session '{s.id}'.*t_ns 101 sent, 100 stored"):
        fs.put_frame(s.id, 5, 101, parts)
    # Neither the duplicate nor the conflicts touched the files.
    assert {p: (fs.data_dir.root / p).stat().st_mtime_ns for p in _frame_files(fs)} == files_before
    assert fs.read_frame(s.id, 5).parts == parts


def test_put_frame_input_errors(fs: FrameStore) -> None:
    mono = fs.store.create_session("mono", {}, owner_key_id=None)
    stereo = fs.store.create_session("stereo-inertial", {}, owner_key_id=None)
    with pytest.raises(StoreError, match=r"\(mono\) takes frame parts \['image'\], got \['image', 'right'\]"):
        fs.put_frame(mono.id, 0, 0, {"image": PNG, "right": PNG})
    with pytest.raises(StoreError, match=r"\(stereo-inertial\) takes frame parts \['image', 'right'\]"):
        fs.put_frame(stereo.id, 0, 0, {"image": PNG})
    with pytest.raises(StoreError, match="frame part 'image' must be non-empty bytes"):
        fs.put_frame(mono.id, 0, 0, {"image": b""})
    with pytest.raises(StoreError, match="frame seq must be an integer"):
        fs.put_frame(mono.id, -1, 0, {"image": PNG})
    with pytest.raises(StoreError, match="frame t_ns must be an integer"):
        fs.put_frame(mono.id, 0, 1.5, {"image": PNG})  # type: ignore[arg-type]
    with pytest.raises(NotFoundError, match="session 'nope' not found"):
        fs.put_frame("nope", 0, 0, {"image": PNG})
    fs.store.set_session_state(mono.id, "closed", owner=ANY_OWNER)
    with pytest.raises(ConflictError, match="is closed"):
        fs.put_frame(mono.id, 0, 0, {"image": PNG})
    assert _frame_files(fs) == set()  # nothing was left behind by the refused puts


def test_files_are_in_place_before_the_row_is_committed(
    fs: FrameStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    s = fs.store.create_session("stereo", {}, owner_key_id=None)
    parts = frame_parts(1, 0)
    seen: list[tuple[bool, bool]] = []
    real = files_module.fsync_dir

    def fsync_dir(path: Path) -> None:
        real(path)
        if path.name == "frames":  # the publish step: the files are renamed into place
            raw = sqlite3.connect(fs.data_dir.db_path)
            row = raw.execute("SELECT 1 FROM frames WHERE session_id = ? AND seq = 0", (s.id,)).fetchone()
            raw.close()
            image = fs.data_dir.frame_path(s.id, 0, "image", "png", oracle_sha256(parts))
            on_disk = image.read_bytes() == parts["image"]
            seen.append((on_disk, row is not None))

    monkeypatch.setattr(files_module, "fsync_dir", fsync_dir)
    fs.put_frame(s.id, 0, 0, parts)
    assert seen == [(True, False)]  # files durable and in place, row not yet visible
    raw = sqlite3.connect(fs.data_dir.db_path)
    assert raw.execute("SELECT sha256 FROM frames WHERE seq = 0").fetchone()[0] == oracle_sha256(parts)
    raw.close()


def _race(
    fs: FrameStore, session_id: str, seq: int, variants: list[dict[str, bytes]]
) -> list[tuple[int, str]]:
    """Put ``variants[i]`` as frame ``seq`` from thread i, all released at once; returns (i, outcome)."""
    outcomes: list[tuple[int, str]] = []
    barrier = threading.Barrier(len(variants))

    def put(i: int) -> None:
        barrier.wait()
        try:
            outcomes.append((i, fs.put_frame(session_id, seq, 7, variants[i]).status))
        except ConflictError as e:
            named = f"frame seq {seq} of session '{session_id}'" in str(e)
            outcomes.append((i, "conflict" if named else f"unnamed conflict: {e}"))
        except Exception as e:  # reported through the outcomes, not lost in the thread
            outcomes.append((i, repr(e)))

    threads = [threading.Thread(target=put, args=(i,)) for i in range(len(variants))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return outcomes


@pytest.mark.parametrize("same_bytes", [True, False])
def test_racing_puts_of_one_seq_have_one_winner(fs: FrameStore, same_bytes: bool) -> None:
    s = fs.store.create_session("stereo", {}, owner_key_id=None)
    n = 6
    loser = "duplicate" if same_bytes else "conflict"
    for seq in range(4):
        variants = [frame_parts(0 if same_bytes else i, seq) for i in range(n)]
        outcomes = _race(fs, s.id, seq, variants)
        assert sorted(o for _, o in outcomes) == sorted(["created"] + [loser] * (n - 1))
        winner = next(i for i, o in outcomes if o == "created")
        assert fs.read_frame(s.id, seq).parts == variants[winner]  # the files are the winner's bytes
    assert fs.recover().removed_temporary == []
    assert _frame_files(fs) == {p.path for f in fs.store.list_frames(s.id) for p in f.parts.values()}


def test_read_frame_detects_damaged_files(fs: FrameStore) -> None:
    s = fs.store.create_session("mono", {}, owner_key_id=None)
    rec = fs.put_frame(s.id, 0, 0, {"image": PNG + b"abcdef"}).record
    path = fs.data_dir.root / rec.parts["image"].path
    path.write_bytes(PNG + b"abcdeF")
    with pytest.raises(StoreError, match=f"frame seq 0 of session '{s.id}': content sha256 does not match"):
        fs.read_frame(s.id, 0)
    assert fs.read_frame(s.id, 0, verify=False).parts["image"].endswith(b"F")
    path.write_bytes(PNG)
    with pytest.raises(StoreError, match="has 8 bytes, the index says 14"):
        fs.read_frame(s.id, 0)


# -- snapshots, deletion, recovery ------------------------------------------------------------------------


def test_snapshots_round_trip_and_replace(fs: FrameStore) -> None:
    s = fs.store.create_session("mono", {}, owner_key_id=None)
    a = fs.put_snapshot(s.id, 10, b"state-a")
    assert fs.read_snapshot(a) == b"state-a" and a.sha256 == hashlib.sha256(b"state-a").hexdigest()
    b = fs.put_snapshot(s.id, 10, b"state-b")
    assert not (fs.data_dir.root / a.path).exists()  # the replaced file is gone
    assert fs.store.latest_snapshot(s.id) == b and fs.read_snapshot(b) == b"state-b"
    (fs.data_dir.root / b.path).write_bytes(b"state-X")
    with pytest.raises(StoreError, match="sha256 does not match"):
        fs.read_snapshot(b)


def test_delete_session_removes_rows_and_files(fs: FrameStore) -> None:
    s = fs.store.create_session("mono", {}, owner_key_id="k")
    fs.put_frame(s.id, 0, 0, {"image": PNG})
    fs.put_snapshot(s.id, 0, b"snap")
    with pytest.raises(NotFoundError):
        fs.delete_session(s.id, owner="other")
    assert fs.data_dir.session_dir(s.id).is_dir()
    fs.delete_session(s.id, owner="k")
    assert not fs.data_dir.session_dir(s.id).exists()
    assert fs.store.find_frame(s.id, 0) is None


def test_recover_removes_orphans_and_reports_missing_files(fs: FrameStore) -> None:
    s = fs.store.create_session("mono", {}, owner_key_id=None)
    kept = fs.put_frame(s.id, 0, 0, {"image": PNG + b"0"}).record
    gone = fs.put_frame(s.id, 1, 1, {"image": PNG + b"1"}).record
    snap = fs.put_snapshot(s.id, 0, b"snap")
    frames = fs.data_dir.frames_dir(s.id)
    (frames / "0000000002.image.png").write_bytes(PNG)  # published, row never committed
    (frames / ".0000000003.image.png.tmp-abc123").write_bytes(PNG)  # staged, never published
    (fs.data_dir.snapshots_dir(s.id) / "0000000005-dead.snap").write_bytes(b"x")
    fs.data_dir.exports_dir(s.id).mkdir()
    (fs.data_dir.exports_dir(s.id) / "trajectory.tum").write_text("kept: exports are not indexed")
    deleted = fs.data_dir.sessions_dir / "0123abcd"  # a session whose row was deleted before its files
    (deleted / "frames").mkdir(parents=True)
    (deleted / "frames" / "0000000000.image.png").write_bytes(PNG)
    (fs.data_dir.root / gone.parts["image"].path).unlink()  # simulated loss: must be reported
    report = fs.recover()
    assert report.removed_orphans == [
        f"sessions/{s.id}/frames/0000000002.image.png",
        f"sessions/{s.id}/snapshots/0000000005-dead.snap",
    ]
    assert report.removed_temporary == [f"sessions/{s.id}/frames/.0000000003.image.png.tmp-abc123"]
    assert report.removed_session_dirs == ["sessions/0123abcd"]
    assert report.missing == [f"{gone.parts['image'].path}: missing"]
    assert _frame_files(fs) == {
        kept.parts["image"].path,
        snap.path,
        f"sessions/{s.id}/exports/trajectory.tum",
    }
    assert fs.recover().removed_orphans == []  # idempotent


# -- crash tests: SIGKILL in a child process, recovery in the parent ---------------------------------------

_CHILD = """
import os, signal, sys
import numpy as np
from slam_service.service import files
from slam_service.service.files import FrameStore

{frame_parts}

root, session_id, seed, die_at, die_seq = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
fs = FrameStore.open(root)

def dying(real, countdown):
    # Kill this process, at a chosen point of the put of frame die_seq, on the countdown-th call.
    calls = [0]
    def wrapper(*args, **kwargs):
        result = real(*args, **kwargs)
        if current[0] == die_seq:
            calls[0] += 1
            if calls[0] == countdown:
                os.kill(os.getpid(), signal.SIGKILL)
        return result
    return wrapper

current = [-1]
if die_at == "staged":  # the first part is fsynced under its temporary name
    files._stage = dying(files._stage, 1)
elif die_at == "renamed":  # one part renamed into place, the other still temporary
    files.os.replace = dying(os.replace, 1)
elif die_at == "published":  # both parts in place and the directory fsynced, no row yet
    files.fsync_dir = dying(files.fsync_dir, 1)

for seq in range(100_000):
    current[0] = seq
    fs.put_frame(session_id, seq, 1_000_000 + seq, frame_parts(seed, seq))
    sys.stdout.write(f"{{seq}}\\n")  # acknowledged only once put_frame has returned
    sys.stdout.flush()
"""


def _start_child(
    root: Path, session_id: str, seed: int, die_at: str = "never", die_seq: int = -1
) -> subprocess.Popen[str]:
    code = _CHILD.format(frame_parts=textwrap.dedent(inspect.getsource(frame_parts)))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-c", code, str(root), session_id, str(seed), die_at, str(die_seq)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def _check_recovered(
    root: Path, session_id: str, seed: int, acked: list[int]
) -> tuple[RecoveryReport, list[int]]:
    """recover(), then: every acknowledged frame is intact, every row has its files, no stray file."""
    fs = FrameStore.open(root)
    try:
        report = fs.recover()
        assert report.missing == []
        rows = fs.store.list_frames(session_id)
        seqs = [r.seq for r in rows]
        assert seqs == list(range(len(seqs)))  # the child puts in order: committed rows are a prefix
        assert set(acked) <= set(seqs)
        for r in rows:  # acknowledged, or committed just before the kill: either way complete and correct
            want = frame_parts(seed, r.seq)
            assert r.sha256 == oracle_sha256(want) and r.t_ns == 1_000_000 + r.seq
            for name, part in r.parts.items():
                assert (root / part.path).read_bytes() == want[name]
        frames_dir = fs.data_dir.frames_dir(session_id)
        on_disk = {p.name for p in frames_dir.iterdir()} if frames_dir.is_dir() else set()
        assert on_disk == {Path(p.path).name for r in rows for p in r.parts.values()}  # orphans, temps gone
    finally:
        fs.close()
    return report, seqs


def _new_session(root: Path) -> str:
    fs = FrameStore.open(root)
    sid = fs.store.create_session("stereo", {}, owner_key_id=None).id
    fs.close()
    return sid


@pytest.mark.parametrize("seed", range(6))
def test_sigkill_at_random_points_loses_no_acknowledged_frame(tmp_path: Path, seed: int) -> None:
    root = tmp_path / "data"
    sid = _new_session(root)
    rng = np.random.default_rng(seed)
    wait_acks, delay = int(rng.integers(0, 10)), float(rng.uniform(0.0, 0.03))
    child = _start_child(root, sid, seed)
    assert child.stdout is not None
    acked: list[int] = []
    while len(acked) < wait_acks:
        line = child.stdout.readline()
        if not line:
            break  # the child died on its own: the return code check below shows its stderr
        acked.append(int(line))
    time.sleep(delay)  # the kill lands anywhere in the following puts (staging, publishing, committing)
    child.send_signal(signal.SIGKILL)
    out, err = child.communicate(timeout=120)
    acked += [int(x) for x in out.split()]  # acks written before the kill, still in the pipe
    assert child.returncode == -signal.SIGKILL, err
    _check_recovered(root, sid, seed, acked)


def _names(seed: int, seq: int) -> tuple[str, str]:
    """The file names of frame ``seq``'s parts (image, right): named by the content digest."""
    d = oracle_sha256(frame_parts(seed, seq))[:16]
    return f"{seq:010d}.image.{d}.png", f"{seq:010d}.right.{d}.bin"


@pytest.mark.parametrize(
    ("die_at", "leftovers"),
    [
        ("staged", {".{image}.tmp-"}),
        ("renamed", {"{image}", ".{right}.tmp-"}),
        ("published", {"{image}", "{right}"}),
    ],
)
def test_sigkill_inside_a_put_commits_nothing_and_recover_cleans_up(
    tmp_path: Path, die_at: str, leftovers: set[str]
) -> None:
    root = tmp_path / "data"
    sid = _new_session(root)
    child = _start_child(root, sid, 11, die_at, 3)
    out, err = child.communicate(timeout=120)
    assert child.returncode == -signal.SIGKILL, err
    assert [int(x) for x in out.split()] == [0, 1, 2]
    image, right = _names(11, 3)
    leftovers = {n.format(image=image, right=right) for n in leftovers}
    frames_dir = DataDir(root).frames_dir(sid)
    committed = {n for i in range(3) for n in _names(11, i)}
    left = {p.name for p in frames_dir.iterdir()} - committed
    assert {n[: n.index(".tmp-") + 5] if ".tmp-" in n else n for n in left} == leftovers
    report, seqs = _check_recovered(root, sid, 11, [0, 1, 2])
    assert seqs == [0, 1, 2]  # the killed put committed no row
    removed = {Path(p).name for p in report.removed_orphans + report.removed_temporary}
    assert removed == left
