"""Shared fixtures. Tests that need ../shared/data skip when it is absent, unless
SLAM_REQUIRE_SHARED_DATA=1 (CI), when they fail instead (DESIGN.md, "Tests and benchmarks")."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("SLAM_SHARED_DATA", REPO.parent / "shared" / "data"))


def _require() -> bool:
    return os.environ.get("SLAM_REQUIRE_SHARED_DATA", "") == "1"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; skips (or fails under SLAM_REQUIRE_SHARED_DATA=1) when absent."""
    if not SHARED_DATA.is_dir():
        if _require():
            pytest.fail(f"SLAM_REQUIRE_SHARED_DATA=1 but {SHARED_DATA} does not exist")
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


# Property tests are derandomised (hypothesis draws the same examples on every run), so that the suite
# is deterministic like the code (DESIGN.md); HYPOTHESIS_PROFILE=explore draws new examples.
from hypothesis import settings as _hypothesis_settings  # noqa: E402

_hypothesis_settings.register_profile("deterministic", derandomize=True, deadline=None)
_hypothesis_settings.register_profile("explore", derandomize=False, deadline=None)
_hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))
