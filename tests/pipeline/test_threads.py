"""The pipeline's library thread pools: one thread inside the block, the previous settings after it."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest
from threadpoolctl import threadpool_info

from slam_service.pipeline.threads import single_threaded_libraries


def test_opencv_and_every_blas_run_on_one_thread_inside_and_come_back_after() -> None:
    np.ones((4, 4)) @ np.ones((4, 4))  # numpy's BLAS is loaded
    before_cv = cv2.getNumThreads()
    before = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    assert before, "no BLAS library found"
    with single_threaded_libraries():
        assert cv2.getNumThreads() == 1
        inside = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
        assert set(inside) == set(before) and set(inside.values()) == {1}
    assert cv2.getNumThreads() == before_cv
    assert {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == before


_FAULTS = """
import resource, sys
import numpy as np
if sys.argv[1] == "tune":
    from slam_service.pipeline.threads import tune_malloc
    assert tune_malloc()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):  # a frame's worth of image-sized temporaries, freed again
    blocks = [np.ones(n, np.float32) for n in (360_960, 720_000, 1_500_000, 1_082_880)]
    del blocks
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_malloc_reuses_freed_image_sized_blocks_instead_of_faulting_in_new_pages() -> None:
    def faults(mode: str) -> int:
        out = subprocess.run(
            [sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True
        )
        return int(out.stdout.strip())

    plain, tuned = faults("plain"), faults("tune")
    assert tuned < 0.1 * plain, (plain, tuned)
