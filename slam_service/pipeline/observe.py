"""Observing frames ahead of the tracker: in a thread, or in a second process (DESIGN.md, process model).

The sensor's observer (``frontend/observer.py``: decode, rectify, detect, stereo / depth) is a pure
function of the frame, so it can run ahead of tracking without changing any result: the observations
arrive in stream order and are the same, bit for bit, whichever way they were made (tested). Timed
samples in the stream pass through in their place.

A thread overlaps only where both sides release the GIL; the tracker and the backend are Python around
gtsam, pycolmap and numpy calls and hold it much of the time. A second process does not share the GIL:
it receives each frame's encoded bytes (I/O stays here, so archives work unchanged) and sends back the
observation (features, depths) and its stage timings. It is a plain subprocess
(``observer_main.py``, pickles over its stdin / stdout), not multiprocessing: it starts from any caller
(no ``__main__`` idiom needed) and from the service's daemonic worker processes. Starting it costs a second
interpreter's imports, so ``auto`` uses it for runs of ``PROCESS_MIN_FRAMES`` frames or more on a machine with
two cores or more.
"""

from __future__ import annotations

import collections
import contextlib
import os
import pickle
import queue
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, InvalidStateError, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Literal

from slam_service.config import PipelineConfig
from slam_service.frontend.observer import Observer
from slam_service.frontend.tracker import FrameObservation
from slam_service.messages import Frame, ImageRef, TimedSample
from slam_service.pipeline.slam import SensorSetup, SlamPipeline, make_observer, observe_frame
from slam_service.pipeline.threads import single_threaded_libraries, tune_malloc

ObserveMode = Literal["auto", "thread", "process"]


class ObserverError(RuntimeError):
    """The observer process died (the message gives its exit status)."""


PROCESS_MIN_FRAMES = 200
# frames in flight in the observer process: enough to keep it busy through a keyframe's backend update
# (several frames' observing), few enough to bound the memory the frames in flight hold
_AHEAD = 16
_PIPE_BYTES = 4 << 20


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

_observer: Observer | None = None
_limits: object | None = None


def _start_observer(setup: SensorSetup, config: PipelineConfig) -> None:
    """In the observer process: the sensor's observer and the library settings."""
    global _observer, _limits
    tune_malloc()
    limits = single_threaded_libraries()
    limits.__enter__()  # for the life of the process
    _limits = limits
    _observer = make_observer(setup, config)


def observe_encoded(encoded: _EncodedFrame) -> tuple[FrameObservation, dict[str, list[float]]]:
    """In the observer process: one frame's observation and its stage timings."""
    assert _observer is not None
    _observer.stage_ms.clear()
    obs = observe_frame(_observer, encoded.frame())
    return obs, {k: list(v) for k, v in _observer.stage_ms.items()}


def _widen(fd: int) -> None:
    """Give a pipe room for a whole frame or reply (Linux: F_SETPIPE_SZ, up to pipe-max-size, 1 MB by
    default). With the default 64 kB, a reply is read in many small reads, and each waits for the GIL
    while the tracker holds it: the observer then blocks on writing and the two processes take turns."""
    try:
        import fcntl  # POSIX; F_SETPIPE_SZ is Linux's
    except ImportError:
        return
    if not hasattr(fcntl, "F_SETPIPE_SZ"):
        return
    for size in (_PIPE_BYTES, 1 << 20, 1 << 18):
        try:
            fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size)
            return
        except OSError:  # above /proc/sys/fs/pipe-max-size for an unprivileged process
            continue


def _settle(fut: Future[Any], outcome: object) -> None:
    """Complete a future once, with an exception or a result (the sender and the reader may race)."""
    with contextlib.suppress(InvalidStateError):
        if isinstance(outcome, BaseException):
            fut.set_exception(outcome)
        else:
            fut.set_result(outcome)


