"""io.sample_csv and the sequences' sample files: TUM-layout imu.csv / odometry.csv / gps.csv (and EuRoC's
odometry0 / gps0), read from folders and archives, strictly: every malformed line is an error naming the
file and line, a long gap a warning naming file, line and gap; Sequence.odometry() / gps() and the order
of measurements() at equal stamps; simulation.json's noise.

Oracles: the numbers the tests write themselves (``repr`` of the float, read back exactly) and numpy's
loadtxt of the same text.
"""

from __future__ import annotations

import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

from slam_service.geometry.camera import CameraModel
from slam_service.io.archive import ArchiveError, ArchiveLimits
from slam_service.io.camera_yaml import CameraConfig, format_camera_yaml
from slam_service.io.sample_csv import (
    GPS_CSV,
    IMU_CSV,
    ODOMETRY_CSV,
    SampleCsvError,
    find_gaps,
    parse_sample_csv,
)
from slam_service.io.sequence import ImuNoise, OdometryNoise, Sequence, SequenceError, open_sequence
from slam_service.io.simulation_json import SimulationJsonError
from slam_service.messages import Frame, GpsSample, GroundTruthPose, ImageRef, ImuSample, OdometrySample

T0 = 1_403_715_524_907_143_168  # not representable as a float
IMU_DT, ODO_DT, GPS_DT, CAM_DT = 5_000_000, 20_000_000, 200_000_000, 50_000_000
PINHOLE = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)
HEADERS = {
    "imu.csv": "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]",
    "odometry.csv": "#timestamp [ns],v_x [m s^-1],omega_z [rad s^-1]",
    "gps.csv": "#timestamp [ns],p_x [m],p_y [m],p_z [m],sigma [m]",
}
SIMULATION_JSON = """{
  "layout": "tum",
  "imu": {"rate_hz": 200.0, "gyro_noise_density": 0.00016968, "gyro_random_walk": 1.9393e-05,
          "accel_noise_density": 0.002, "accel_random_walk": 0.003, "gyro_bias_sigma": 0.005},
  "odometry": {"enabled": true, "rate_hz": 50.0, "sigma_v": 0.02, "sigma_omega": 0.01},
  "gps": {"enabled": true, "rate_hz": 5.0, "sigma": 0.3}
}
"""


