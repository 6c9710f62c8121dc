"""``slam-service serve``: the HTTP service, its settings from the arguments and its session manager."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from slam_service.cli.errors import EXIT_OK, CliError

if TYPE_CHECKING:  # serve's types; the modules are imported when serve runs
    from api.service_app import ServiceState
    from api.settings import Settings
    from slam_service.service.sessions import SessionManager


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the HTTP service (SQLite + files under --data-dir, a worker per live session)",
        description="Serve /v1, /docs, /healthz, /readyz, /metrics. Open mode until the first `keys create`.",
    )
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path(os.environ.get("SLAM_SERVICE_DATA_DIR", "slam-data")),
        help="database, frames, snapshots (created if missing; default $SLAM_SERVICE_DATA_DIR or ./slam-data)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0 = any free port)")
    p.add_argument(
        "--max-live-sessions",
        type=int,
        default=None,
        help="sessions with a running worker at once (default: the number of cores); idle ones are evicted",
    )
    p.add_argument(
        "--worker-nice",
        type=int,
        default=None,
        metavar="N",
        help="niceness (0-19) added to each SLAM worker over the server's (default: the settings', 10)",
    )
    p.add_argument(
        "--worker-background",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="run the workers in a CPU scheduling group of their own and SCHED_IDLE (Linux; default: on)",
    )
    p.add_argument(
        "--batch-worker-nice",
        type=int,
        default=None,
        metavar="N",
        help="niceness (0-19) added to the worker of a batch upload (default: the settings', 0)",
    )
    p.add_argument(
        "--imu-wait",
        type=float,
        default=None,
        metavar="S",
        help="seconds a frame of an IMU-fusing session waits for IMU covering it (default: the settings', 0.5)",
    )
    p.add_argument("--log-level", choices=["critical", "error", "warning", "info", "debug"], default="info")
    p.set_defaults(func=_cmd_serve)


def serve_settings(args: argparse.Namespace) -> Settings:
    """The service's settings from ``serve``'s arguments (an option not given keeps the settings' default);
    an invalid value is a :class:`CliError` naming the setting and its bound."""
    import pydantic

    from api.settings import Settings

    given = {
        "max_live_sessions": args.max_live_sessions,
        "worker_nice": args.worker_nice,
        "worker_background": args.worker_background,
        "batch_worker_nice": args.batch_worker_nice,
        "imu_wait_s": args.imu_wait,
    }
    try:
        return Settings(
            data_dir=args.data_dir,
            host=args.host,
            port=args.port,
            **{k: v for k, v in given.items() if v is not None},
        )
    except pydantic.ValidationError as e:
        err = e.errors()[0]
        raise CliError(f"{'.'.join(map(str, err['loc'])) or 'settings'}: {err['msg']}") from None


def session_manager_factory(settings: Settings) -> Callable[[ServiceState], SessionManager]:
    """The hooks factory of ``serve``: a started :class:`SessionManager` with the settings' live-session cap,
    idle eviction, worker priorities (live and batch) and warm spare workers."""
    from slam_service.service.sessions import SessionManager

    def manager(state: ServiceState) -> SessionManager:
        m = SessionManager(
            state.frames,
            max_live=settings.max_live_sessions,
            idle_timeout_s=settings.idle_evict_s,
            worker_nice=settings.worker_nice,
            worker_background=settings.worker_background,
            warm_spares=settings.warm_spare_workers,
            batch_worker_nice=settings.batch_worker_nice,
            imu_wait_s=settings.imu_wait_s,
        )
        m.start()
        return m

    return manager


def _cmd_serve(args: argparse.Namespace) -> int:
    from api.routers import SERVICE_ROUTERS
    from api.routes_viewer import mount_viewer
    from api.service_app import build_service_app
    from slam_service.service.server import ServerError, serve
    from slam_service.service.session_errors import CapacityError

    settings = serve_settings(args)
    manager = session_manager_factory(settings)
    app = build_service_app(
        settings,
        routers=SERVICE_ROUTERS,
        hooks_factory=manager,
        status_for={CapacityError: 503},
    )
    mount_viewer(app)
    try:
        serve(
            settings,
            app,
            log_level=args.log_level,
            on_ready=lambda url: print(f"slam-service listening on {url}", flush=True),
        )
    except ServerError as e:
        raise CliError(str(e)) from None
    return EXIT_OK
