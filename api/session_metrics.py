"""``/metrics``: per-session pipeline gauges (frames processed and tracked, keyframes, tracking state,
backend update time, IMU initialised), labelled ``session``, from the session manager's latest
``engine.PipelineGauges`` of each live session (the workers send them after each frame; a scrape makes no
engine call)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Final, Literal, get_args

from api.app import MetricFamily, Sample
from slam_service.service.engine import EstimateState, PipelineGauges

GaugeSource = Callable[[], Iterable[PipelineGauges]]

_STATES: Final = get_args(EstimateState)


def gauge_source(hooks: object) -> GaugeSource | None:
    """The hooks' ``pipeline_gauges`` (``SessionManager``'s), or None when they keep none."""
    source = getattr(hooks, "pipeline_gauges", None)
    return source if callable(source) else None


def session_families(gauges: Iterable[PipelineGauges]) -> list[MetricFamily]:
    """The metric families of the live sessions' pipelines (one sample per session and family)."""
    rows = sorted(gauges, key=lambda g: g.session_id)

    def family(
        name: str, kind: Literal["counter", "gauge"], help: str, values: list[tuple[dict[str, str], float]]
    ) -> MetricFamily:
        return MetricFamily(name, kind, help, [Sample(name, labels, v) for labels, v in values])

    def each(value: Callable[[PipelineGauges], float]) -> list[tuple[dict[str, str], float]]:
        return [({"session": g.session_id}, value(g)) for g in rows]

    return [
        family(
            "slam_session_frames_processed",
            "gauge",
            "Frames the live session's pipeline processed (tracked, lost or failed)",
            each(lambda g: g.frames_processed),
        ),
        family(
            "slam_session_frames_tracked",
            "gauge",
            "Frames with a pose in the live session's trajectory",
            each(lambda g: g.frames_tracked),
        ),
        family(
            "slam_session_keyframes", "gauge", "Keyframes of the live session", each(lambda g: g.keyframes)
        ),
        family(
            "slam_session_tracking_state",
            "gauge",
            "The live session's tracking state after its latest frame: 1 for the current state, 0 otherwise",
            [({"session": g.session_id, "state": s}, float(g.state == s)) for g in rows for s in _STATES],
        ),
        family(
            "slam_session_backend_update_seconds_last",
            "gauge",
            "Duration of the live session's latest backend update (the keyframes of one frame) [s]",
            [
                ({"session": g.session_id}, g.backend_seconds_last)
                for g in rows
                if g.backend_seconds_last is not None
            ],
        ),
        family(
            "slam_session_backend_updates_total",
            "counter",
            "Backend updates of the live session (frames that made keyframes)",
            each(lambda g: g.backend_updates),
        ),
        family(
            "slam_session_backend_update_seconds_total",
            "counter",
            "Time the live session's backend updates took [s] (with _updates_total: the mean)",
            each(lambda g: g.backend_seconds_total),
        ),
        family(
            "slam_session_imu_initialised",
            "gauge",
            "Whether the live session's visual-inertial initialisation succeeded (1) or not yet (0); only "
            "sessions that fuse the IMU",
            [
                ({"session": g.session_id}, float(g.imu_initialised))
                for g in rows
                if g.imu_initialised is not None
            ],
        ),
    ]