def _tum_seconds(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def _rows(t: list[int], values: np.ndarray) -> list[str]:
    return [f"{tk}," + ",".join(repr(float(v)) for v in row) for tk, row in zip(t, values, strict=True)]


def _write_tum_with_samples(
    root: Path, span_ns: int = 400_000_000
) -> dict[str, tuple[list[int], np.ndarray]]:
    """A TUM-layout folder (rgb + depth, ground truth) with imu.csv, odometry.csv, gps.csv and
    simulation.json; returns each file's stamps and values."""
    t_cam = list(range(T0, T0 + span_ns + 1, CAM_DT))
    for d in ("rgb", "depth"):
        (root / d).mkdir(parents=True)
        lines = [f"# {d}"]
        for k, tk in enumerate(t_cam):
            (root / d / f"{k}.png").write_bytes(f"{d}{k}".encode())
            lines.append(f"{_tum_seconds(tk)} {d}/{k}.png")
        (root / f"{d}.txt").write_text("\n".join(lines) + "\n")
    gt = [f"{_tum_seconds(tk)} {0.1 * k!r} 0 0 0 0 0 1" for k, tk in enumerate(t_cam)]
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    config = CameraConfig(camera=PINHOLE, depth_scale=5000.0, depth_invalid=(0,))
    (root / "camera.yaml").write_text(format_camera_yaml(config))
    rng = np.random.default_rng(5)
    out: dict[str, tuple[list[int], np.ndarray]] = {}
    for name, dt, ncol in (("imu.csv", IMU_DT, 6), ("odometry.csv", ODO_DT, 2), ("gps.csv", GPS_DT, 4)):
        t = list(range(T0, T0 + span_ns + 1, dt))
        values = rng.normal(size=(len(t), ncol))
        if name == "gps.csv":
            values[:, 3] = 0.3
        (root / name).write_text("\n".join([HEADERS[name], *_rows(t, values)]) + "\n")
        out[name] = (t, values)
    (root / "simulation.json").write_text(SIMULATION_JSON)
    return out


def test_tum_layout_sample_files_read_back_exactly(tmp_path: Path) -> None:
    written = _write_tum_with_samples(tmp_path / "s")
    with open_sequence(tmp_path / "s") as seq:
        assert seq.sensor_kind == "rgbd"  # an IMU beside RGB-D: still rgbd (no RGB-D-inertial kind)
        t, v = written["imu.csv"]
        assert [s.t_ns for s in seq.imu()] == t and seq.imu_t_ns.dtype == np.int64
        np.testing.assert_array_equal(seq.imu_gyro, v[:, :3])
        np.testing.assert_array_equal(seq.imu_accel, v[:, 3:])
        t, v = written["odometry.csv"]
        odo = seq.odometry()
        assert all(isinstance(s, OdometrySample) for s in odo)
        assert [s.t_ns for s in odo] == t
        assert [s.v for s in odo] == v[:, 0].tolist() and [s.omega for s in odo] == v[:, 1].tolist()
        t, v = written["gps.csv"]
        gps = seq.gps()
        assert [s.t_ns for s in gps] == t
        np.testing.assert_array_equal(np.array([s.p_w for s in gps]), v[:, :3])
        assert [s.sigma for s in gps] == [0.3] * len(t)
        assert seq.imu_noise == ImuNoise(0.00016968, 1.9393e-05, 0.002, 0.003, 200.0)
        assert seq.odometry_noise == OdometryNoise(0.02, 0.01, 50.0)
        assert seq.warnings == []


def test_loadtxt_agrees_with_the_parser() -> None:
    t = [T0 + k * IMU_DT for k in range(5)]
    values = np.random.default_rng(1).normal(size=(5, 6))
    text = "\n".join([HEADERS["imu.csv"], *_rows(t, values)]) + "\n"
    table = parse_sample_csv(text, "imu.csv", IMU_CSV)
    ref = np.loadtxt(text.splitlines(), delimiter=",", comments="#", dtype=np.float64)
    np.testing.assert_array_equal(table.values, ref[:, 1:])
    ints = np.loadtxt(text.splitlines(), delimiter=",", comments="#", usecols=0, dtype=np.int64)
    np.testing.assert_array_equal(table.t_ns, ints)
    assert table.lines.tolist() == [2, 3, 4, 5, 6] and table.warnings == ()


def test_blank_lines_comments_spaces_crlf_and_a_bom_are_read() -> None:
    text = "\ufeff#t,v,w\r\n\r\n 1 , 0.5 , -0.25 \r\n# a note\r\n2,1e-3,0\r\n"
    table = parse_sample_csv(text, "odometry.csv", ODOMETRY_CSV)
    assert table.t_ns.tolist() == [1, 2] and table.lines.tolist() == [3, 5]
    np.testing.assert_array_equal(table.values, [[0.5, -0.25], [1e-3, 0.0]])


# ----------------------------------------------------------------------------- errors
GOOD = {
    "imu.csv": ["1000,0.1,0.2,0.3,0.0,0.0,9.81", "2000,0.1,0.2,0.3,0.0,0.0,9.81"],
    "odometry.csv": ["1000,0.5,0.1", "2000,0.5,0.1"],
    "gps.csv": ["1000,1.0,2.0,3.0,0.3", "2000,1.0,2.0,3.0,0.3"],
}
FORMATS = {"imu.csv": IMU_CSV, "odometry.csv": ODOMETRY_CSV, "gps.csv": GPS_CSV}


def _bad(name: str, line3: str) -> str:
    """The file's header, a good sample (line 2) and ``line3``."""
    return "\n".join([HEADERS[name], GOOD[name][1], line3]) + "\n"


def _replace_first_value(name: str, value: str) -> str:
    fields = GOOD[name][1].split(",")
    fields[0] = "3000"
    fields[1] = value
    return ",".join(fields)


CASES = [
    ("column count", lambda n: "3000,1.0", r"{n}:3: expected {k} fields \(timestamp \[ns\], "),
    ("NaN", lambda n: _replace_first_value(n, "nan"), r"{n}:3: a field is not finite: \w+ = nan"),
    ("inf", lambda n: _replace_first_value(n, "-inf"), r"{n}:3: a field is not finite: \w+ = -inf"),
    ("not a number", lambda n: _replace_first_value(n, "x1"), r"{n}:3: a field is not a number"),
    ("underscore digits", lambda n: _replace_first_value(n, "1_0"), r"{n}:3: a field is not a number"),
    (
        "full-width digit value",
        lambda n: _replace_first_value(n, "\uff11"),
        r"{n}:3: a field is not a number \(ASCII decimal\)",
    ),
    (
        "repeated stamp",
        lambda n: GOOD[n][1],
        r"{n}:3: timestamp 2000 ns is not after the previous one \(2000 ns, line 2\)",
    ),
    (
        "earlier stamp",
        lambda n: GOOD[n][0],
        r"{n}:3: timestamp 1000 ns is not after the previous one \(2000 ns, line 2\)",
    ),
    (
        "Arabic-Indic digits",
        lambda n: "\u0663\u0660\u0660\u0660" + GOOD[n][1][4:],
        r"{n}:3: timestamp '\u0663\u0660\u0660\u0660' is not a non-negative integer of ns",
    ),
    ("full-width stamp", lambda n: "\uff13" + GOOD[n][1][4:], r"{n}:3: timestamp '\uff13'"),
    ("float stamp", lambda n: "3.0e3" + GOOD[n][1][4:], r"{n}:3: timestamp '3.0e3' is not"),
    ("negative stamp", lambda n: "-3000" + GOOD[n][1][4:], r"{n}:3: timestamp '-3000' is not"),
    ("int64 overflow", lambda n: "9" * 20 + GOOD[n][1][4:], r"{n}:3: timestamp \d+ ns is outside"),
]


@pytest.mark.parametrize("name", sorted(FORMATS))
@pytest.mark.parametrize(("case", "line3", "message"), CASES, ids=[c[0] for c in CASES])
def test_each_malformed_line_names_the_file_and_line(
    tmp_path: Path, name: str, case: str, line3, message: str
) -> None:
    _write_tum_with_samples(tmp_path / "s")
    (tmp_path / "s" / name).write_text(_bad(name, line3(name)))
    pattern = message.format(n=name.replace(".", r"\."), k=1 + len(FORMATS[name].columns))
    with pytest.raises(SampleCsvError, match=pattern) as info:
        open_sequence(tmp_path / "s")
    assert isinstance(info.value, SequenceError)
    assert f"{tmp_path / 's'}/{name}:3:" in str(info.value)  # the whole path of the file


@pytest.mark.parametrize("name", sorted(FORMATS))
@pytest.mark.parametrize("text", ["", "\n\n", "# only the header\n"])
def test_a_file_without_samples_is_an_error_naming_it(tmp_path: Path, name: str, text: str) -> None:
    _write_tum_with_samples(tmp_path / "s")
    (tmp_path / "s" / name).write_text(text)
    with pytest.raises(SampleCsvError, match=rf"s/{name}: no (IMU|odometry|GPS) samples \(the file has no"):
        open_sequence(tmp_path / "s")


def test_a_negative_gps_sigma_is_an_error() -> None:
    with pytest.raises(SampleCsvError, match=r"gps.csv:2: sigma must be >= 0, got -0.3"):
        parse_sample_csv("1,0,0,0,0.3\n2,0,0,0,-0.3\n", "gps.csv", GPS_CSV)


def test_a_non_utf8_file_names_its_line(tmp_path: Path) -> None:
    _write_tum_with_samples(tmp_path / "s")
    (tmp_path / "s" / "gps.csv").write_bytes(b"#h\n1,0,0,0,0.3\n2,\xff,0,0,0.3\n")
    with pytest.raises(ArchiveError, match=r"gps.csv:3: not UTF-8 text"):
        open_sequence(tmp_path / "s")


# ----------------------------------------------------------------------------- gaps
def _imu_text(t: list[int]) -> str:
    return "\n".join([HEADERS["imu.csv"], *(f"{tk},0,0,0,0,0,9.81" for tk in t)]) + "\n"


def test_a_long_gap_is_a_warning_naming_file_line_and_gap(tmp_path: Path) -> None:
    _write_tum_with_samples(tmp_path / "s")
    t = [T0 + k * IMU_DT for k in range(40) if not 10 < k < 14]  # 3 samples missing: a 4-period step
    (tmp_path / "s" / "imu.csv").write_text(_imu_text(t))
    with open_sequence(tmp_path / "s") as seq:
        assert len(seq.imu()) == 37
        assert seq.warnings == [
            f"{tmp_path / 's'}/imu.csv:13: a gap of 0.02 s after line 12 (4 x the median period of 0.005 s; "
            "more than 3 x is reported)"
        ]
    # the multiple is the caller's: 4 periods is within 5, and one missing sample is within 3
    with open_sequence(tmp_path / "s", gap_factor=5.0) as seq:
        assert seq.warnings == []
    (tmp_path / "s" / "imu.csv").write_text(_imu_text([T0 + k * IMU_DT for k in range(40) if k != 7]))
    with open_sequence(tmp_path / "s") as seq:
        assert seq.warnings == []
    with pytest.raises(ValueError, match="gap_factor must be > 1"):
        open_sequence(tmp_path / "s", gap_factor=1.0)


def test_many_gaps_give_the_first_five_and_a_count() -> None:
    t = np.cumsum([0] + [10, 10, 10, 50] * 8).astype(np.int64)  # 8 gaps of 5 periods
    lines = np.arange(2, 2 + t.size, dtype=np.int64)
    warnings = find_gaps(t, lines, "odometry.csv", 3.0)
    assert len(warnings) == 6
    assert warnings[0].startswith("odometry.csv:6: a gap of 5e-08 s after line 5 (5 x the median")
    assert warnings[5] == (
        "odometry.csv: 3 more gaps longer than 3 x the median period of 1e-08 s (the last at line 34)"
    )
    assert find_gaps(t[:2], lines[:2], "x", 3.0) == []  # too few steps to have a median period


# ----------------------------------------------------------------------------- archives
def _zip(folder: Path, out: Path) -> Path:
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, "run_3/" + p.relative_to(folder).as_posix())
    return out


