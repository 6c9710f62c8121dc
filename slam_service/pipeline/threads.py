"""Process settings for the pipeline's hot loop (DESIGN.md, process model): the libraries' thread pools
and the C allocator.

The pipeline parallelises across frames (``run.py`` observes the next frame in a second thread or process
while this one is tracked) and the service across sessions (one worker process each). OpenCV's and
OpenBLAS's own pools on top of that only oversubscribe the cores: each library starts a thread per core
in every process, and their spin-waiting takes CPU from the tracking thread.

Each frame allocates image-sized temporaries (a 752x480 float32 image is 1.4 MB). glibc serves blocks above
its mmap threshold with fresh pages from the kernel and returns them on free, so every frame pays for
thousands of page faults. With the threshold and the trim threshold raised (``tune_malloc``) the freed
blocks are reused instead.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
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


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD = 256 << 20  # blocks up to 256 MB come from the heap and are reused
_TRIM_THRESHOLD = 512 << 20  # the heap keeps up to 512 MB of freed memory instead of returning it


def tune_malloc() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (module docstring); True when applied.
    Process-wide and kept: call it once where a process starts running the pipeline. A no-op (False) off
    glibc."""
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
    )
