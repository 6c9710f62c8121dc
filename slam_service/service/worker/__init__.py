"""Worker processes: one per live session, so that the API process never runs a pipeline (DESIGN.md,
"Process model").

- :mod:`.process_engine`: the API side, ``LocalProcessEngine`` (a ``SessionEngine`` over a pipe to its
  worker) and ``SparePool`` (workers spawned ahead);
- :mod:`.main`: the worker process's entry point, ``worker_main``;
- :mod:`.child_session`: the session inside the worker (pipeline, frame queue, published state);
- :mod:`.sample_feed`: the session's stored samples, fed in time order with its frames;
- :mod:`.priority`: how a worker lowers its CPU priority below the API's.
"""

from slam_service.service.worker.child_session import keyframe_map_of, library_versions
from slam_service.service.worker.main import worker_main
from slam_service.service.worker.priority import (
    AUTOGROUP_ATTEMPTS,
    AUTOGROUP_RETRY_S,
    DEFAULT_WORKER_BACKGROUND,
    DEFAULT_WORKER_NICE,
    MAX_NICE,
    lower_priority,
    set_autogroup_niceness,
)
from slam_service.service.worker.process_engine import (
    DEFAULT_IMU_WAIT_S,
    LOG_NAME,
    LocalProcessEngine,
    SparePool,
)

__all__ = [
    "AUTOGROUP_ATTEMPTS",
    "AUTOGROUP_RETRY_S",
    "DEFAULT_IMU_WAIT_S",
    "DEFAULT_WORKER_BACKGROUND",
    "DEFAULT_WORKER_NICE",
    "LOG_NAME",
    "MAX_NICE",
    "LocalProcessEngine",
    "SparePool",
    "keyframe_map_of",
    "library_versions",
    "lower_priority",
    "set_autogroup_niceness",
    "worker_main",
]
