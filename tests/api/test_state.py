"""api.state: the setup cache of the frame route (per session and caller, oldest out first) and the
state's lifecycle (closed: 503-type errors; open: the store and key ring; close twice is fine)."""

from __future__ import annotations

from pathlib import Path

import pytest

from api.schemas import SessionCreate
from api.settings import Settings
from api.state import ServiceNotReady, ServiceState, SetupCache

SETUP = SessionCreate.model_validate(
    {
        "sensor": "mono",
        "cameras": [
            {
                "model": "pinhole",
                "width": 8,
                "height": 6,
                "intrinsics": {"fu": 5.0, "fv": 5.0, "cu": 3.5, "cv": 2.5},
            }
        ],
    }
)


def test_the_setup_cache_is_per_caller_and_drops_the_oldest() -> None:
    cache = SetupCache(size=2)
    cache.put("a", None, "mono", SETUP)
    cache.put("a", "key1", "mono", SETUP)
    assert cache.get("a", None) == ("mono", SETUP) and cache.get("a", "key2") is None
    cache.put("b", None, "rgbd", SETUP)  # over the size: ("a", None) goes
    assert cache.get("a", None) is None and cache.get("a", "key1") == ("mono", SETUP)
    assert cache.get("b", None) == ("rgbd", SETUP)
    cache.drop("b", None)
    cache.drop("b", None)  # dropping what is not there is fine
    assert cache.get("b", None) is None


def test_the_state_is_closed_until_opened(tmp_path: Path) -> None:
    state = ServiceState(Settings(data_dir=tmp_path / "data"))
    with pytest.raises(ServiceNotReady):
        _ = state.store
    with pytest.raises(ServiceNotReady):
        _ = state.keyring
    report = state.open()
    try:
        assert report.missing == [] and state.store.schema_version() >= 1
        with pytest.raises(ServiceNotReady, match="already open"):
            state.open()
    finally:
        state.close()
    state.close()
    with pytest.raises(ServiceNotReady):
        _ = state.frames
