"""The map file (io/map_file.py): a map saved and loaded is the same map, bit for bit the same file for the
same map, and every damaged, foreign or inconsistent file is one MapFileError naming the file and the
problem."""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import se3_exp
from slam_service.io.map_file import (
    MapFileError,
    SlamMap,
    VocabularyId,
    check_map,
    load_map,
    map_bytes,
    map_from_bytes,
    save_map,
)
from slam_service.messages import Rig

N_WORDS = 1000


def random_map(
    seed: int,
    n_kf: int = 6,
    n_lm: int = 40,
    sensor: str = "stereo",
    metric: str = "hamming",
    bow: bool = True,
) -> SlamMap:
    """A consistent map of random keyframes, landmarks, observations and bags of words."""
    rng = np.random.default_rng(seed)
    mono = sensor.startswith("mono")
    cam = CameraModel(640, 480, 500.0 + rng.random(), 501.0, 319.5, 239.5, distortion=RadTan(0.1, -0.01))
    cam1 = CameraModel(640, 480, 499.0, 499.5, 320.0, 240.0, distortion=Equidistant(0.01, 0.0, 0.0, 0.001))
    cameras = (cam, cam1) if sensor.startswith("stereo") else (cam,)
    kf_ids = rng.choice(10 * n_kf + 1, n_kf, replace=False).astype(np.int64)  # in time order, not id order
    lm_ids = np.sort(rng.choice(10 * n_lm + 1, n_lm, replace=False)).astype(np.int64)
    o_kf, o_lm = [], []
    for k in kf_ids.tolist():
        seen = rng.permutation(lm_ids)[: rng.integers(0, n_lm + 1)]
        o_kf += [k] * len(seen)
        o_lm += seen.tolist()
    n_obs = len(o_kf)
    u_right = np.full(n_obs, np.nan) if mono else np.where(rng.random(n_obs) < 0.3, np.nan, rng.random(n_obs))
    if metric == "hamming":
        desc = rng.integers(0, 256, (n_lm, 32), dtype=np.uint8)
    else:
        desc = rng.random((n_lm, 128)).astype(np.float32)
    coloured = sensor.startswith("rgbd")
    bow_kf = kf_ids[rng.random(n_kf) < 0.8] if bow else np.zeros(0, np.int64)
    words, weights, starts = [], [], [0]
    for _ in bow_kf:
        n = int(rng.integers(0, 30))
        w = np.sort(rng.choice(N_WORDS, n, replace=False)).astype(np.int32)
        x = rng.random(n) + 0.01
        words.append(w)
        weights.append(x / x.sum())
        starts.append(starts[-1] + n)
    return SlamMap(
        sensor=sensor,  # type: ignore[arg-type]
        odometry=bool(rng.integers(2)),
        gps=False,
        cameras=cameras,
        T_b_c=se3_exp(rng.normal(size=(len(cameras), 6))),
        depth_scale=5000.0,
        depth_invalid=(0.0, 65535.0),
        rig=Rig("mono" if mono else "stereo", cam, 0.0 if mono else 0.11),
        T_c_c0=se3_exp(rng.normal(size=6) * 0.01),
        T_out_w=se3_exp(rng.normal(size=6)),
        features={"name": "harris", "max_features": 1000, "descriptor": metric},
        coloured=coloured,
        vocabulary=VocabularyId("sha256:" + "ab" * 32, N_WORDS) if bow else None,
        kf_ids=kf_ids,
        kf_t_ns=np.cumsum(rng.integers(1, 10**8, n_kf)).astype(np.int64),
        kf_frame_seq=np.sort(rng.choice(10 * n_kf, n_kf, replace=False)).astype(np.int64),
        kf_T_w_c=se3_exp(rng.normal(size=(n_kf, 6))),
        lm_ids=lm_ids,
        lm_p_w=rng.normal(size=(n_lm, 3)) * 5,
        lm_descriptors=desc,
        lm_colour=rng.integers(0, 256, (n_lm, 3), dtype=np.uint8)
        if coloured
        else np.zeros((n_lm, 3), np.uint8),
        lm_state=rng.integers(0, 3, n_lm).astype(np.uint8),
        lm_tracked=rng.random(n_lm) < 0.7,
        obs_kf_ids=np.array(o_kf, np.int64),
        obs_lm_ids=np.array(o_lm, np.int64),
        obs_uv=rng.random((n_obs, 2)) * 600,
        obs_u_right=u_right,
        bow_kf_ids=bow_kf,
        bow_start=np.array(starts, np.int64),
        bow_words=np.concatenate(words) if words else np.zeros(0, np.int32),
        bow_weights=np.concatenate(weights) if weights else np.zeros(0),
    )