def _tar_gz(folder: Path, out: Path) -> Path:
    with tarfile.open(out, "w:gz") as tf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                tf.add(p, p.relative_to(folder).as_posix())
    return out


@pytest.mark.parametrize("pack", [_zip, _tar_gz], ids=["zip", "tar.gz"])
def test_archives_read_the_same_samples_within_their_limits(tmp_path: Path, pack) -> None:
    folder = tmp_path / "s"
    _write_tum_with_samples(folder)
    archive = pack(folder, tmp_path / ("s.zip" if pack is _zip else "s.tar.gz"))
    with open_sequence(folder) as a, open_sequence(archive) as b:
        assert [s.t_ns for s in b.imu()] == [s.t_ns for s in a.imu()]
        np.testing.assert_array_equal(b.imu_gyro, a.imu_gyro)
        assert b.odometry() == a.odometry()
        np.testing.assert_array_equal(b.gps_p_w, a.gps_p_w)
        assert b.imu_noise == a.imu_noise and b.odometry_noise == a.odometry_noise
    # a malformed member is named inside the archive
    (folder / "odometry.csv").write_text(_bad("odometry.csv", "3000,nan,0"))
    archive.unlink()
    archive = pack(folder, archive)
    prefix = "run_3/" if pack is _zip else ""
    with pytest.raises(
        SampleCsvError, match=rf"{archive.name}/{prefix}odometry.csv:3: a field is not finite"
    ):
        open_sequence(archive)
    # the archive's limits hold for the sample files too
    imu_size = (folder / "imu.csv").stat().st_size
    with pytest.raises(ArchiveError, match=r"imu\.csv' is \d+ bytes, over ArchiveLimits.max_member_bytes"):
        open_sequence(archive, limits=ArchiveLimits(max_member_bytes=imu_size - 1))


