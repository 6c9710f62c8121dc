"""slam_service.service.files and .segment: the segment's record format (parsed here independently with
struct / zlib / json), put_frame's idempotency (same bytes -> duplicate, other bytes -> ConflictError,
racing threads -> one 'created'), record-flushed-before-row (checked from an independent sqlite3
connection), recover() (torn tails, lost rows indexed again, void records, closed sessions) and crash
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

from slam_service.service import segment
from slam_service.service.files import FrameStore, RecoveryReport, content_sha256
from slam_service.service.store import (
    ANY_OWNER,
    ConflictError,
    FrameOrderConflict,
    FramePart,
    FrameRecord,
    FrameTimeConflict,
    NotFoundError,
    StoreError,
)
from tests.support.segment_records import parse_records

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


def parse_segment(path: Path) -> list[dict[str, object]]:
    """The segment's records read by the independent parser, without their end offsets."""
    return [{k: v for k, v in r.items() if k != "end"} for r in parse_records(path.read_bytes())]


def read_part(root: Path, part: object) -> bytes:
    """A part's bytes straight from its file span (FramePart: path, size, offset)."""
    blob = (root / part.path).read_bytes()  # type: ignore[attr-defined]
    return blob[part.offset : part.offset + part.size]  # type: ignore[attr-defined]


# -- helpers and layout ------------------------------------------------------------------------------


def test_content_digest() -> None:
    parts = {"right": b"\x00\x01", "image": PNG}
    assert content_sha256(parts) == oracle_sha256(parts)
    # The framing keeps part boundaries: moving a byte from one part to the other changes the digest.
    assert content_sha256({"image": b"ab", "right": b"c"}) != content_sha256({"image": b"a", "right": b"bc"})


# -- put_frame --------------------------------------------------------------------------------------------


def test_put_frame_layout_bytes_and_digest(fs: FrameStore) -> None:
    s = fs.store.create_session("rgbd", {}, owner_key_id=None)
    parts = {"image": JPG + b"rgb", "depth": PNG + b"\x00\x10" * 50}
    r = fs.put_frame(s.id, 3, 1_305_031_102_175_304_000, parts)
    assert r.status == "created"
    rec = r.record
    seg = f"sessions/{s.id}/frames/frames.seg"
    assert {p.path for p in rec.parts.values()} == {seg}
    assert {k: p.size for k, p in rec.parts.items()} == {"image": 7, "depth": 108}
    assert rec.sha256 == oracle_sha256(parts)
    root = fs.data_dir.root
    assert read_part(root, rec.parts["image"]) == parts["image"]
    assert read_part(root, rec.parts["depth"]) == parts["depth"]
    (record,) = parse_segment(root / seg)
    assert record == {
        "live": True,
        "seq": 3,
        "t_ns": 1_305_031_102_175_304_000,
        "sha256": oracle_sha256(parts),
        "parts": [["depth", 108], ["image", 7]],
        "written_ns": rec.committed_ns,
        "bytes": parts,
    }
    assert fs.store.get_frame(s.id, 3) == rec
    assert fs.read_frame(s.id, 3).parts == parts
    msg = fs.frame_message(rec)
    assert (msg.seq, msg.t_ns, msg.right) == (3, 1_305_031_102_175_304_000, None)
    assert msg.image.load() == parts["image"]
    assert msg.image.name.startswith(f"{seg}[") and "(seq 3 image)" in msg.image.name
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
    # Neither the duplicate nor the conflicts touched the segment.
    assert {p: (fs.data_dir.root / p).stat().st_mtime_ns for p in _frame_files(fs)} == files_before
    assert len(parse_segment(fs.data_dir.segment_path(s.id))) == 1
    assert fs.read_frame(s.id, 5).parts == parts


