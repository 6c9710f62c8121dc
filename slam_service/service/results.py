"""What a session computed, in the forms the service serves it: the trajectory as a JSON document or TUM /
KITTI / EuRoC text, the map as a JSON document, binary PLY or a zipped COLMAP text model, the ground truth
read and stored as TUM, and the metrics of the trajectory against it (DESIGN.md, "Process model": the HTTP
layer only adds statuses, headers and media types).

- Trajectory: ``T_w_c`` of the left camera; the text forms are ``io.trajectory_io``'s writers, so they are
  byte for byte what ``slam-service run`` writes (``trajectory.tum``, ``keyframes.tum``). KITTI text has no
  time. Quaternions are (w, x, y, z) as ``format_tum`` computes them.
- Covariance (JSON only: the text formats have no column for it): the window's 6x6 marginal covariance of
  each keyframe pose (``engine.PoseCovariances``; rx ry rz tx ty tz, right perturbation as gtsam's Pose3),
  relative to the window's gauge keyframe (``backend/covariance.py``).
- Map: landmarks in W. Colours are the RGB-D pipeline's (BGR in ``engine.MapPoints``, RGB here), none for
  the other sensors. The COLMAP model comes from one engine query (``engine.KeyframeMap``): the camera the
  pipeline measures in (the rectified left camera for stereo), the keyframes as images
  (``kf_<id>_<t_ns>.png``, as ``slam-service run`` names them) with their observations, the landmarks with
  their tracks, written by ``io.colmap_model`` without pycolmap: the API process never loads it (its glog
  signal handlers would take SIGTERM, and with it the graceful shutdown, away from uvicorn).
- Ground truth: a TUM file of ``T_w_c`` of the left camera under the session's ``exports/`` directory
  (``durable.write_durable``: fsynced, atomic); a JSON body is stored as the TUM text ``format_tum`` writes.
- Metrics: ``eval.evaluate`` (imported on the first request: it brings matplotlib) of the whole trajectory
  against the ground truth, SE(3) alignment or Sim(3) for monocular sensors.

Every function here is pure or touches one file; the callers run them in worker threads.
"""

from __future__ import annotations

import io
import re
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.quaternion import quat_from_matrix, quat_to_matrix
from slam_service.io.colmap_model import ColmapModelError, colmap_model_files, keyframe_model
from slam_service.io.ply import format_ply
from slam_service.io.timestamps import format_seconds
from slam_service.io.trajectory_io import (
    EUROC_HEADER,
    QUAT_NORM_TOL,
    ROTATION_TOL,
    TUM_HEADER,
    TrajectoryFormatError,
    format_euroc,
    format_kitti,
    format_tum,
    parse_tum,
)
from slam_service.messages import Trajectory
from slam_service.service.engine import KeyframeMap, MapPoints, PoseCovariances

if TYPE_CHECKING:
    from slam_service.eval import AlignMethod

TextFormat = Literal["tum", "kitti", "euroc"]
Box = tuple[tuple[float, float, float], tuple[float, float, float]]

GROUND_TRUTH_FILE: Final = "ground_truth.tum"
GROUND_TRUTH_NAME: Final = "ground-truth"  # the "file" name parse errors cite: "ground-truth:LINE: ..."
MAX_DT_S: Final = 0.01  # association tolerance of the metrics, as `slam-service eval --max-dt`
MONO_SENSORS: Final = frozenset({"mono", "mono-inertial"})
TRAJECTORY_SUFFIX: Final[dict[str, str]] = {"tum": "tum", "kitti": "kitti.txt", "euroc": "csv"}
_LINE: Final = re.compile(rf"^{re.escape(GROUND_TRUTH_NAME)}:(\d+): ")
_ZIP_TIME: Final = (1980, 1, 1, 0, 0, 0)  # fixed member times: the same model gives the same zip bytes


class ResultError(Exception):
    """A result that cannot be produced from what the session has (the message says why)."""


class NotRepresentable(ResultError):
    """The map has no form in the requested format (e.g. a camera with skew: COLMAP has none)."""


class NothingToEvaluate(ResultError):
    """The trajectory cannot be evaluated against the ground truth (no pose yet, nothing associated...)."""


class GroundTruthError(ValueError):
    """A ground truth that does not read: ``line`` is the 1-based TUM line at fault, or ``pose`` the index of
    the pose given as numbers (both None: the whole body)."""

    def __init__(self, message: str, *, line: int | None = None, pose: int | None = None) -> None:
        super().__init__(message)
        self.line = line
        self.pose = pose


def seconds(t_ns: int) -> float:
    """Int ns -> float seconds: the nearest float to the exact 9-decimal text ``io.timestamps`` writes."""
    return float(format_seconds(t_ns))


