"""Trajectory files: TUM, KITTI and EuRoC/ASL csv (DESIGN.md "Conventions").

The only code that reads or writes trajectory files. Quaternion order is converted here and nowhere
else: TUM stores ``qx qy qz qw``, EuRoC csv ``q_w q_x q_y q_z``, the code ``(w, x, y, z)``.

- TUM: ``t tx ty tz qx qy qz qw`` per line, t in seconds; ``#`` comments and blank lines skipped.
  Seconds are parsed as decimals, so ``1403715524.907143168`` becomes exactly 1403715524907143168 ns
  (more than 9 decimals round half-even to the nanosecond). Written with 9 decimals.
- KITTI: 12 numbers per line, the 3x4 ``[R | t]`` of ``T_w_c`` row-major. KITTI files carry no time:
  without a times file ``t_ns`` is the pose index (``t_ns[i] == i``, i.e. 1 ns apart). Such
  trajectories are compared by index (``slam_service.eval.association.is_index_stamped``), never by
  time. ``times.txt`` is one time in seconds per line.
- EuRoC/ASL csv: ``timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z[, ...]``; header lines start
  with ``#``; extra columns (velocity, biases of ``state_groundtruth_estimate0``) are ignored.

Checks (each failure is a :class:`TrajectoryFormatError` naming the file and 1-based line): field
count, non-numeric or non-finite fields, timestamps going backwards (equal consecutive timestamps
are accepted: TUM's fr2/desk ground truth and real estimators contain them), quaternions whose norm
differs from 1 by more than ``QUAT_NORM_TOL`` (smaller deviations are normalised: files carry 4-7
digits), rotation blocks farther than ``ROTATION_TOL`` from orthonormal (kept as read, as evo does).
Writers validate the poses and write atomically (temporary file + ``os.replace``).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.quaternion import (
    quat_from_matrix,
    quat_to_matrix,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
)
from slam_service.geometry.rotations import is_rotation_matrix
from slam_service.io.timestamps import TimestampError, data_lines, format_seconds, integer_ns, seconds_to_ns
from slam_service.messages import Trajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
TrajectoryFormat = Literal["auto", "tum", "kitti", "euroc"]

#: Largest accepted ``| |q| - 1 |`` of a quaternion read from a file (it is then normalised).
QUAT_NORM_TOL = 1e-3
#: Largest accepted ``max|R^T R - I|`` (and ``|det R - 1|``) of a rotation read or written.
ROTATION_TOL = 1e-4

_NS_PER_S = 1_000_000_000
_INT64_MAX = int(np.iinfo(np.int64).max)
TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"
EUROC_HEADER = "#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z"


class TrajectoryFormatError(ValueError):
    """A malformed trajectory file (message: ``file:line: what is wrong``) or an unwritable pose."""


# --------------------------------------------------------------------------------------- parsing
def _where(name: str, line: int) -> str:
    return f"{name}:{line}"


def _data_lines(text: str, comment: str = "#") -> list[tuple[int, str]]:
    return data_lines(text, comment)


def _seconds_to_ns(token: str, name: str, line: int) -> int:
    try:
        return seconds_to_ns(token, _where(name, line))
    except TimestampError as e:
        raise TrajectoryFormatError(str(e)) from None


def _integer_ns(token: str, name: str, line: int) -> int:
    try:
        return integer_ns(token, _where(name, line))
    except TimestampError as e:
        raise TrajectoryFormatError(str(e)) from None


def _split(
    lines: list[tuple[int, str]], name: str, n_fields: int | None, what: str, sep: str | None = None
) -> list[list[str]]:
    """Fields of each line; ``n_fields`` exact, or (None) at least 8 and as many as the first line."""
    rows = []
    expected = n_fields
    for line, s in lines:
        fields = [f.strip() for f in s.split(sep)]
        if expected is None:
            if len(fields) < 8:
                raise TrajectoryFormatError(
                    f"{_where(name, line)}: expected at least 8 fields ({what}), got {len(fields)}"
                )
            expected = len(fields)
        if len(fields) != expected:
            raise TrajectoryFormatError(
                f"{_where(name, line)}: expected {expected} fields ({what}), got {len(fields)}"
            )
        rows.append(fields)
    return rows


def _floats(
    rows: list[list[str]], lines: list[tuple[int, str]], name: str, first: int, last: int
) -> FloatArray:
    """Columns [first, last) of rows as float64, naming the line of a non-numeric / non-finite field."""
    try:
        a = np.array([r[first:last] for r in rows], dtype=np.float64).reshape(len(rows), last - first)
    except ValueError:
        for (line, _), r in zip(lines, rows, strict=True):
            for k, tok in enumerate(r[first:last], start=first + 1):
                try:
                    float(tok)
                except ValueError:
                    raise TrajectoryFormatError(
                        f"{_where(name, line)}: field {k} ({tok!r}) is not a number"
                    ) from None
        raise
    bad = ~np.isfinite(a)
    if np.any(bad):
        i, k = (int(v) for v in np.argwhere(bad)[0])
        raise TrajectoryFormatError(
            f"{_where(name, lines[i][0])}: field {first + k + 1} ({rows[i][first + k]!r}) is not finite"
        )
    return a


def _check_monotonic(t_ns: IntArray, lines: Sequence[int], name: str) -> None:
    back = np.flatnonzero(np.diff(t_ns) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise TrajectoryFormatError(
            f"{_where(name, lines[i])}: timestamp {_format_seconds(int(t_ns[i]))} s is earlier than the "
            f"previous one ({_format_seconds(int(t_ns[i - 1]))} s); timestamps must not decrease"
        )


def _poses_from_quat(p: FloatArray, q_wxyz: FloatArray, lines: Sequence[int], name: str) -> FloatArray:
    norms = np.linalg.norm(q_wxyz, axis=1)
    bad = np.abs(norms - 1.0) > QUAT_NORM_TOL
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise TrajectoryFormatError(
            f"{_where(name, lines[i])}: quaternion norm {norms[i]:.6g} is not 1 within {QUAT_NORM_TOL}"
        )
    T = np.zeros((p.shape[0], 4, 4))
    T[:, :3, :3] = quat_to_matrix(q_wxyz)  # normalises
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return T


def _empty(name: str, what: str) -> TrajectoryFormatError:
    return TrajectoryFormatError(f"{name}: no {what} (every line is blank or a '#' comment)")


def parse_tum(text: str, name: str) -> Trajectory:
    """TUM ``t tx ty tz qx qy qz qw`` text -> Trajectory (exact ns; quaternion reordered to wxyz)."""
    lines = _data_lines(text)
    if not lines:
        raise _empty(name, "poses")
    rows = _split(lines, name, 8, "t tx ty tz qx qy qz qw")
    nums = _floats(rows, lines, name, 1, 8)
    line_no = [ln for ln, _ in lines]
    t_ns = np.array([_seconds_to_ns(r[0], name, ln) for r, ln in zip(rows, line_no, strict=True)], np.int64)
    _check_monotonic(t_ns, line_no, name)
    poses = _poses_from_quat(nums[:, :3], quat_xyzw_to_wxyz(nums[:, 3:7]), line_no, name)
    return Trajectory(t_ns=t_ns, poses=poses)


def parse_kitti_times(text: str, name: str) -> IntArray:
    """KITTI ``times.txt`` (one time in seconds per line) -> int64 ns, exact, non-decreasing."""
    lines = _data_lines(text)
    if not lines:
        raise _empty(name, "times")
    rows = _split(lines, name, 1, "time in seconds")
    line_no = [ln for ln, _ in lines]
    t_ns = np.array([_seconds_to_ns(r[0], name, ln) for r, ln in zip(rows, line_no, strict=True)], np.int64)
    _check_monotonic(t_ns, line_no, name)
    return t_ns


def parse_kitti(
    text: str,
    name: str,
    times_s: ArrayLike | None = None,
    *,
    times_ns: ArrayLike | None = None,
) -> Trajectory:
    """KITTI poses (12 numbers per line, ``[R | t]`` row-major) -> Trajectory.

    Time stamps: ``times_ns`` (exact, e.g. from :func:`parse_kitti_times`), else ``times_s``
    (float seconds, rounded to the ns), else the pose index (``t_ns[i] == i``: match by index).
    """
    lines = _data_lines(text)
    if not lines:
        raise _empty(name, "poses")
    rows = _split(lines, name, 12, "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz")
    m = _floats(rows, lines, name, 0, 12).reshape(-1, 3, 4)
    line_no = [ln for ln, _ in lines]
    ok = is_rotation_matrix(m[:, :, :3], ROTATION_TOL)
    if not np.all(ok):
        i = int(np.flatnonzero(~ok)[0])
        R = m[i, :, :3]
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        raise TrajectoryFormatError(
            f"{_where(name, line_no[i])}: rotation is not orthonormal (max|R^T R - I| = {err:.3g}, "
            f"det = {np.linalg.det(R):.6g}; tolerance {ROTATION_TOL})"
        )
    poses = np.zeros((m.shape[0], 4, 4))
    poses[:, :3, :] = m
    poses[:, 3, 3] = 1.0
    n = poses.shape[0]
    if times_ns is not None and times_s is not None:
        raise TrajectoryFormatError(f"{name}: give times_ns or times_s, not both")
    if times_ns is not None:
        t = np.asarray(times_ns)
        if not np.issubdtype(t.dtype, np.integer):
            raise TrajectoryFormatError(f"{name}: times_ns must be integers (got dtype {t.dtype})")
        t_ns = t.astype(np.int64).reshape(-1)
    elif times_s is not None:
        ts = np.asarray(times_s, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(ts)):
            raise TrajectoryFormatError(f"{name}: times_s contains NaN or inf")
        t_ns = np.rint(ts * 1e9).astype(np.int64)
    else:
        return Trajectory(t_ns=np.arange(n, dtype=np.int64), poses=poses)
    if t_ns.shape[0] != n:
        raise TrajectoryFormatError(f"{name}: {n} poses but {t_ns.shape[0]} times")
    back = np.flatnonzero(np.diff(t_ns) < 0)
    if back.size:
        raise TrajectoryFormatError(
            f"{name}: time of pose {int(back[0]) + 1} is earlier than the previous one"
        )
    return Trajectory(t_ns=t_ns, poses=poses)


def parse_euroc_csv(text: str, name: str) -> Trajectory:
    """EuRoC/ASL csv ``timestamp[ns], px, py, pz, qw, qx, qy, qz, ...`` -> Trajectory."""
    lines = _data_lines(text)
    if not lines:
        raise _empty(name, "poses")
    rows = _split(lines, name, None, "timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...", sep=",")
    nums = _floats(rows, lines, name, 1, 8)
    line_no = [ln for ln, _ in lines]
    t_ns = np.array([_integer_ns(r[0], name, ln) for r, ln in zip(rows, line_no, strict=True)], np.int64)
    _check_monotonic(t_ns, line_no, name)
    poses = _poses_from_quat(nums[:, :3], nums[:, 3:7], line_no, name)  # already (w, x, y, z)
    return Trajectory(t_ns=t_ns, poses=poses)


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise TrajectoryFormatError(f"{path}: not a UTF-8 text file ({e})") from None


def read_trajectory(
    path: str | os.PathLike[str],
    fmt: TrajectoryFormat = "auto",
    times_path: str | os.PathLike[str] | None = None,
) -> Trajectory:
    """Read a trajectory file; ``auto``: ``.csv`` -> EuRoC, else 12 fields -> KITTI, 8 -> TUM.

    ``times_path`` (KITTI only) is a ``times.txt`` giving the time of each pose.
    """
    p = Path(path)
    name = str(p)
    text = _read_text(p)
    kind = fmt
    if kind == "auto":
        if p.suffix.lower() == ".csv":
            kind = "euroc"
        else:
            lines = _data_lines(text)
            if not lines:
                raise _empty(name, "poses")
            line, first = lines[0]
            n = len(first.split())
            if n == 12:
                kind = "kitti"
            elif n == 8:
                kind = "tum"
            else:
                raise TrajectoryFormatError(
                    f"{_where(name, line)}: cannot detect the format: {n} fields (TUM has 8, KITTI 12; "
                    "EuRoC files end in .csv)"
                )
    if times_path is not None and kind != "kitti":
        raise TrajectoryFormatError(f"{name}: a times file only applies to KITTI poses, not {kind}")
    if kind == "tum":
        return parse_tum(text, name)
    if kind == "euroc":
        return parse_euroc_csv(text, name)
    if kind == "kitti":
        times = None
        if times_path is not None:
            tp = Path(times_path)
            times = parse_kitti_times(_read_text(tp), str(tp))
        return parse_kitti(text, name, times_ns=times)
    raise TrajectoryFormatError(f"{name}: unknown format {fmt!r} (auto, tum, kitti, euroc)")


# --------------------------------------------------------------------------------------- writing
def _format_seconds(ns: int) -> str:
    return format_seconds(ns)


def _num(v: float) -> str:
    return repr(float(v))  # shortest string that reads back to the same double


def _checked_poses(traj: Trajectory, name: str) -> FloatArray:
    T = traj.poses
    if T.shape[0] == 0:
        raise TrajectoryFormatError(f"{name}: the trajectory has no poses")
    if not np.all(np.isfinite(T)):
        i = int(np.flatnonzero(~np.all(np.isfinite(T), axis=(1, 2)))[0])
        raise TrajectoryFormatError(f"{name}: pose {i} contains NaN or inf")
    bottom = np.all(T[:, 3, :] == np.array([0.0, 0.0, 0.0, 1.0]), axis=1)
    ok = is_rotation_matrix(T[:, :3, :3], ROTATION_TOL) & bottom
    if not np.all(ok):
        i = int(np.flatnonzero(~ok)[0])
        raise TrajectoryFormatError(
            f"{name}: pose {i} is not a rigid transform (rotation within {ROTATION_TOL}, last row 0 0 0 1)"
        )
    return T


def _quaternions(T: FloatArray, continuous_sign: bool) -> FloatArray:
    """(w, x, y, z) of each pose's rotation: w >= 0 everywhere, or (``continuous_sign``) the sign
    nearest the previous quaternion's, the first with w >= 0, so that a plotted component does not
    jump where w crosses 0."""
    q = quat_from_matrix(T[:, :3, :3], tol=ROTATION_TOL)
    if not continuous_sign:
        return q
    flip = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0.0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
    return np.asarray(q * sign[:, None])


def _comment_lines(comment: str | None) -> list[str]:
    return [f"# {line}" for line in (comment or "").splitlines()]


def format_tum(
    traj: Trajectory,
    name: str = "<trajectory>",
    *,
    comment: str | None = None,
    decimals: int | None = None,
    continuous_sign: bool = False,
) -> str:
    """TUM text ``timestamp tx ty tz qx qy qz qw`` (9-decimal seconds) with a header comment.

    ``comment`` lines go above the column header, each as a ``#`` line. Numbers are written as the
    shortest text that reads back to the same double, or with ``decimals`` fixed decimals (TUM's
    own files have 4-6). ``continuous_sign``: see :func:`_quaternions`.
    """
    T = _checked_poses(traj, name)
    q = quat_wxyz_to_xyzw(_quaternions(T, continuous_sign))
    num = _num if decimals is None else (lambda v: f"{v:.{decimals}f}")
    out = [*_comment_lines(comment), TUM_HEADER]
    for ns, t, qq in zip(traj.t_ns.tolist(), T[:, :3, 3].tolist(), q.tolist(), strict=True):
        out.append(" ".join([_format_seconds(int(ns)), *map(num, t), *map(num, qq)]))
    return "\n".join(out) + "\n"


def format_kitti(traj: Trajectory, name: str = "<trajectory>") -> str:
    """KITTI text: the 3x4 ``[R | t]`` of each pose, row-major, 12 numbers per line (no time)."""
    T = _checked_poses(traj, name)
    return "".join(" ".join(map(_num, m.reshape(12))) + "\n" for m in T[:, :3, :])


def format_kitti_times(traj: Trajectory) -> str:
    """KITTI ``times.txt``: one time per line, seconds with 9 decimals."""
    return "".join(_format_seconds(int(ns)) + "\n" for ns in traj.t_ns.tolist())


def format_euroc(
    traj: Trajectory,
    name: str = "<trajectory>",
    *,
    extra: ArrayLike | None = None,
    header: str = EUROC_HEADER,
    continuous_sign: bool = False,
) -> str:
    """EuRoC/ASL csv ``#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z``.

    ``extra`` (N, k) values are appended to each row, after the quaternion (e.g. the velocity and
    biases of ``state_groundtruth_estimate0/data.csv``), with ``header`` naming every column.
    ``continuous_sign``: see :func:`_quaternions`.
    """
    T = _checked_poses(traj, name)
    q = _quaternions(T, continuous_sign)
    cols = np.concatenate([T[:, :3, 3], q], axis=1)
    if extra is not None:
        more = np.asarray(extra, dtype=np.float64)
        if more.ndim != 2 or more.shape[0] != cols.shape[0]:
            raise TrajectoryFormatError(
                f"{name}: extra columns must be ({cols.shape[0]}, k), got shape {more.shape}"
            )
        cols = np.concatenate([cols, more], axis=1)
    out = [header]
    for ns, row in zip(traj.t_ns.tolist(), cols.tolist(), strict=True):
        out.append(",".join([str(int(ns)), *map(_num, row)]))
    return "\n".join(out) + "\n"


def _atomic_write(path: str | os.PathLike[str], text: str) -> None:
    """Write text to a temporary file beside path, fsync it, then ``os.replace`` it over path."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, (p.stat().st_mode & 0o777) if p.exists() else 0o644)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_tum(
    path: str | os.PathLike[str],
    traj: Trajectory,
    *,
    comment: str | None = None,
    decimals: int | None = None,
    continuous_sign: bool = False,
) -> None:
    """Write a TUM file atomically (options: :func:`format_tum`)."""
    text = format_tum(traj, str(path), comment=comment, decimals=decimals, continuous_sign=continuous_sign)
    _atomic_write(path, text)


def write_kitti(
    path: str | os.PathLike[str], traj: Trajectory, times_path: str | os.PathLike[str] | None = None
) -> None:
    """Write KITTI poses atomically (and, if ``times_path`` is given, a ``times.txt``)."""
    _atomic_write(path, format_kitti(traj, str(path)))
    if times_path is not None:
        _atomic_write(times_path, format_kitti_times(traj))


def write_euroc(
    path: str | os.PathLike[str],
    traj: Trajectory,
    *,
    extra: ArrayLike | None = None,
    header: str = EUROC_HEADER,
    continuous_sign: bool = False,
) -> None:
    """Write an EuRoC/ASL csv atomically (options: :func:`format_euroc`)."""
    text = format_euroc(traj, str(path), extra=extra, header=header, continuous_sign=continuous_sign)
    _atomic_write(path, text)