def test_put_frame_in_order_refuses_a_lower_seq_or_a_stamp_not_later_before_writing(fs: FrameStore) -> None:
    s = fs.store.create_session("mono", {}, owner_key_id=None)
    assert fs.put_frame(s.id, 1, 1_000_000_000, {"image": PNG + b"1"}, in_order=True).status == "created"
    segment_before = fs.data_dir.segment_path(s.id).read_bytes()
    for t_ns in (500_000_000, 1_000_000_000):  # backwards; the same stamp
        with pytest.raises(FrameTimeConflict, match=r"seq 2 .* not after seq 1's 1\.000000000 s"):
            fs.put_frame(s.id, 2, t_ns, {"image": PNG + b"2"}, in_order=True)
    with pytest.raises(FrameOrderConflict):
        fs.put_frame(s.id, 0, 2_000_000_000, {"image": PNG + b"0"}, in_order=True)
    # refused before a byte was written: the segment is as it was
    assert fs.data_dir.segment_path(s.id).read_bytes() == segment_before
    assert fs.put_frame(s.id, 1, 1_000_000_000, {"image": PNG + b"1"}, in_order=True).status == "duplicate"
    assert fs.put_frame(s.id, 2, 1_000_000_001, {"image": PNG + b"2"}, in_order=True).status == "created"
    assert [f.t_ns for f in fs.store.list_frames(s.id)] == [1_000_000_000, 1_000_000_001]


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