# ---------------------------------------------------------------------------------------- trajectory
def trajectory_document(
    session_id: str, traj: Trajectory, keyframes: bool, covariances: PoseCovariances | None = None
) -> dict[str, Any]:
    """The trajectory as the API's ``TrajectoryResponse`` document (plain dicts: a long trajectory is not
    validated pose by pose). The engine gives keyframe poses without their ids: ``kf_id`` is null. With
    ``covariances`` each pose has a ``covariance`` column: the 6x6 of the keyframe at its timestamp, null for
    a frame that is no keyframe or a keyframe without one (``engine.PoseCovariances``)."""
    if len(traj) == 0:
        return {"session_id": session_id, "keyframes": keyframes, "poses": []}
    q = quat_from_matrix(traj.poses[:, :3, :3], tol=ROTATION_TOL)
    poses = [
        {"t": seconds(ns), "t_ns": ns, "position": p, "quaternion": qq, "kf_id": None}
        for ns, p, qq in zip(traj.t_ns.tolist(), traj.poses[:, :3, 3].tolist(), q.tolist(), strict=True)
    ]
    if covariances is not None:
        by_t = dict(zip(covariances.t_ns.tolist(), np.asarray(covariances.covariance).tolist(), strict=True))
        for pose in poses:
            pose["covariance"] = by_t.get(pose["t_ns"])
    return {"session_id": session_id, "keyframes": keyframes, "poses": poses}


def trajectory_text(traj: Trajectory, fmt: TextFormat, name: str) -> str:
    """TUM / KITTI / EuRoC text, as ``slam-service run`` writes it; a trajectory without poses yet is the
    format's header alone (the writers refuse an empty trajectory: no file is written offline then)."""
    if len(traj) == 0:
        return {"tum": TUM_HEADER + "\n", "kitti": "", "euroc": EUROC_HEADER + "\n"}[fmt]
    writer = {"tum": format_tum, "kitti": format_kitti, "euroc": format_euroc}[fmt]
    return writer(traj, name)


# ----------------------------------------------------------------------------------------------- map
def rgb_of(points: MapPoints, sensor: str) -> NDArray[np.uint8] | None:
    """RGB colours (N, 3) of RGB-D landmarks (the pipeline samples BGR images), None for other sensors."""
    if not sensor.startswith("rgbd"):
        return None
    return np.ascontiguousarray(np.asarray(points.colour, dtype=np.uint8).reshape(-1, 3)[:, ::-1])


def map_document(
    session_id: str, points: MapPoints, sensor: str, box: Box | None, limit: int
) -> dict[str, Any]:
    """The API's ``MapResponse`` document: landmarks inside the (inclusive) ``box``, the first ``limit`` by id."""
    ids = np.asarray(points.ids, dtype=np.int64).reshape(-1)
    p_w = np.asarray(points.p_w, dtype=np.float64).reshape(-1, 3)
    rgb = rgb_of(points, sensor)
    keep = np.ones(ids.shape[0], dtype=bool)
    if box is not None:
        lo, hi = np.asarray(box[0]), np.asarray(box[1])
        keep = np.all((p_w >= lo) & (p_w <= hi), axis=1)
    inside = np.flatnonzero(keep)
    inside = inside[np.argsort(ids[inside], kind="stable")]
    shown = inside[:limit]
    colours = [None] * shown.size if rgb is None else rgb[shown].tolist()
    return {
        "session_id": session_id,
        "total": int(inside.size),
        "truncated": bool(shown.size < inside.size),
        "points": [
            {"id": i, "xyz": xyz, "rgb": c}
            for i, xyz, c in zip(ids[shown].tolist(), p_w[shown].tolist(), colours, strict=True)
        ],
    }


def map_ply(points: MapPoints, sensor: str) -> bytes:
    """The landmarks as binary PLY (``io.ply``), coloured for RGB-D."""
    return format_ply(np.asarray(points.p_w).reshape(-1, 3), rgb_of(points, sensor))


def colmap_zip(session_id: str, sensor: str, kmap: KeyframeMap) -> bytes:
    """A zip of the COLMAP text model at its root (module docstring); :class:`NotRepresentable` when the
    model has no COLMAP form."""
    points = kmap.points
    model = keyframe_model(
        [kmap.camera],
        kmap.T_w_c,
        np.asarray(points.p_w, dtype=np.float64).reshape(-1, 3),
        image_names=[
            f"kf_{k:06d}_{t}.png" for k, t in zip(kmap.kf_ids.tolist(), kmap.kf_t_ns.tolist(), strict=True)
        ],
        colors=rgb_of(points, sensor),
        obs_image=kmap.obs_image,
        obs_point=kmap.obs_point,
        obs_uv=kmap.obs_uv,
    )
    try:
        files = colmap_model_files(model, binary=False)
    except ColmapModelError as e:
        raise NotRepresentable(f"session {session_id!r}: no COLMAP model: {e}") from None
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name in sorted(files):
            z.writestr(zipfile.ZipInfo(name, _ZIP_TIME), files[name], zipfile.ZIP_DEFLATED)
    return buf.getvalue()