class ObserverProcess:
    """A second process that observes frames for ``pipeline`` (module docstring): ``submit`` a frame, get
    a Future of its observation; the futures complete in submission order. A frame's error (a corrupt
    image) is that future's exception; a dead process fails every pending future with ObserverError."""

    def __init__(self, setup: SensorSetup, config: PipelineConfig) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "slam_service.pipeline.observer_main"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._stdin, self._stdout = self._proc.stdin, self._proc.stdout
        for pipe in (self._stdin, self._stdout):
            _widen(pipe.fileno())
        self._pending: queue.Queue[Future[tuple[FrameObservation, dict[str, list[float]]]] | None] = (
            queue.Queue()
        )
        self._lock = threading.Lock()  # submit() may be called from several threads
        # A frame's bytes do not fit the pipe's buffer: a writer thread blocks on the pipe until the
        # process reads them, so that submit() never waits for the observer.
        self._outbox: queue.Queue[tuple[Future[Any] | None, object]] = queue.Queue()
        self._writer = threading.Thread(target=self._write, name="observer-frames", daemon=True)
        self._reader = threading.Thread(target=self._read, name="observer-replies", daemon=True)
        self._outbox.put((None, (setup, config)))
        self._writer.start()
        self._reader.start()

    def _send(self, message: object) -> None:
        pickle.dump(message, self._stdin, protocol=pickle.HIGHEST_PROTOCOL)
        self._stdin.flush()

    def _write(self) -> None:
        closed = False
        while True:
            fut, message = self._outbox.get()
            if closed:
                if fut is not None:
                    _settle(fut, ObserverError(f"the observer process is gone (exit {self._proc.wait()})"))
                if message is None:
                    return
                continue
            try:
                self._send(message)
            except OSError as e:  # BrokenPipeError: the process is gone
                closed = True
                if fut is not None:
                    _settle(
                        fut, ObserverError(f"the observer process is gone (exit {self._proc.wait()}): {e}")
                    )
            if message is None:
                with contextlib.suppress(OSError):
                    self._stdin.close()
                return

    def submit(self, frame: Frame) -> Future[tuple[FrameObservation, dict[str, list[float]]]]:
        """Queue a frame (its images are read here); its reply completes the returned future."""
        fut: Future[tuple[FrameObservation, dict[str, list[float]]]] = Future()
        encoded = _EncodedFrame.of(frame)
        with self._lock:  # the reader expects the replies in the order of the outbox
            self._pending.put(fut)
            self._outbox.put((fut, encoded))
        return fut

    def _read(self) -> None:
        while True:
            fut = self._pending.get()
            if fut is None:
                return
            if fut.done():  # failed on sending
                continue
            try:
                obs, extra = pickle.load(self._stdout)
            except (EOFError, OSError, pickle.UnpicklingError) as e:
                err = ObserverError(f"the observer process ended (exit {self._proc.wait()}): {e}")
                failed: list[Future[Any] | None] = [fut]
                while True:  # everything still pending fails the same way
                    try:
                        failed.append(self._pending.get_nowait())
                    except queue.Empty:
                        break
                for f in failed:
                    if f is not None:
                        _settle(f, err)
                return
            _settle(fut, extra if obs is None else (obs, extra))

    def close(self) -> None:
        """Stop the process (after the frames already sent) and wait for it."""
        with self._lock:
            self._outbox.put((None, None))  # after the frames already queued
        self._writer.join(timeout=60)
        self._pending.put(None)
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._reader.join(timeout=5)

    def __enter__(self) -> ObserverProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- in order ---------------------------------------------------------------------------------------------


def choose_mode(mode: ObserveMode, frames: int) -> Literal["thread", "process"]:
    """``auto``: a process for long runs on two cores or more, else a thread (module docstring)."""
    if mode != "auto":
        return mode
    return "process" if frames >= PROCESS_MIN_FRAMES and (os.cpu_count() or 1) >= 2 else "thread"


def observed(
    pipeline: SlamPipeline, stream: Sequence[Frame | TimedSample], mode: ObserveMode = "auto"
) -> Iterator[FrameObservation | TimedSample]:
    """The stream with each frame replaced by its observation, in stream order, the frames observed ahead
    of the caller (module docstring); samples pass through. In a process, the stage timings are added to
    ``pipeline.stats`` as if observed here. An error of a frame (a corrupt image, say) is raised when
    that frame's turn comes."""
    frames = sum(isinstance(x, Frame) for x in stream)
    if choose_mode(mode, frames) == "thread":
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="observe") as threads:
            # the next frame is observed while the caller works on this one
            yield from _in_order(stream, lambda f: threads.submit(pipeline.observe, f).result, ahead=1)
        return
    with ObserverProcess(pipeline.setup, pipeline.config) as observer:

        def submit(frame: Frame) -> Callable[[], FrameObservation]:
            fut = observer.submit(frame)

            def result() -> FrameObservation:
                obs, timings = fut.result()
                for stage, values in timings.items():
                    pipeline.stats.stage_ms[stage].extend(values)
                return obs

            return result

        yield from _in_order(stream, submit, ahead=_AHEAD)


def _in_order(
    stream: Sequence[Frame | TimedSample],
    submit: Callable[[Frame], Callable[[], FrameObservation]],
    ahead: int,
) -> Iterator[FrameObservation | TimedSample]:
    """The stream in order, each frame replaced by its observation: ``submit`` starts observing a frame
    and returns the callable that waits for it; while a frame is waited for, the next ``ahead`` frames
    are under way."""
    it = iter(stream)
    # in stream order: a frame's waiter, or a sample as it came
    waiting: collections.deque[tuple[Callable[[], FrameObservation] | None, TimedSample | None]] = (
        collections.deque()
    )
    in_flight = 0

    def fill() -> None:
        nonlocal in_flight
        while in_flight < ahead:
            item = next(it, None)
            if item is None:
                return
            if isinstance(item, Frame):
                waiting.append((submit(item), None))
                in_flight += 1
            else:
                waiting.append((None, item))

    fill()
    while waiting:
        wait, sample = waiting.popleft()
        if wait is None:
            assert sample is not None
            yield sample
            continue
        in_flight -= 1
        fill()  # the next frames are under way while this one is waited for and used
        yield wait()
