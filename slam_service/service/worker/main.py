"""Entry point of a worker process (spawn): lower its priority, open the session, serve the pipe.

gtsam is imported only here, inside the spawned process (:func:`open_session` imports the pipeline); the
top level of this package imports neither gtsam nor OpenCV (an import-linter contract and a test check
it). The worker's stdout and stderr (gtsam's C++ aborts included) go to its session's log. A worker whose
parent dies sees the pipe close and exits.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import traceback
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Final

from slam_service.service.engine import (
    CloseRequest,
    EngineError,
    EngineInfo,
    FinishRequest,
    IngestRequest,
    OpenRequest,
    QueryRequest,
    Reply,
    WaitRequest,
)
from slam_service.service.engine_errors import START_MAP_REFUSED
from slam_service.service.worker.child_session import ChildSession
from slam_service.service.worker.priority import lower_priority, own_session

if TYPE_CHECKING:  # imported inside the worker process only (open_session)
    from slam_service.pipeline.slam import SlamPipeline

log = logging.getLogger(__name__)

_LIBRARY_SETTINGS: Final = contextlib.ExitStack()  # worker side: kept until the process exits


def _redirect_output(log_path: str | None) -> None:
    """Send fds 1 and 2 (Python's and C++'s output) to the session's worker log."""
    if log_path is None:
        return
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    # line-buffered text streams on the new fds, for as long as the process lives
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)


def open_session(conn: Connection, request: OpenRequest) -> ChildSession:
    """Build the session's pipeline (this is where gtsam and OpenCV are imported); :class:`EngineError`
    names a bad config or setup."""
    from pydantic import ValidationError

    from slam_service.pipeline.threads import single_threaded_libraries, tune_malloc

    # As the offline run (pipeline/threads.py): the look-ahead observer thread is the parallelism, the
    # libraries' own pools only oversubscribe the cores; image-sized temporaries reuse freed heap blocks.
    # The worker runs nothing else, so both hold for the process's life.
    tune_malloc()
    _LIBRARY_SETTINGS.enter_context(single_threaded_libraries())

    from slam_service.pipeline.slam import PipelineConfig, PipelineError, SensorSetup, SlamPipeline

    setup = request.setup
    try:
        config = PipelineConfig.model_validate(request.config or {})
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise EngineError(f"session {request.session_id!r}: config.{where}: {first['msg']}") from None
    sensor_setup = SensorSetup(
        mode=setup.pipeline_mode,
        cameras=setup.cameras,
        T_b_c=setup.T_b_c,
        depth_scale=setup.depth_scale,
        depth_invalid=setup.depth_invalid,
    )
    if setup.inertial and setup.imu is not None:
        config = config.with_imu_noise(setup.imu.noise)  # as `slam-service run` takes imu0/sensor.yaml's
    try:
        pipeline = SlamPipeline(
            sensor_setup, config, inertial=setup.inertial, odometry=setup.odometry, gps=setup.gps
        )
    except PipelineError as e:
        raise EngineError(f"session {request.session_id!r}: {e}") from None
    if setup.map_id is not None:
        _take_start_map(pipeline, request)
    return ChildSession(conn, request, pipeline)


def _take_start_map(pipeline: SlamPipeline, request: OpenRequest) -> None:
    """Load the session's start map (``setup.map_id``; its copy in the session's folder) into the new
    pipeline before any frame, at every open: a replay after a restart starts from the same map."""
    from slam_service.io.map_file import MapFileError, load_map
    from slam_service.pipeline.map_import import take_map
    from slam_service.pipeline.slam import PipelineError
    from slam_service.service.data_dir import DataDir

    sid, map_id = request.session_id, request.setup.map_id
    where = f"map {map_id!r}"
    try:
        slam_map = load_map(DataDir(request.data_dir).start_map_path(sid))
        take_map(pipeline, slam_map, request.setup.localize_only, where)
    except (MapFileError, PipelineError) as e:
        raise EngineError(f"session {sid!r}: {START_MAP_REFUSED}: {e}") from None
    log.info("session %s: %s taken (%s)", sid, where, request.setup.map_mode)


def _log_to(log_path: str | None) -> None:
    """Output and logging of this worker to ``log_path`` (the session's log; None: inherited)."""
    _redirect_output(log_path)
    logging.basicConfig(
        stream=sys.stderr,
        level=logging.INFO,
        format=f"%(asctime)s worker[{os.getpid()}] %(levelname)s %(message)s",
        force=True,
    )


def _preload() -> None:
    """Import what opening a session imports (the pipeline: gtsam, OpenCV, pycolmap), as a warm spare
    does before it is given a session."""
    import pydantic  # noqa: F401

    import slam_service.pipeline.slam  # noqa: F401


def worker_main(
    conn: Connection,
    log_path: str | None,
    max_image_pixels: int | None,
    nice_increment: int = 0,
    background: bool = False,
    preload: bool = False,
) -> None:
    """Entry point of a worker process (spawn): lower its CPU priority, (a warm spare: import the pipeline
    and wait,) open the session, then serve the pipe until closed."""
    if preload:  # a warm spare: its priority comes with its session (it can only be lowered, not raised)
        if Path("/proc/self/task").is_dir():
            own_session()  # a scheduling group of its own already: the imports do not spend the API's share
        niceness = os.getpriority(os.PRIO_PROCESS, 0)
    else:
        niceness = lower_priority(nice_increment, background=background)
    _log_to(log_path)
    if max_image_pixels is not None:
        os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = str(int(max_image_pixels))  # read once, at import cv2
    if preload:
        try:
            _preload()
        except Exception:  # the open below fails the same way and says so in the session's log
            log.exception("preloading the pipeline failed")
    session: ChildSession | None = None
    try:
        first = conn.recv()
    except (EOFError, OSError):
        return
    if not isinstance(first, OpenRequest):
        conn.send(Reply(getattr(first, "rid", -1), error=f"the first request must be open, got {first!r}"))
        return
    if first.log_path is not None:
        _log_to(first.log_path)
    if first.priority is not None:
        niceness = lower_priority(first.priority[0], background=first.priority[1])
    try:
        session = open_session(conn, first)
        upto = session.start(first.snapshot)
    except Exception as e:
        msg = str(e) if isinstance(e, EngineError) else f"{type(e).__name__}: {e}"
        log.error("open failed: %s\n%s", msg, traceback.format_exc())
        conn.send(Reply(first.rid, error=msg))
        return
    log.info("session %s open (%s, niceness %d)", first.session_id, session.pipeline.setup.mode, niceness)
    conn.send(
        Reply(
            first.rid,
            EngineInfo(
                first.session_id, os.getpid(), session.pipeline.setup.mode, first.setup.warnings, upto
            ),
        )
    )
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            log.info("the parent closed the pipe: exiting")
            os._exit(0)  # do not wait for a frame in flight: the session is restorable
        if isinstance(req, IngestRequest):
            session.ingest(req.seq)
        elif isinstance(req, QueryRequest):
            try:
                session.reply(req.rid, session.query(req.what))
            except Exception as e:
                session.reply(req.rid, error=f"{req.what}: {type(e).__name__}: {e}")
        elif isinstance(req, WaitRequest):
            session.wait(req)
        elif isinstance(req, FinishRequest):
            session.finish(req.rid)
        elif isinstance(req, CloseRequest):
            session.stop()
            session.reply(req.rid, None)
            log.info("closed")
            return
        else:
            session.reply(getattr(req, "rid", -1), error=f"unexpected request {type(req).__name__}")