# -------------------------------------------------------------------------------------- ground truth
def parse_ground_truth(body: bytes) -> Trajectory:
    """A TUM body -> Trajectory; :class:`GroundTruthError` names the line (``ground-truth:N: ...``)."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as e:
        line = body[: e.start].count(b"\n") + 1
        msg = f"{GROUND_TRUTH_NAME}:{line}: byte 0x{body[e.start]:02x} at offset {e.start} is not UTF-8 text"
        raise GroundTruthError(msg, line=line) from None
    try:
        return parse_tum(text, GROUND_TRUTH_NAME)
    except TrajectoryFormatError as e:
        m = _LINE.match(str(e))
        raise GroundTruthError(str(e), line=int(m.group(1)) if m else None) from None


def ground_truth_from_poses(
    t_ns: Sequence[int], position: Sequence[Sequence[float]], quaternion_wxyz: Sequence[Sequence[float]]
) -> Trajectory:
    """Poses given as numbers (the JSON form) -> Trajectory, with the checks of a TUM file (times not
    decreasing, quaternion norms 1 within ``io.trajectory_io.QUAT_NORM_TOL``); the error names the pose."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    p = np.asarray(position, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(quaternion_wxyz, dtype=np.float64).reshape(-1, 4)
    if t.size == 0 or not t.size == p.shape[0] == q.shape[0]:
        raise GroundTruthError(f"{t.size} timestamps, {p.shape[0]} positions, {q.shape[0]} quaternions")
    norms = np.linalg.norm(q, axis=1)
    for i in range(t.size):
        if i and t[i] < t[i - 1]:
            raise GroundTruthError(
                f"poses[{i}]: timestamp {format_seconds(int(t[i]))} s is earlier than the previous one "
                f"({format_seconds(int(t[i - 1]))} s); timestamps must not decrease",
                pose=i,
            )
        if not abs(norms[i] - 1.0) <= QUAT_NORM_TOL:
            raise GroundTruthError(
                f"poses[{i}]: quaternion norm {norms[i]:.6g} is not 1 within {QUAT_NORM_TOL}", pose=i
            )
    T = np.zeros((t.size, 4, 4))
    T[:, :3, :3] = quat_to_matrix(q)  # normalises, as a TUM file's quaternions are
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return Trajectory(t_ns=t, poses=T)


def ground_truth_tum(gt: Trajectory) -> bytes:
    """The stored form of a ground truth given as numbers: TUM text (``format_tum``)."""
    return format_tum(gt, GROUND_TRUTH_NAME).encode()


def ground_truth_path(exports_dir: Path) -> Path:
    """Where a session's ground truth is kept (its ``exports/`` directory)."""
    return exports_dir / GROUND_TRUTH_FILE


def read_ground_truth(exports_dir: Path) -> Trajectory | None:
    """The stored ground truth of a session, None when none was stored."""
    try:
        body = ground_truth_path(exports_dir).read_bytes()
    except FileNotFoundError:
        return None
    return parse_ground_truth(body)


# ---------------------------------------------------------------------------------------------- metrics
def alignment(sensor: str, align: Literal["auto", "se3", "sim3", "none"]) -> AlignMethod:
    """``auto``: Sim(3) for monocular sensors (their scale is unobservable), SE(3) otherwise."""
    if align == "auto":
        return "sim3" if sensor in MONO_SENSORS else "se3"
    return align


def _describe(traj: Trajectory) -> str:
    """'N poses, t0..t1 s' and how many of them repeat a timestamp (a ground truth may)."""
    t = traj.t_ns
    repeated = int(np.count_nonzero(np.diff(t) == 0)) if t.size > 1 else 0
    span = f"{format_seconds(int(t[0]))}..{format_seconds(int(t[-1]))} s" if t.size else "no time"
    extra = f", {repeated} of them repeating the previous timestamp" if repeated else ""
    return f"{t.size} pose{'' if t.size == 1 else 's'}, {span}{extra}"


def metrics_document(
    session_id: str,
    est: Trajectory,
    gt: Trajectory,
    align: AlignMethod,
    rpe_delta: float,
    rpe_unit: Literal["f", "m"],
) -> dict[str, Any]:
    """``eval.evaluate`` as the API's ``MetricsResponse`` document; :class:`NothingToEvaluate` when there is
    nothing to evaluate (no tracked pose yet, no pose associated within :data:`MAX_DT_S`...).

    Poses are always paired by time: a live session's frames and a stored ground truth both carry
    timestamps, so ``eval``'s index matching of KITTI poses without time never applies (a pose at t = 0
    would look like pose index 0 to it)."""
    from slam_service.eval import AlignmentError, AssociationError, MetricsError, evaluate

    if len(est) == 0:
        raise NothingToEvaluate(f"session {session_id!r} has no tracked pose yet")
    try:
        report = evaluate(
            est,
            gt,
            align=align,
            max_dt_s=MAX_DT_S,
            rpe_delta=rpe_delta,
            rpe_unit=rpe_unit,
            match="time",
        )
    except (AssociationError, AlignmentError, MetricsError) as e:
        raise NothingToEvaluate(
            f"session {session_id!r}: the trajectory cannot be evaluated against the ground truth: {e} "
            f"(trajectory: {_describe(est)}; ground truth: {_describe(gt)}; poses are paired by time "
            f"within {MAX_DT_S} s)"
        ) from None
    doc = report.to_dict()
    doc.pop("plot", None)
    doc["session_id"] = session_id
    return doc
