"""check_keyframe: a message the graph cannot take is refused with an error that names the field."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from slam_service.backend.factors import MAX_ID
from slam_service.backend.validation import BackendError, check_keyframe
from slam_service.messages import KeyframeMsg


def _msg(**kw: object) -> KeyframeMsg:
    """Keyframe 5 sees landmarks 1 (known) and 2, 3 (new; 3 also seen by keyframe 4)."""
    args: dict[str, object] = dict(
        kf_id=5,
        t_ns=2_000,
        T_w_c=np.eye(4),
        landmark_ids=np.array([1, 2, 3]),
        uv=np.array([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]]),
        u_right=np.array([5.0, np.nan, 45.0]),
        new_landmark_ids=np.array([2, 3]),
        new_landmark_p_w=np.ones((2, 3)),
        earlier_observations=((4, np.array([3]), np.array([[51.0, 61.0]]), np.array([np.nan])),),
    )
    args.update(kw)
    return KeyframeMsg(**args)  # type: ignore[arg-type]


def check(msg: KeyframeMsg, mono: bool = False) -> None:
    check_keyframe(msg, keyframes={4}, landmarks={1}, last_t_ns=1_000, mono=mono)


def test_a_good_message_passes() -> None:
    check(_msg())
    # The first keyframe has no time to follow.
    check_keyframe(_msg(earlier_observations=()), keyframes=(), landmarks={1}, last_t_ns=None, mono=False)


def _rotated() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] *= 1.01
    return T


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        (dict(kf_id=True), r"kf_id must be an int"),
        (dict(kf_id=MAX_ID + 1), r"kf_id must be an int"),
        (dict(kf_id=4), r"kf_id 4 was already added"),
        (dict(t_ns=1_000), r"t_ns 1000 must be after"),
        (dict(T_w_c=np.eye(3)), r"T_w_c must have shape \(4, 4\)"),
        (dict(T_w_c=np.full((4, 4), np.nan)), r"T_w_c of keyframe 5 has non-finite"),
        (dict(T_w_c=_rotated()), r"T_w_c of keyframe 5 is not a rigid"),
        (dict(landmark_ids=np.array([1.0, 2.0, 3.0])), r"landmark_ids must be integers"),
        (dict(landmark_ids=np.array([1, 2, 2])), r"landmark_ids of keyframe 5 has duplicates"),
        (dict(landmark_ids=np.array([1, 2, -3])), r"landmark_ids of keyframe 5 must lie in"),
        (dict(uv=np.zeros((2, 2))), r"uv must have shape \(3, 2\)"),
        (dict(uv=np.array([[np.nan, 0.0]] * 3)), r"uv of keyframe 5 has non-finite"),
        (dict(u_right=np.array([np.inf, 1.0, 1.0])), r"u_right of keyframe 5 must be finite or NaN"),
        (dict(new_landmark_p_w=np.ones((1, 3))), r"new_landmark_p_w must have shape \(2, 3\)"),
        (dict(new_landmark_p_w=np.full((2, 3), np.nan)), r"new_landmark_p_w of keyframe 5 has non-finite"),
        (
            dict(new_landmark_ids=np.array([2, 2]), new_landmark_p_w=np.ones((2, 3))),
            r"new_landmark_ids .* duplicates",
        ),
        (dict(new_landmark_ids=np.array([2, 9])), r"must be a subset of landmark_ids"),
        (dict(landmark_ids=np.array([7, 2, 3])), r"landmark 7 is neither known nor"),
        (
            dict(earlier_observations=((9, np.array([3]), np.zeros((1, 2)), np.zeros(1)),)),
            r"keyframe 9 is unknown",
        ),
        (
            dict(earlier_observations=((4, np.array([3]), np.zeros((2, 2)), np.zeros(1)),)),
            r"earlier_observations\[0\]\.uv",
        ),
        (
            dict(earlier_observations=((4, np.array([1]), np.zeros((1, 2)), np.zeros(1)),)),
            r"landmark 1 is not in new_landmark",
        ),
        (dict(earlier_observations=((4, np.array([3])),)), r"must be \(kf_id, ids, uv, u_right\)"),
    ],
)
def test_bad_fields_are_named(kw: dict[str, object], match: str) -> None:
    with pytest.raises(BackendError, match=match):
        check(_msg(**kw))
    assert issubclass(BackendError, ValueError)


def test_a_known_landmark_cannot_be_new_again() -> None:
    with pytest.raises(BackendError, match="landmark 1 already exists"):
        check(_msg(new_landmark_ids=np.array([1, 2]), earlier_observations=()))


def test_a_mono_rig_has_no_right_column() -> None:
    with pytest.raises(BackendError, match="u_right of keyframe 5 must be NaN for a mono rig"):
        check(_msg(), mono=True)
    ok = replace(_msg(), u_right=np.full(3, np.nan))
    check(ok, mono=True)
