"""``slam-service upload SEQUENCE --server URL --sensor ... --out DIR``: a sequence through the service.

:func:`upload_sequence` zips a folder (streaming, to a temporary file; an archive is sent as it is),
uploads it (``POST /v1/uploads`` with an Idempotency-Key, so a retried upload cannot run twice), follows
the operation with a progress callback, stores the sequence's ground truth in the session when it has one
(``PUT .../ground-truth``: the left camera's ``T_w_c``, as ``Sequence.ground_truth_cam0``), then
downloads ``trajectory.tum``, ``keyframes.tum``, ``map.ply`` and, with ground truth, ``metrics.json`` into
the output folder. With ``final_ba`` the session is finished first (``POST /v1/sessions/{id}:finish``:
the final global bundle adjustment, as ``slam-service run --final-ba``), and the downloads are its final
stage. It needs more than the client (:mod:`slam_service.io` reads the ground truth), hence a
module of its own.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
import time
import uuid
import zipfile
from pathlib import Path
from typing import Any, Final, Literal, get_args

import httpx

from api.schemas import Operation
from slam_service.client import ClientError, Progress, SlamClient
from slam_service.io.sequence import SequenceError, open_sequence
from slam_service.io.sequence_source import ArchiveError
from slam_service.io.trajectory_io import format_tum

# Already compressed (images): stored as they are; everything else (text, csv, yaml) deflated.
_STORED: Final = frozenset({".png", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".zip", ".gz"})
_UPLOAD_ATTEMPTS: Final = 3
Format = Literal["auto", "tum", "euroc", "kitti"]


class UploadError(ValueError):
    """The upload cannot be done, or the operation failed or was cancelled (the message says why)."""


def zip_folder(folder: str | os.PathLike[str], dest: str | os.PathLike[str]) -> Path:
    """Zip ``folder`` into ``dest`` with the folder as the archive's one top-level folder (so the service
    names the session after it). Files are streamed from disk; anything but regular files and folders
    (symbolic links, devices) is refused, as the service would refuse it."""
    root = Path(folder)
    out = Path(dest)
    with zipfile.ZipFile(out, "w", allowZip64=True) as z:
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            here = Path(dirpath)
            for name in (*dirnames, *sorted(filenames)):
                p = here / name
                st = p.lstat()
                if stat.S_ISLNK(st.st_mode) or not (stat.S_ISREG(st.st_mode) or stat.S_ISDIR(st.st_mode)):
                    raise UploadError(
                        f"{p}: not a regular file or folder (the service reads regular files only)"
                    )
            for name in sorted(filenames):
                p = here / name
                arcname = f"{root.name}/{p.relative_to(root).as_posix()}"
                kind = zipfile.ZIP_STORED if p.suffix.lower() in _STORED else zipfile.ZIP_DEFLATED
                z.write(p, arcname, compress_type=kind)
    return out


def ground_truth_tum(sequence: str | os.PathLike[str], format: Format, camera: str | None) -> str | None:
    """The sequence's ground truth as TUM text of the left camera (``T_w_c0 = T_w_b T_b_c0`` when it is
    given for the body, as ``Sequence.ground_truth_cam0``), or None without one."""
    with open_sequence(sequence, format=format, camera=camera) as seq:
        gt = seq.ground_truth_cam0()
        return None if gt is None else format_tum(gt, "ground truth")


def _upload(
    client: SlamClient,
    archive: Path,
    sensor: str,
    format: str,
    camera: str | None,
    key: str,
    aiding: dict[str, bool],
) -> Operation:
    """The POST, retried with the same Idempotency-Key when the connection fails (no work runs twice)."""
    for attempt in range(1, _UPLOAD_ATTEMPTS + 1):
        try:
            return client.upload(archive, sensor, format=format, camera=camera, idempotency_key=key, **aiding)
        except httpx.TransportError:
            if attempt == _UPLOAD_ATTEMPTS:
                raise
            time.sleep(attempt)
    raise AssertionError("unreachable")


def upload_sequence(
    server_url: str,
    sequence_path: str | os.PathLike[str],
    sensor: str,
    out_dir: str | os.PathLike[str],
    api_key: str | None = None,
    format: str | None = None,
    camera: str | os.PathLike[str] | None = None,
    progress: Progress | None = None,
    odometry: bool = False,
    gps: bool = False,
    final_ba: bool = False,
) -> dict[str, Any]:
    """Run a sequence (folder or .zip / .tar / .tar.gz) through the service at ``server_url`` and download
    the results into ``out_dir`` (module docstring); returns a summary (operation, session, counts, files,
    ATE when there is ground truth; with ``final_ba``, the finish operation and its ``final_ba`` report).
    ``progress`` is called with the operation at each poll. A failed or cancelled operation raises
    :class:`UploadError` with the service's message."""
    seq_path = Path(sequence_path)
    if not seq_path.exists():
        raise UploadError(f"{seq_path}: no such file or folder")
    fmt: Format = "auto"
    if format is not None:
        if format not in get_args(Format):
            raise UploadError(f"format must be one of {', '.join(get_args(Format))}, got {format!r}")
        fmt = format  # type: ignore[assignment]  # checked just above
    cam = None if camera is None else str(camera)
    if cam is not None and not Path(cam).is_file():
        raise UploadError(f"{cam}: no such camera.yaml")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with (
        SlamClient(server_url, api_key=api_key) as client,
        tempfile.TemporaryDirectory(prefix="slam-upload-") as tmp,
    ):
        archive = zip_folder(seq_path, Path(tmp) / f"{seq_path.name}.zip") if seq_path.is_dir() else seq_path
        archive_bytes = archive.stat().st_size
        t_upload = time.perf_counter()
        op = _upload(client, archive, sensor, fmt, cam, uuid.uuid4().hex, {"odometry": odometry, "gps": gps})
        upload_s = time.perf_counter() - t_upload
        op = client.wait_operation(op.id, progress=progress)
        if op.error is not None or op.response is None:
            code = op.error.code if op.error is not None else "?"
            message = op.error.message if op.error is not None else "no response"
            raise UploadError(f"operation {op.id} {op.metadata.state} (code {code}): {message}")
        sid = op.response.session_id
        finish: Operation | None = None
        if final_ba:  # the downloads below are then the final stage (the server's default once finished)
            finish = client.finish(sid, progress=progress)
            if finish.error is not None or finish.response is None:
                code = finish.error.code if finish.error is not None else "?"
                message = finish.error.message if finish.error is not None else "no response"
                raise UploadError(f"operation {finish.id} {finish.metadata.state} (code {code}): {message}")
        files: dict[str, str] = {}
        traj = f"/v1/sessions/{sid}/trajectory"
        files["trajectory"] = str(client.download(traj, out / "trajectory.tum", params={"format": "tum"}))
        files["keyframes"] = str(
            client.download(traj, out / "keyframes.tum", params={"format": "tum", "keyframes": "true"})
        )
        files["map"] = str(
            client.download(f"/v1/sessions/{sid}/map", out / "map.ply", params={"format": "ply"})
        )
        try:
            gt = ground_truth_tum(seq_path, fmt, cam)
        except (SequenceError, ArchiveError) as e:  # the service read it: this should not happen
            raise UploadError(f"{seq_path}: cannot read its ground truth here: {e}") from e
        metrics: dict[str, Any] | None = None
        if gt is not None:
            client.put_ground_truth(sid, gt)
            try:
                m = client.metrics(sid)
            except ClientError as e:  # e.g. too few poses matched: the files above are still useful
                metrics = {"error": e.detail}
            else:
                metrics = m.model_dump(mode="json")
                (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
                files["metrics"] = str(out / "metrics.json")
    md = op.metadata
    return {
        "operation": op.id,
        "session_id": sid,
        "state": md.state,
        "format": md.format,
        "sensor": md.sensor,
        "frames_total": md.frames_total,
        "frames_done": md.frames_done,
        "fps": md.fps,
        "upload_s": upload_s,
        "wall_time_s": time.perf_counter() - t0,
        "archive_bytes": archive_bytes,
        "files": files,
        "ground_truth": gt is not None,
        "ate_rmse_m": None if metrics is None or "ate" not in metrics else metrics["ate"]["rmse"],
        "alignment": None if metrics is None else metrics.get("alignment"),
        "metrics": metrics,
        "finish_operation": None if finish is None else finish.id,
        "final_ba": None
        if finish is None or finish.response is None or finish.response.final_ba is None
        else finish.response.final_ba.model_dump(mode="json"),
    }
