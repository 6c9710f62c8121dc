"""Thread pools of the libraries the pipeline calls (DESIGN.md, process model).

The pipeline parallelises across frames (``run.py`` observes the next frame in a second thread while this
one is tracked) and the service across sessions (one worker process each). OpenCV's and OpenBLAS's own
pools on top of that only oversubscribe the cores: on this 2-core machine each library starts two
threads per process, and their spin-waiting took CPU from the tracking thread (EuRoC stereo, 400 frames,
alternating runs: 8.1 -> 9.3 and 10.9 -> 14.3 frames/s with single-threaded libraries).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import cv2
from threadpoolctl import threadpool_limits


@contextmanager
def single_threaded_libraries() -> Iterator[None]:
    """Run the block with OpenCV and every BLAS (numpy's and OpenCV's OpenBLAS) on one thread; the
    previous settings come back afterwards."""
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        cv2.setNumThreads(previous)