# ----------------------------------------------------------------------------- EuRoC
def test_euroc_odometry0_and_gps0_are_read_with_the_same_rules(tmp_path: Path) -> None:
    from tests.io.test_sequence import _write_euroc  # the EuRoC writer of the layout tests

    root = tmp_path / "e"
    _write_euroc(root)
    (root / "mav0" / "odometry0").mkdir()
    (root / "mav0" / "odometry0" / "data.csv").write_text(
        HEADERS["odometry.csv"] + "\n" + "\n".join(GOOD["odometry.csv"]) + "\n"
    )
    (root / "mav0" / "gps0").mkdir()
    (root / "mav0" / "gps0" / "data.csv").write_text(_bad("gps.csv", "3000,1,2,3"))
    with pytest.raises(SampleCsvError, match=r"mav0/gps0/data.csv:3: expected 5 fields"):
        open_sequence(root)
    (root / "mav0" / "gps0" / "data.csv").write_text(_bad("gps.csv", "3000,1.5,2,3,0.25"))
    with open_sequence(root) as seq:
        assert seq.odometry() == [OdometrySample(1000, 0.5, 0.1), OdometrySample(2000, 0.5, 0.1)]
        assert [(g.t_ns, g.p_w.tolist(), g.sigma) for g in seq.gps()] == [
            (2000, [1.0, 2.0, 3.0], 0.3),
            (3000, [1.5, 2.0, 3.0], 0.25),
        ]
        assert seq.odometry_noise is None  # no simulation.json: nothing says the noise
        assert seq.imu_noise is not None and seq.imu_noise.rate_hz == 200.0  # imu0/sensor.yaml's