def test_the_record_is_flushed_before_the_row_is_committed_without_a_wal_fsync(
    fs: FrameStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    s = fs.store.create_session("stereo", {}, owner_key_id=None)
    parts = frame_parts(1, 0)
    seen: list[tuple[bool, bool]] = []
    real = os.fdatasync

    def fdatasync(fd: int) -> None:
        real(fd)
        raw = sqlite3.connect(fs.data_dir.db_path)
        row = raw.execute("SELECT 1 FROM frames WHERE session_id = ? AND seq = 0", (s.id,)).fetchone()
        raw.close()
        records = parse_segment(fs.data_dir.segment_path(s.id))
        seen.append((records[-1]["bytes"] == parts, row is not None))

    monkeypatch.setattr(segment.os, "fdatasync", fdatasync)
    fs.put_frame(s.id, 0, 0, parts)
    assert seen == [(True, False)]  # one flush: the record whole on disk, the row not yet visible
    raw = sqlite3.connect(fs.data_dir.db_path)
    assert raw.execute("SELECT sha256 FROM frames WHERE seq = 0").fetchone()[0] == oracle_sha256(parts)
    raw.close()
    # The other writes of the store keep synchronous=FULL (the frame insert switches it back).
    assert fs.store.db.connection().execute("PRAGMA synchronous").fetchone()[0] == 2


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
        assert fs.read_frame(s.id, seq).parts == variants[winner]  # the stored bytes are the winner's
    assert fs.recover() == RecoveryReport()
    assert _frame_files(fs) == {p.path for f in fs.store.list_frames(s.id) for p in f.parts.values()}
    # The losers saw the winner's row before writing: one live record per seq, nothing else.
    assert [(r["seq"], r["live"]) for r in parse_segment(fs.data_dir.segment_path(s.id))] == [
        (seq, True) for seq in range(4)
    ]


def test_read_frame_detects_damaged_files(fs: FrameStore) -> None:
    s = fs.store.create_session("mono", {}, owner_key_id=None)
    rec = fs.put_frame(s.id, 0, 0, {"image": PNG + b"abcdef"}).record
    part = rec.parts["image"]
    path = fs.data_dir.root / part.path
    blob = path.read_bytes()
    path.write_bytes(blob[:-1] + b"F")
    with pytest.raises(StoreError, match=f"frame seq 0 of session '{s.id}': content sha256 does not match"):
        fs.read_frame(s.id, 0)
    assert fs.read_frame(s.id, 0, verify=False).parts["image"].endswith(b"F")
    path.write_bytes(blob[: part.offset + 8])
    with pytest.raises(
        StoreError, match=f"cannot read its image: .*8 bytes at offset {part.offset}, the index says 14"
    ):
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
    assert str(fs.data_dir.segment_path(s.id)) not in segment._locks  # no lock kept for a deleted session
    assert fs.store.find_frame(s.id, 0) is None


def test_recover_removes_orphans_and_reports_missing_files(fs: FrameStore) -> None:
    s = fs.store.create_session("mono", {}, owner_key_id=None)
    kept = fs.put_frame(s.id, 0, 0, {"image": PNG + b"0"}).record
    gone = fs.put_frame(s.id, 1, 1, {"image": PNG + b"1" * 100}).record
    snap = fs.put_snapshot(s.id, 0, b"snap")
    frames = fs.data_dir.frames_dir(s.id)
    # A version-1 frame (a file per part, offset 0) with its row: still read, kept.
    v1 = frames / "0000000005.image.0123456789abcdef.png"
    v1.write_bytes(PNG + b"5")
    old = FrameRecord(
        s.id, 5, 5, content_sha256({"image": PNG + b"5"}), {"image": FramePart(fs.data_dir.relative(v1), 9)}
    )
    fs.store.commit_frame(old)
    assert fs.read_frame(s.id, 5).parts == {"image": PNG + b"5"}
    (frames / "0000000002.image.png").write_bytes(PNG)  # a version-1 file whose row was never committed
    (frames / ".0000000003.image.png.tmp-abc123").write_bytes(PNG)  # staged, never published
    (fs.data_dir.snapshots_dir(s.id) / "0000000005-dead.snap").write_bytes(b"x")
    fs.data_dir.exports_dir(s.id).mkdir()
    (fs.data_dir.exports_dir(s.id) / "trajectory.tum").write_text("kept: exports are not indexed")
    deleted = fs.data_dir.sessions_dir / "0123abcd"  # a session whose row was deleted before its files
    (deleted / "frames").mkdir(parents=True)
    (deleted / "frames" / "frames.seg").write_bytes(b"SSF1")
    seg = fs.data_dir.segment_path(s.id)
    cut = gone.parts["image"].offset + 50
    with open(seg, "r+b") as f:  # simulated loss of frame 1's bytes: must be reported
        f.truncate(cut)
    report = fs.recover()
    assert report.removed_orphans == [
        f"sessions/{s.id}/frames/0000000002.image.png",
        f"sessions/{s.id}/snapshots/0000000005-dead.snap",
    ]
    assert report.removed_temporary == [f"sessions/{s.id}/frames/.0000000003.image.png.tmp-abc123"]
    assert report.removed_session_dirs == ["sessions/0123abcd"]
    # The torn record is a stored row's: never cut further (its bytes are reported missing, not removed).
    assert report.truncated == []
    assert report.missing == [
        f"{gone.parts['image'].path}: {cut} bytes, the index needs {cut - 50 + gone.parts['image'].size}"
    ]
    assert seg.stat().st_size == cut
    assert _frame_files(fs) == {
        kept.parts["image"].path,
        old.parts["image"].path,
        snap.path,
        f"sessions/{s.id}/exports/trajectory.tum",
    }
    again = fs.recover()  # idempotent
    assert (again.removed_orphans, again.truncated, again.reindexed) == ([], [], [])


def _drop_rows(fs: FrameStore, session_id: str, seqs: list[int]) -> None:
    """What a power loss does to frame rows committed without their own WAL fsync: they are gone."""
    raw = sqlite3.connect(fs.data_dir.db_path)
    raw.executemany("DELETE FROM frames WHERE session_id = ? AND seq = ?", [(session_id, q) for q in seqs])
    raw.commit()
    raw.close()


def test_recover_indexes_again_the_frames_whose_rows_were_lost(fs: FrameStore) -> None:
    s = fs.store.create_session("stereo", {}, owner_key_id=None)
    before = {seq: fs.put_frame(s.id, seq, 1_000 + seq, frame_parts(3, seq)).record for seq in range(5)}
    _drop_rows(fs, s.id, [2, 4])
    assert [f.seq for f in fs.store.list_frames(s.id)] == [0, 1, 3]
    report = fs.recover()
    seg = f"sessions/{s.id}/frames/frames.seg"
    assert report.reindexed == [f"{seg}: seq 2", f"{seg}: seq 4"]
    assert (report.missing, report.truncated, report.unreadable, report.removed_orphans) == ([], [], [], [])
    assert fs.store.list_frames(s.id) == list(before.values())  # spans, digest, t_ns and time of writing
    for seq in range(5):
        assert fs.read_frame(s.id, seq).parts == frame_parts(3, seq)
    assert fs.recover() == RecoveryReport()


def test_recover_never_indexes_void_records_torn_tails_or_closed_sessions(
    fs: FrameStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    s = fs.store.create_session("stereo", {}, owner_key_id=None)
    fs.put_frame(s.id, 0, 0, frame_parts(4, 0))

    def refuse(*args: object, **kwargs: object) -> None:
        raise StoreError("the disk of the database is full")

    with monkeypatch.context() as m:  # a put that fails after its append voids its record
        m.setattr(fs.store, "commit_frame", refuse)
        with pytest.raises(StoreError, match="disk of the database is full"):
            fs.put_frame(s.id, 1, 1, frame_parts(4, 1))
    seg = fs.data_dir.segment_path(s.id)
    assert [(r["seq"], r["live"]) for r in parse_segment(seg)] == [(0, True), (1, False)]
    whole = seg.stat().st_size
    fs.put_frame(s.id, 2, 2, frame_parts(4, 2))
    record = seg.read_bytes()[whole:]
    with open(seg, "ab") as f:  # a torn last record (a crash inside its write)
        f.write(record[: len(record) // 2])
    _drop_rows(fs, s.id, [2])
    # A record whose bytes did not reach the disk whole (a power loss before its flush returned): its
    # digest says so, and it is not indexed.
    other = fs.store.create_session("mono", {}, owner_key_id=None)
    fs.put_frame(other.id, 0, 0, {"image": PNG + b"abc"})
    _drop_rows(fs, other.id, [0])
    other_seg = fs.data_dir.segment_path(other.id)
    other_seg.write_bytes(other_seg.read_bytes()[:-1] + b"X")
    other_size = other_seg.stat().st_size
    closed = fs.store.create_session("mono", {}, owner_key_id=None)
    fs.put_frame(closed.id, 0, 0, {"image": PNG})
    _drop_rows(fs, closed.id, [0])
    fs.store.set_session_state(closed.id, "closed", owner=ANY_OWNER)
    report = fs.recover()
    assert sorted(report.truncated) == sorted(
        [
            f"{fs.data_dir.relative(seg)}: {len(record) // 2} bytes at {whole + len(record)}",
            f"{fs.data_dir.relative(other_seg)}: {other_size} bytes at 0",  # was that unusable record
        ]
    )
    assert report.reindexed == [f"{fs.data_dir.relative(seg)}: seq 2"]  # not the void seq 1
    assert report.unreadable == [
        f"{fs.data_dir.relative(other_seg)}: seq 0 at 0: bytes do not match the digest"
    ]
    assert [f.seq for f in fs.store.list_frames(s.id)] == [0, 2]
    assert fs.store.list_frames(other.id) == [] and fs.store.list_frames(closed.id) == []
    assert seg.stat().st_size == whole + len(record)


def test_a_failed_append_is_taken_back_and_garbage_between_records_is_skipped(
    fs: FrameStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    s = fs.store.create_session("stereo", {}, owner_key_id=None)
    fs.put_frame(s.id, 0, 0, frame_parts(5, 0))
    seg = fs.data_dir.segment_path(s.id)
    whole = seg.stat().st_size
    real = os.pwritev

    def disk_full(fd: int, buffers: list[bytes], offset: int) -> int:
        real(fd, [b"".join(buffers)[:1000]], offset)  # part of the record reached the file
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(segment.os, "pwritev", disk_full)
        with pytest.raises(StoreError, match=rf"cannot write frame seq 1 .*{seg.name}.*No space left"):
            fs.put_frame(s.id, 1, 1, frame_parts(5, 1))
    assert seg.stat().st_size == whole  # taken back: the segment is whole records only
    assert fs.store.find_frame(s.id, 1) is None
    # Should bytes that are not a record stay (the take-back failed too), the scan resumes after them.
    with open(seg, "ab") as f:
        f.write(b"SSF1 not a record" * 100)
    garbage = seg.stat().st_size - whole
    after = fs.put_frame(s.id, 1, 1, frame_parts(5, 1)).record
    _drop_rows(fs, s.id, [1])
    report = fs.recover()
    rel = fs.data_dir.relative(seg)
    assert report.unreadable == [f"{rel}: {garbage} bytes at {whole} are not a record (skipped)"]
    assert report.reindexed == [f"{rel}: seq 1"] and report.truncated == []
    assert fs.store.get_frame(s.id, 1) == after
    assert fs.read_frame(s.id, 1).parts == frame_parts(5, 1)


def test_a_partial_record_that_could_not_be_taken_back_does_not_hide_the_next_ones(fs: FrameStore) -> None:
    """A failed write whose take-back failed too leaves a header promising more bytes than follow; the
    next records are appended right after, inside the span it promises. Recovery must still find them."""
    s = fs.store.create_session("stereo", {}, owner_key_id=None)
    fs.put_frame(s.id, 0, 0, frame_parts(6, 0))
    seg = fs.data_dir.segment_path(s.id)
    parts = frame_parts(6, 1)
    names = sorted(parts)
    head = segment.encode_header(1, 1, content_sha256(parts), [(n, len(parts[n])) for n in names], 0)
    whole = head + b"".join(parts[n] for n in names)
    with open(seg, "ab") as f:
        f.write(whole[: len(whole) // 3])  # the header and a third of the bytes
    later = [fs.put_frame(s.id, q, q, frame_parts(6, q)).record for q in (2, 3, 4)]
    assert later[0].parts["image"].offset < fs.data_dir.segment_path(s.id).stat().st_size
    _drop_rows(fs, s.id, [2, 3, 4])  # and a power loss took their rows
    report = fs.recover()
    rel = fs.data_dir.relative(seg)
    assert report.reindexed == [f"{rel}: seq 2", f"{rel}: seq 3", f"{rel}: seq 4"]
    assert report.unreadable[0].startswith(f"{rel}: seq 1 at ")  # the partial record, never indexed
    assert report.truncated == []
    assert fs.store.list_frames(s.id)[1:] == later
    for q in (0, 2, 3, 4):
        assert fs.read_frame(s.id, q).parts == frame_parts(6, q)


# -- crash tests: SIGKILL in a child process, recovery in the parent ---------------------------------------

_CHILD = """
import os, signal, sys
import numpy as np
from slam_service.service import segment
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
if die_at == "written":  # the record written, not yet flushed
    segment.os.pwritev = dying(os.pwritev, 1)
elif die_at == "flushed":  # the record flushed, no row yet
    segment.os.fdatasync = dying(os.fdatasync, 1)
elif die_at == "committed":  # the row committed, not yet acknowledged
    fs.store.commit_frame = dying(fs.store.commit_frame, 1)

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
        assert len(seqs) <= len(acked) + 1  # and at most the put in flight beyond the acknowledged ones
        for r in rows:  # acknowledged, or written just before the kill: either way complete and correct
            want = frame_parts(seed, r.seq)
            assert r.sha256 == oracle_sha256(want) and r.t_ns == 1_000_000 + r.seq
            for name, part in r.parts.items():
                assert read_part(root, part) == want[name]
        frames_dir = fs.data_dir.frames_dir(session_id)
        on_disk = {p.name for p in frames_dir.iterdir()} if frames_dir.is_dir() else set()
        assert on_disk <= {"frames.seg"}  # nothing else, ever
        assert fs.recover() == RecoveryReport()  # the first recovery left nothing to do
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


@pytest.mark.parametrize("die_at", ["written", "flushed", "committed"])
def test_sigkill_inside_a_put_then_recover_keeps_the_frame_whole_or_not_at_all(
    tmp_path: Path, die_at: str
) -> None:
    root = tmp_path / "data"
    sid = _new_session(root)
    child = _start_child(root, sid, 11, die_at, 3)
    out, err = child.communicate(timeout=120)
    assert child.returncode == -signal.SIGKILL, err
    assert [int(x) for x in out.split()] == [0, 1, 2]
    report, seqs = _check_recovered(root, sid, 11, [0, 1, 2])
    # A killed process loses no written page: the record of seq 3 is whole, so it is indexed (never
    # acknowledged; a client's retry of the same bytes is then a duplicate, as for any lost answer).
    assert seqs == [0, 1, 2, 3]
    seg = f"sessions/{sid}/frames/frames.seg"
    assert report.reindexed == ([] if die_at == "committed" else [f"{seg}: seq 3"])
    assert (report.truncated, report.unreadable, report.missing) == ([], [], [])