# --- round trip --------------------------------------------------------------------------------------


def test_saved_and_loaded_map_is_equal(tmp_path: Path) -> None:
    m = random_map(1)
    path = tmp_path / "a.slammap"
    save_map(m, path)
    back = load_map(path)
    assert back == m
    # equality is of every array (the oracle: numpy's own comparison, field by field)
    for name in ("kf_T_w_c", "lm_p_w", "obs_kf_ids", "obs_lm_ids", "obs_uv", "lm_descriptors", "bow_words"):
        a, b = getattr(m, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert np.array_equal(back.obs_u_right, m.obs_u_right, equal_nan=True)
    assert np.array_equal(back.bow_weights, m.bow_weights)
    assert back.cameras == m.cameras and back.rig == m.rig and back.vocabulary == m.vocabulary
    assert not back.kf_T_w_c.flags.writeable  # a frozen map's arrays are read-only
    # the same map gives the same bytes (fixed timestamps, sorted header): saving again changes nothing
    save_map(back, tmp_path / "b.slammap")
    assert (tmp_path / "b.slammap").read_bytes() == path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.slammap", "b.slammap"]  # no temporary file


def test_equality_sees_one_changed_value() -> None:
    m = random_map(2)
    assert m == random_map(2)
    p = m.lm_p_w.copy()
    p[3, 1] += 1e-12
    assert replace(m, lm_p_w=p) != m
    assert replace(m, kf_ids=m.kf_ids.astype(np.int32)) != m  # dtype counts
    assert replace(m, vocabulary=None) != m


@pytest.mark.parametrize(
    ("sensor", "metric", "bow"),
    [("mono", "hamming", False), ("rgbd-inertial", "l2", True), ("stereo-inertial", "hamming", True)],
)
def test_every_kind_of_map_round_trips(sensor: str, metric: str, bow: bool) -> None:
    m = random_map(3, sensor=sensor, metric=metric, bow=bow)
    assert map_from_bytes(map_bytes(m)) == m


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n_kf=st.integers(0, 8),
    n_lm=st.integers(0, 30),
    sensor=st.sampled_from(["mono", "stereo", "rgbd", "mono-inertial"]),
    metric=st.sampled_from(["hamming", "l2"]),
    bow=st.booleans(),
)
def test_random_maps_round_trip(seed: int, n_kf: int, n_lm: int, sensor: str, metric: str, bow: bool) -> None:
    m = random_map(seed, n_kf=n_kf, n_lm=n_lm, sensor=sensor, metric=metric, bow=bow)
    data = map_bytes(m)
    assert map_from_bytes(data) == m
    assert map_bytes(map_from_bytes(data)) == data


def test_saving_is_atomic_and_refuses_an_invalid_map(tmp_path: Path) -> None:
    path = tmp_path / "m.slammap"
    save_map(random_map(4), path)
    before = path.read_bytes()
    bad = replace(random_map(5), lm_ids=random_map(5).lm_ids[::-1].copy())
    with pytest.raises(MapFileError, match=r"m\.slammap: lm_ids\.npy must increase strictly"):
        save_map(bad, path)
    assert path.read_bytes() == before  # the old file is whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.slammap"]  # no temporary file
    # a header field the reader would refuse is refused on saving too
    with pytest.raises(MapFileError, match=r"m\.slammap: header T_out_w is not in SE\(3\)"):
        save_map(replace(random_map(4), T_out_w=2 * np.eye(4)), path)
    with pytest.raises(
        MapFileError, match=r"header setup\.cameras must list 2 camera\(s\) for sensor stereo"
    ):
        save_map(replace(random_map(4), cameras=random_map(4).cameras[:1]), path)
    with pytest.raises(MapFileError, match="the header cannot be written as JSON"):
        save_map(replace(random_map(4), features={"max_features": {1, 2}}), path)
    assert path.read_bytes() == before
    with pytest.raises(MapFileError, match="is a directory"):
        save_map(random_map(4), tmp_path)
    with pytest.raises(MapFileError, match="cannot write"):
        save_map(random_map(4), tmp_path / "missing" / "m.slammap")


# --- bad files ---------------------------------------------------------------------------------------