# ----------------------------------------------------------------------------- simulation.json
@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('"sigma_v": 0.02', '"sigma_v": -0.02', r"simulation.json: field 'odometry.sigma_v' must be finite"),
        ('"rate_hz": 200.0', '"rate_hz": 0', r"field 'imu.rate_hz' must be finite and > 0, got 0"),
        ('"accel_random_walk": 0.003', '"accel_random_walk": "big"', r"'imu.accel_random_walk' must be a"),
        ('"imu": {', '"imu_": {', r"simulation.json: field 'imu' is missing or not an object"),
        ('"layout": "tum",', '"layout": "tum"', r"simulation.json:3: invalid JSON"),
    ],
)
def test_simulation_json_noise_errors_name_the_file_and_field(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    _write_tum_with_samples(tmp_path / "s")
    assert old in SIMULATION_JSON
    (tmp_path / "s" / "simulation.json").write_text(SIMULATION_JSON.replace(old, new))
    with pytest.raises(SimulationJsonError, match=message):
        open_sequence(tmp_path / "s")


def test_without_simulation_json_the_samples_have_no_noise(tmp_path: Path) -> None:
    _write_tum_with_samples(tmp_path / "s")
    (tmp_path / "s" / "simulation.json").unlink()
    with open_sequence(tmp_path / "s") as seq:
        assert len(seq.imu()) > 0 and seq.imu_noise is None and seq.odometry_noise is None


# ----------------------------------------------------------------------------- the stream
def test_equal_stamps_order_imu_odometry_gps_ground_truth_frame() -> None:
    eye = np.eye(4)
    t = [10, 20]
    frames = [Frame(t_ns=tk, seq=k, image=ImageRef("x", lambda: b"")) for k, tk in enumerate(t)]
    seq = Sequence(
        "s",
        "tum",
        [PINHOLE],
        [eye],
        frames,
        imu_t_ns=[10, 15, 20],
        imu_gyro=np.zeros((3, 3)),
        imu_accel=np.zeros((3, 3)),
        odometry_t_ns=t,
        odometry_v=[1.0, 2.0],
        odometry_omega=[0.0, 0.0],
        gps_t_ns=[5, 20],
        gps_p_w=np.zeros((2, 3)),
        gps_sigma=[0.3, 0.3],
    )
    kinds = [(m.t_ns, type(m)) for m in seq.measurements()]
    assert kinds == [
        (5, GpsSample),
        (10, ImuSample),
        (10, OdometrySample),
        (10, Frame),
        (15, ImuSample),
        (20, ImuSample),
        (20, OdometrySample),
        (20, GpsSample),
        (20, Frame),
    ]
    with pytest.raises(SequenceError, match="odometry arrays have different lengths"):
        Sequence("s", "tum", [PINHOLE], [eye], [], odometry_t_ns=[1], odometry_v=[1.0, 2.0])
    with pytest.raises(SequenceError, match="GPS arrays have different lengths"):
        Sequence("s", "tum", [PINHOLE], [eye], [], gps_t_ns=[1], gps_p_w=np.zeros((1, 3)))


def test_the_stream_of_a_tum_folder_holds_every_sample(tmp_path: Path) -> None:
    written = _write_tum_with_samples(tmp_path / "s")
    rank = {ImuSample: 0, OdometrySample: 1, GpsSample: 2, GroundTruthPose: 3, Frame: 4}
    with open_sequence(tmp_path / "s") as seq:
        stream = list(seq.measurements())
        everything = [*seq.imu(), *seq.odometry(), *seq.gps(), *seq.ground_truth_poses(), *seq.frames()]
    expected = sorted(everything, key=lambda m: (m.t_ns, rank[type(m)]))
    assert [(m.t_ns, type(m)) for m in stream] == [(m.t_ns, type(m)) for m in expected]
    assert sum(isinstance(m, OdometrySample) for m in stream) == len(written["odometry.csv"][0])
    assert sum(isinstance(m, GpsSample) for m in stream) == len(written["gps.csv"][0])
