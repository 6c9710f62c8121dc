"""The pipeline's library thread pools: one thread inside the block, the previous settings after it."""

from __future__ import annotations

import cv2
import numpy as np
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