def _members(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def _zip(members: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return out.getvalue()


def _npy(a: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=allow_pickle)
    return buf.getvalue()


def _with(data: bytes, drop: tuple[str, ...] = (), **members: bytes) -> bytes:
    m = _members(data)
    for d in drop:
        del m[d]
    m.update({k.replace("__", "."): v for k, v in members.items()})
    return _zip(m)


def _header_with(data: bytes, **changes: Any) -> bytes:
    h = json.loads(_members(data)["header.json"])
    h.update(changes)
    return _with(data, header__json=json.dumps(h).encode())


def _error(data: bytes) -> str:
    with pytest.raises(MapFileError) as e:
        map_from_bytes(data, "my.slammap")
    msg = str(e.value)
    assert msg.startswith("my.slammap: ") and "\n" not in msg, msg
    return msg


GOOD = map_bytes(random_map(6))


def test_random_bytes_and_other_zips_are_not_map_files() -> None:
    rng = np.random.default_rng(0)
    assert "not a map file" in _error(rng.bytes(5000))
    assert "not a map file" in _error(b"")
    assert "header.json is missing" in _error(_zip({"a.txt": b"hello"}))
    assert "not valid JSON" in _error(_with(GOOD, header__json=b"{not json"))
    assert "not a JSON object" in _error(_with(GOOD, header__json=b"[1, 2]"))
    assert "format is 'slam-service-vocabulary'" in _error(
        _header_with(GOOD, format="slam-service-vocabulary")
    )


def test_every_truncation_is_a_map_file_error() -> None:
    for n in range(0, len(GOOD), max(1, len(GOOD) // 97)):
        _error(GOOD[:n])


def test_flipped_bytes_are_a_map_file_error_or_the_same_map() -> None:
    rng = np.random.default_rng(1)
    original = map_from_bytes(GOOD)
    for at in rng.choice(len(GOOD), 200, replace=False).tolist():
        data = bytearray(GOOD)
        data[at] ^= 0xFF
        try:
            m = map_from_bytes(bytes(data), "my.slammap")
        except MapFileError as e:
            assert str(e).startswith("my.slammap: ")
        else:  # a flip in a field zip does not check (a timestamp, an attribute) leaves the map whole
            assert m == original


def test_wrong_version_is_named() -> None:
    assert "version 2 is not supported (this reader reads version 1)" in _error(_header_with(GOOD, version=2))
    assert "version '1' is not supported" in _error(_header_with(GOOD, version="1"))


def test_a_missing_or_unknown_member_is_named() -> None:
    assert "member lm_p_w.npy is missing" in _error(_with(GOOD, drop=("lm_p_w.npy",)))
    assert "unknown member extra.npy" in _error(_with(GOOD, extra__npy=_npy(np.zeros(3))))


def test_a_member_that_is_not_an_array_or_needs_pickle_is_named() -> None:
    assert "member kf_ids.npy is not a valid .npy array" in _error(_with(GOOD, kf_ids__npy=b"\x93NUMPY junk"))
    pickled = _npy(np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    assert "member obs_uv.npy is not a valid .npy array" in _error(_with(GOOD, obs_uv__npy=pickled))


def test_wrong_dtype_or_shape_is_named() -> None:
    m = random_map(6)
    msg = _error(_with(GOOD, kf_t_ns__npy=_npy(m.kf_t_ns.astype(np.int32))))
    assert "kf_t_ns.npy must be (6,) int64, got (6,) int32" in msg
    msg = _error(_with(GOOD, lm_p_w__npy=_npy(m.lm_p_w[:-1])))
    assert "lm_p_w.npy must be (40, 3) float64, got (39, 3)" in msg
    msg = _error(_with(GOOD, lm_descriptors__npy=_npy(m.lm_descriptors[:, :16])))
    assert "lm_descriptors.npy must be (40, 32) uint8" in msg
    assert "kf_ids.npy must be (K,) int64, got () int64" in _error(_with(GOOD, kf_ids__npy=_npy(np.array(5))))
    assert "bow_start.npy must be (4,) int64, got () int64" in _error(
        _with(GOOD, bow_start__npy=_npy(np.array(0)))
    )
    msg = _error(_header_with(GOOD, descriptor_metric="l2"))
    assert "descriptor_metric is l2, lm_descriptors.npy holds hamming" in msg


def test_inconsistent_ids_are_named() -> None:
    m = random_map(6)
    lm = m.obs_lm_ids.copy()
    lm[2] = 10**6
    assert f"obs_lm_ids.npy: row 2 names landmark {10**6}, not in lm_ids" in _error(
        _with(GOOD, obs_lm_ids__npy=_npy(lm))
    )
    kf = m.obs_kf_ids.copy()
    kf[-1] = 10**6
    assert f"obs_kf_ids.npy: row {len(kf) - 1} names keyframe {10**6}, not in kf_ids" in _error(
        _with(GOOD, obs_kf_ids__npy=_npy(kf))
    )
    ids = m.kf_ids.copy()
    ids[1] = ids[0]
    assert "kf_ids.npy has a repeated keyframe id" in _error(_with(GOOD, kf_ids__npy=_npy(ids)))
    assert "lm_ids.npy must increase strictly" in _error(_with(GOOD, lm_ids__npy=_npy(m.lm_ids[::-1].copy())))
    assert "kf_t_ns.npy must increase strictly" in _error(
        _with(GOOD, kf_t_ns__npy=_npy(m.kf_t_ns[::-1].copy()))
    )
    twice = np.concatenate([m.obs_kf_ids[:1], m.obs_kf_ids[:-1]])
    twice_lm = np.concatenate([m.obs_lm_ids[:1], m.obs_lm_ids[:-1]])
    assert "observes a landmark twice" in _error(
        _with(GOOD, obs_kf_ids__npy=_npy(twice), obs_lm_ids__npy=_npy(twice_lm))
    )
    assert "grouped by keyframe" in _error(
        _with(
            GOOD,
            obs_kf_ids__npy=_npy(m.obs_kf_ids[::-1].copy()),
            obs_lm_ids__npy=_npy(m.obs_lm_ids[::-1].copy()),
        )
    )
    assert "lm_state.npy has a code outside 0 .. 2" in _error(
        _with(GOOD, lm_state__npy=_npy(np.full(len(m.lm_ids), 7, np.uint8)))
    )


def test_poses_must_be_finite_and_rigid() -> None:
    m = random_map(6)
    T = m.kf_T_w_c.copy()
    T[3, :3, :3] *= 1.01
    msg = _error(_with(GOOD, kf_T_w_c__npy=_npy(T)))
    assert f"kf_T_w_c.npy: the pose of keyframe {int(m.kf_ids[3])} (row 3) is not a finite SE(3)" in msg
    T = m.kf_T_w_c.copy()
    T[0, 0, 3] = np.nan
    assert "(row 0) is not a finite SE(3)" in _error(_with(GOOD, kf_T_w_c__npy=_npy(T)))
    p = m.lm_p_w.copy()
    p[5, 2] = np.inf
    assert "lm_p_w.npy has a non-finite value (row 5)" in _error(_with(GOOD, lm_p_w__npy=_npy(p)))
    assert "header T_out_w is not in SE(3)" in _error(_header_with(GOOD, T_out_w=(2 * np.eye(4)).tolist()))


def test_header_fields_are_checked() -> None:
    h = json.loads(_members(GOOD)["header.json"])
    counts = dict(h["counts"], landmarks=41)
    assert "header counts.landmarks is 41, the arrays hold 40" in _error(_header_with(GOOD, counts=counts))
    assert "header sensor 'lidar' is not a sensor" in _error(_header_with(GOOD, sensor="lidar"))
    setup = dict(h["setup"], cameras=[dict(h["setup"]["cameras"][0], fu=-1.0), h["setup"]["cameras"][1]])
    assert "header setup.cameras[0]: CameraModel focal lengths must be > 0" in _error(
        _header_with(GOOD, setup=setup)
    )
    assert "setup.cameras must list 2 camera(s)" in _error(
        _header_with(GOOD, setup=dict(h["setup"], cameras=h["setup"]["cameras"][:1]))
    )
    no_rig = {k: v for k, v in h.items() if k != "rig"}
    assert "header.json lacks rig" in _error(_with(GOOD, header__json=json.dumps(no_rig).encode()))
    assert "header odometry must be true or false" in _error(_header_with(GOOD, odometry=1))


def test_bags_of_words_are_checked() -> None:
    m = random_map(6)
    assert m.vocabulary is not None and len(m.bow_words) > 0
    assert "names no vocabulary" in _error(_header_with(GOOD, vocabulary=None))
    w = m.bow_words.copy()
    w[0] = N_WORDS
    assert f"bow_words.npy has a word outside 0 .. {N_WORDS - 1}" in _error(
        _with(GOOD, bow_words__npy=_npy(w))
    )
    assert "bow_weights.npy must sum to 1 per keyframe" in _error(
        _with(GOOD, bow_weights__npy=_npy(m.bow_weights * 2))
    )
    s = m.bow_start.copy()
    s[-1] += 1
    assert "bow_start.npy must rise from 0" in _error(_with(GOOD, bow_start__npy=_npy(s)))


def test_load_names_a_missing_file_and_a_folder(tmp_path: Path) -> None:
    with pytest.raises(MapFileError, match=r"nothere\.slammap: cannot read"):
        load_map(tmp_path / "nothere.slammap")
    with pytest.raises(MapFileError, match="cannot read"):
        load_map(tmp_path)


def test_check_map_accepts_the_empty_map() -> None:
    m = random_map(7, n_kf=0, n_lm=0, bow=False)
    check_map(m)
    assert map_from_bytes(map_bytes(m)) == m
