"""service.store.frames: the frame index's commit protocol (idempotent re-sends, conflicts, in-order
puts in seq and time), frames only in open sessions, listing after a seq, frames rejected by their worker
(the file side is tests/service/test_files.py)."""

from __future__ import annotations

import pytest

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
from slam_service.service.store.frames import Frames, RejectedFrame
from slam_service.service.store.sessions import Sessions


def _frame(session_id: str, seq: int, sha: str = "ab" * 32, t_ns: int = 5) -> FrameRecord:
    return FrameRecord(session_id, seq, t_ns, sha, {"image": FramePart(f"f/{seq}.image.png", 3)})


def test_commit_frame_is_idempotent_and_detects_conflicts(sessions: Sessions, frames: Frames) -> None:
    s = sessions.create_session("mono", {}, owner_key_id=None)
    timings: dict[str, float] = {}
    status, rec = frames.commit_frame(_frame(s.id, 7), timings=timings)
    assert status == "created" and rec.committed_ns > 0
    assert set(timings) == {"lock", "commit"} and all(v >= 0 for v in timings.values())
    status, again = frames.commit_frame(_frame(s.id, 7))
    assert status == "duplicate" and again == rec
    with pytest.raises(ConflictError, match=rf"frame seq 7 of session '{s.id}' .*content sha256"):
        frames.commit_frame(_frame(s.id, 7, sha="cd" * 32))
    with pytest.raises(ConflictError, match="t_ns 6 sent, 5 stored"):
        frames.commit_frame(_frame(s.id, 7, t_ns=6))
    assert frames.get_frame(s.id, 7) == rec
    assert frames.frame_count(s.id) == 1 and frames.last_frame_seq(s.id) == 7


def test_commit_frame_in_order_refuses_a_lower_seq(sessions: Sessions, frames: Frames) -> None:
    s = sessions.create_session("mono", {}, owner_key_id=None)
    frames.commit_frame(_frame(s.id, 5, t_ns=5), in_order=True)
    with pytest.raises(FrameOrderConflict, match=r"seq 3 .* arrives after seq 5"):
        frames.commit_frame(_frame(s.id, 3, t_ns=3), in_order=True)
    assert frames.commit_frame(_frame(s.id, 5), in_order=True)[0] == "duplicate"  # a re-send is no conflict
    assert frames.commit_frame(_frame(s.id, 9, t_ns=9), in_order=True)[0] == "created"  # gaps are fine
    assert frames.commit_frame(_frame(s.id, 3, t_ns=3))[0] == "created"  # without in_order: any free seq
    assert [f.seq for f in frames.list_frames(s.id)] == [3, 5, 9]


@pytest.mark.parametrize("t_ns", [9, 8, 0])  # the same stamp, an earlier one, the earliest
def test_commit_frame_in_order_refuses_a_stamp_not_after_the_latest_seqs(
    sessions: Sessions, frames: Frames, t_ns: int
) -> None:
    # The insert itself checks it (files.FrameStore checks first, under its lock, before writing bytes).
    s = sessions.create_session("mono", {}, owner_key_id=None)
    frames.commit_frame(_frame(s.id, 1, t_ns=9_000_000_000), in_order=True)
    with pytest.raises(FrameTimeConflict, match=r"seq 2 .* not after seq 1's 9\.000000000 s") as e:
        frames.commit_frame(_frame(s.id, 2, t_ns=t_ns * 10**9), in_order=True)
    assert (e.value.seq, e.value.t_ns, e.value.previous_seq, e.value.previous_t_ns) == (
        2,
        t_ns * 10**9,
        1,
        9_000_000_000,
    )
    assert [f.seq for f in frames.list_frames(s.id)] == [1]
    assert frames.commit_frame(_frame(s.id, 2, t_ns=9_000_000_001), in_order=True)[0] == "created"
    # without in_order (a batch upload's frames) stamps are not compared
    assert frames.commit_frame(_frame(s.id, 3, t_ns=0))[0] == "created"


def test_frames_need_an_open_existing_session(frames: Frames, sessions: Sessions) -> None:
    with pytest.raises(NotFoundError, match="session 'nope' not found"):
        frames.commit_frame(_frame("nope", 0))
    s = sessions.create_session("mono", {}, owner_key_id=None)
    sessions.set_session_state(s.id, "closed", owner=ANY_OWNER)
    with pytest.raises(ConflictError, match="is closed: it accepts no more frames"):
        frames.commit_frame(_frame(s.id, 0))
    with pytest.raises(StoreError, match="frame seq must be an integer"):
        frames.commit_frame(_frame(s.id, -1))


def test_list_frames_after_seq(sessions: Sessions, frames: Frames) -> None:
    s = sessions.create_session("mono", {}, owner_key_id=None)
    for seq in (3, 0, 2, 10):
        frames.commit_frame(_frame(s.id, seq))
    assert [f.seq for f in frames.list_frames(s.id)] == [0, 2, 3, 10]
    assert [f.seq for f in frames.list_frames(s.id, after_seq=2)] == [3, 10]
    assert [f.seq for f in frames.list_frames(s.id, after_seq=0, limit=2)] == [2, 3]


def test_rejected_frames_are_recorded_once_in_seq_order(sessions: Sessions, frames: Frames) -> None:
    s = sessions.create_session("mono", {}, owner_key_id=None)
    for seq in range(4):
        frames.commit_frame(_frame(s.id, seq, t_ns=seq))
    assert frames.rejected_frames(s.id) == [] and frames.rejected_frame_count(s.id) == 0
    assert frames.reject_frame(s.id, 3, "frame seq 3: not decodable")
    assert frames.reject_frame(s.id, 1, "frame seq 1: truncated")
    assert frames.reject_frame(s.id, 3, "again, after a replay")  # the first reason is kept
    assert frames.rejected_frames(s.id) == [
        RejectedFrame(1, "frame seq 1: truncated"),
        RejectedFrame(3, "frame seq 3: not decodable"),
    ]
    assert frames.rejected_frames(s.id, limit=1) == [RejectedFrame(1, "frame seq 1: truncated")]
    assert frames.rejected_frame_count(s.id) == 2
    assert frames.frame_count(s.id) == 4  # a rejected frame stays stored and counted
    assert not frames.reject_frame(s.id, 7, "no such frame")  # not stored: nothing recorded
    assert frames.rejected_frame_count(s.id) == 2


def test_a_deleted_sessions_rejections_go_with_it(sessions: Sessions, frames: Frames) -> None:
    s = sessions.create_session("mono", {}, owner_key_id=None)
    frames.commit_frame(_frame(s.id, 0))
    frames.reject_frame(s.id, 0, "frame seq 0: not decodable")
    sessions.delete_session(s.id, owner=ANY_OWNER)
    rows = frames.db.rows("SELECT COUNT(*) FROM frame_rejections WHERE session_id = ?", (s.id,))
    assert rows[0][0] == 0
    assert not frames.reject_frame(s.id, 0, "a late event of the deleted session")
