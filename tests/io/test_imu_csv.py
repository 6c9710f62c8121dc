"""io.imu_csv: EuRoC-ordered IMU CSV text against numpy's loadtxt (values, exact integer nanoseconds), and
every error naming its line; the caller's bounds (magnitudes, batch size)."""

from __future__ import annotations

import numpy as np
import pytest

from slam_service.io import imu_csv
from slam_service.io.imu_csv import ImuCsvBounds, ImuCsvError, norm_error, parse_imu_csv

EUROC_CSV = """#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]
1403715273262142976,-0.003490658503988659,0.7923794804054256,0.1060287520747632,7.85548496,-0.08988996,-3.49221921
1403715273267142912,-0.005235987755982988,0.7714355293814937,0.1040923786277643,7.77379655,-0.06537343,-3.29616663

1403715273272143104, -0.006981317007977318, 0.7505426810037486, 0.1022075286093227, 7.71659135, -0.16345125, -3.22264689
"""
API_BOUNDS = ImuCsvBounds(max_gyro_rad_s=35.0, max_accel_m_s2=160.0, max_samples=100_000)


def test_imu_csv_matches_numpy_loadtxt() -> None:
    c = parse_imu_csv(EUROC_CSV)
    ref = np.loadtxt(EUROC_CSV.splitlines(), delimiter=",", comments="#", dtype=np.float64)
    np.testing.assert_array_equal(c.values, ref[:, 1:])
    ints = np.loadtxt(EUROC_CSV.splitlines(), delimiter=",", comments="#", usecols=0, dtype=np.int64)
    np.testing.assert_array_equal(c.t_ns, ints)  # exact nanoseconds, no float on the way
    assert c.t_ns.dtype == np.int64 and c.values.shape == (3, 6)


@pytest.mark.parametrize(
    ("text", "needle", "line"),
    [
        ("1,2,3\n", "line 1: expected 7 comma-separated columns, got 3", 1),
        ("#h\n1.5,0,0,0,0,0,9.8\n", "line 2: timestamp '1.5' is not a non-negative integer", 2),
        ("-1,0,0,0,0,0,9.8\n", "line 1: timestamp '-1'", 1),
        ("1,0,0,x,0,0,9.8\n", "line 1: a gyro / accel value is not a number", 1),
        ("1,0,0,nan,0,0,9.8\n", "line 1: values must be finite", 1),
        ("1,0,0,40,0,0,9.8\n", "line 1: |gyro| = 40 rad/s", 1),
        ("1,0,0,0,0,0,170\n", "line 1: |accel| = 170 m/s^2", 1),
        ("5,0,0,0,0,0,9.8\n\n5,0,0,0,0,0,9.8\n", "line 3: timestamp 5 ns is not after 5 ns (line 1)", 3),
        ("# only a header\n", "no samples", None),
        ("99999999999999999999,0,0,0,0,0,9.8\n", "outside the int64 range", 1),
        # at most 20 ASCII digits: int() of thousands of digits is refused by Python (or slow)
        ("1" * 5000 + ",0,0,0,0,0,9.8\n", "(1 to 20 ASCII digits 0-9; got 5000 characters)", 1),
        ("1" * 21 + ",0,0,0,0,0,9.8\n", "got 21 characters", 1),
        # full-width and Arabic-Indic digits pass str.isdigit() and int()
        ("\uff11\uff12,0,0,0,0,0,9.8\n", "line 1: timestamp '\uff11\uff12' is not a non-negative", 1),
        ("\u0661,0,0,0,0,0,9.8\n", "line 1: timestamp", 1),
        ("+1,0,0,0,0,0,9.8\n", "line 1: timestamp '+1'", 1),
        ("1,0,0,\uff11,0,0,9.8\n", "line 1: a gyro / accel value is not a number", 1),
        ("1,0,0,1_0,0,0,9.8\n", "line 1: a gyro / accel value is not a number", 1),
    ],
)
def test_imu_csv_errors_name_the_line(text: str, needle: str, line: int | None) -> None:
    with pytest.raises(ImuCsvError) as info:
        parse_imu_csv(text, API_BOUNDS)
    assert needle in str(info.value)
    assert info.value.line == line


def test_without_bounds_any_finite_magnitude_is_read() -> None:
    c = parse_imu_csv("1,0,0,40,0,0,170\n")
    np.testing.assert_array_equal(c.values, [[0, 0, 40, 0, 0, 170]])


def test_the_sample_bound_counts_samples_not_lines() -> None:
    text = "#h\n" + "".join(f"{i},0,0,0,0,0,9.8\n\n" for i in range(1, 4))
    assert parse_imu_csv(text, ImuCsvBounds(max_samples=3)).t_ns.tolist() == [1, 2, 3]
    with pytest.raises(ImuCsvError, match="line 6: more than 2 samples in one batch; the limit is 2") as info:
        parse_imu_csv(text, ImuCsvBounds(max_samples=2))
    assert info.value.line == 6


def test_twenty_digit_timestamps_with_leading_zeros_are_read() -> None:
    c = parse_imu_csv("0" + "1403715273262142976" + ",0,0,0,0,0,9.8\n")
    assert c.t_ns.tolist() == [1403715273262142976]


def test_the_sample_past_the_bound_stops_the_parse(monkeypatch: pytest.MonkeyPatch) -> None:
    """The bound is checked while reading: no line after the first sample past it is parsed."""
    parsed = 0
    sample = imu_csv._sample

    def counting(no: int, s: str, bounds: ImuCsvBounds) -> tuple[int, list[float]]:
        nonlocal parsed
        parsed += 1
        return sample(no, s, bounds)

    monkeypatch.setattr(imu_csv, "_sample", counting)
    text = "".join(f"{i},0,0,0,0,0,9.8\n" for i in range(1, 10_001))
    with pytest.raises(ImuCsvError, match="line 101: more than 100 samples") as info:
        parse_imu_csv(text, ImuCsvBounds(max_samples=100))
    assert info.value.line == 101
    assert parsed == 100


def test_norm_error_is_strict_at_the_limit() -> None:
    assert norm_error([3.0, 4.0, 0.0], 5.0001, "gyro", "rad/s") is None
    assert (
        norm_error([3.0, 4.0, 0.0], 5.0, "gyro", "rad/s")
        == "|gyro| = 5 rad/s is not below the limit of 5 rad/s"
    )
    assert norm_error([float("nan"), 0.0, 0.0], 5.0, "gyro", "rad/s") is not None
