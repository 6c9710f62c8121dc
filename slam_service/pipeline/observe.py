"""Observing frames ahead of the tracker: in a thread, or in a second process (DESIGN.md, process model).

``SlamPipeline.observe`` (decode, rectify, detect, stereo / depth) is a pure function of the frame, so it
can run ahead of tracking without changing any result: the observations arrive in frame order and are
the same, bit for bit, whichever way they were made (tested).

A thread overlaps only where both sides release the GIL; the tracker and the backend are Python around
gtsam, pycolmap and numpy calls and hold it much of the time. A spawned process does not share the GIL:
it receives each frame's encoded bytes (I/O stays here, so archives work unchanged) and sends back the
observation (features, depths: ~100 kB) and its stage timings. Starting it costs about 1.5 s (imports),
so ``auto`` uses it for runs of ``PROCESS_MIN_FRAMES`` frames or more on a machine with two cores or more.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

from slam_service.config import PipelineConfig
from slam_service.frontend.tracker import FrameObservation
from slam_service.messages import Frame, ImageRef
from slam_service.pipeline.slam import SensorSetup, SlamPipeline
from slam_service.pipeline.threads import single_threaded_libraries, tune_malloc

ObserveMode = Literal["auto", "thread", "process"]
PROCESS_MIN_FRAMES = 200
# frames in flight in the observer process: enough to hide one slow frame, few enough to bound memory
_AHEAD = 3


@dataclass(frozen=True)
class _EncodedFrame:
    """A frame with its images already read: picklable, unlike an ImageRef's loader."""

    t_ns: int
    seq: int
    image: tuple[str, bytes]
    right: tuple[str, bytes] | None
    depth: tuple[str, bytes] | None

    @classmethod
    def of(cls, f: Frame) -> _EncodedFrame:
        def read(ref: ImageRef | None) -> tuple[str, bytes] | None:
            return None if ref is None else (ref.name, ref.load())

        image = read(f.image)
        assert image is not None
        return cls(f.t_ns, f.seq, image, read(f.right), read(f.depth))

    def frame(self) -> Frame:
        def ref(x: tuple[str, bytes] | None) -> ImageRef | None:
            if x is None:
                return None
            name, data = x
            return ImageRef(name, lambda: data)

        image = ref(self.image)
        assert image is not None
        return Frame(self.t_ns, self.seq, image, ref(self.right), ref(self.depth))


# --- the observer process --------------------------------------------------------------------------------

_observer: SlamPipeline | None = None
_limits: object | None = None


def _start_observer(setup: SensorSetup, config: PipelineConfig) -> None:
    global _observer, _limits
    tune_malloc()
    _limits = single_threaded_libraries()
    _limits.__enter__()  # for the life of the process
    _observer = SlamPipeline(setup, config)


def _observe(encoded: _EncodedFrame) -> tuple[FrameObservation, dict[str, list[float]]]:
    assert _observer is not None
    _observer.stats.stage_ms.clear()
    obs = _observer.observe(encoded.frame())
    return obs, {k: list(v) for k, v in _observer.stats.stage_ms.items()}


# --- in order ---------------------------------------------------------------------------------------------


def choose_mode(mode: ObserveMode, frames: int) -> Literal["thread", "process"]:
    """``auto``: a process for long runs on two cores or more, else a thread (module docstring)."""
    if mode != "auto":
        return mode
    return "process" if frames >= PROCESS_MIN_FRAMES and (os.cpu_count() or 1) >= 2 else "thread"


def observed(
    pipeline: SlamPipeline, frames: Sequence[Frame], mode: ObserveMode = "auto", processes: int = 1
) -> Iterator[FrameObservation]:
    """The observations of ``frames`` in frame order, made ahead of the caller (module docstring). In a
    process, the stage timings are added to ``pipeline.stats`` as if observed here. An error of a frame
    (a corrupt image, say) is raised when that frame's turn comes. ``processes`` observer processes share
    the frames (in a process pool; the order of the results is the frames' order)."""
    if choose_mode(mode, len(frames)) == "thread":
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="observe") as threads:
            pending: Future[FrameObservation] | None = None
            for frame in frames:
                nxt = threads.submit(pipeline.observe, frame)
                if pending is not None:
                    yield pending.result()
                pending = nxt
            if pending is not None:
                yield pending.result()
        return
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=processes,
        mp_context=ctx,
        initializer=_start_observer,
        initargs=(pipeline.setup, pipeline.config),
    ) as pool:
        queue: list[Future[tuple[FrameObservation, dict[str, list[float]]]]] = []
        it = iter(frames)
        for frame in it:
            queue.append(pool.submit(_observe, _EncodedFrame.of(frame)))
            if len(queue) >= _AHEAD * processes:
                break
        while queue:
            obs, timings = queue.pop(0).result()
            following = next(it, None)
            if following is not None:
                queue.append(pool.submit(_observe, _EncodedFrame.of(following)))
            for stage, values in timings.items():
                pipeline.stats.stage_ms[stage].extend(values)
            yield obs
