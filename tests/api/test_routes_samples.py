"""POST /v1/sessions/{id}/imu|odometry|gps with TestClient: JSON batches and EuRoC CSV (read back from the
store and compared with numpy.loadtxt of the same CSV and with exact Decimal nanoseconds), idempotent
re-sends, monotonic timestamps across batches (409), and every 4xx path naming the sample and field."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from api.problems import PROBLEM_JSON
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.service.session_setup import unused_samples_reason

FAST = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
SETUP = {
    "sensor": "mono",
    "cameras": [
        {
            "model": "pinhole",
            "width": 64,
            "height": 48,
            "intrinsics": {"fu": 50.0, "fv": 50.0, "cu": 31.5, "cv": 23.5},
        }
    ],
}
CSV_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
)


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(build_service_app(Settings(data_dir=tmp_path / "data"))) as c:
        yield c


def service(c: TestClient) -> ServiceState:
    state: ServiceState = c.app.state.service  # type: ignore[attr-defined]
    return state


def new_session(c: TestClient) -> str:
    r = c.post("/v1/sessions", json=SETUP)
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    body: dict[str, Any] = r.json()
    assert body["status"] == status and body["detail"]
    return body


def imu(
    t: float,
    g: tuple[float, float, float] = (0.01, -0.02, 0.03),
    a: tuple[float, float, float] = (0.1, 0.2, 9.81),
) -> dict[str, Any]:
    return {"t": t, "gyro": list(g), "accel": list(a)}


def ns(t: float) -> int:
    return int(Decimal(repr(t)) * 10**9)


# ---------------------------------------------------------------------------------- happy paths
def test_json_batches_of_every_stream_are_stored_exactly(client: TestClient) -> None:
    sid = new_session(client)
    rng = np.random.default_rng(3)
    t = np.round(1403636579.0 + np.cumsum(rng.uniform(0.004, 0.006, 50)), 6)
    batches = {
        "imu": [imu(float(ti), tuple(rng.normal(0, 0.5, 3)), tuple(rng.normal(0, 5, 3))) for ti in t],
        "odometry": [
            {"t": float(ti), "v": float(rng.uniform(-2, 2)), "omega": float(rng.uniform(-1, 1))} for ti in t
        ],
        "gps": [
            {"t": float(ti), "p_w": list(rng.normal(0, 100, 3)), "sigma": float(rng.uniform(0.1, 5))}
            for ti in t
        ],
    }
    expected = {
        "imu": lambda s: [*s["gyro"], *s["accel"]],
        "odometry": lambda s: [s["v"], s["omega"]],
        "gps": lambda s: [*s["p_w"], s["sigma"]],
    }
    for stream, batch in batches.items():
        r = client.post(f"/v1/sessions/{sid}/{stream}", json=batch)
        assert r.status_code == 202, r.text
        ack = r.json()
        assert ack == {
            "session_id": sid,
            "stream": stream,
            "appended": 50,
            "duplicates": 0,
            "t_first": batch[0]["t"],
            "t_last": batch[-1]["t"],
            "used": False,  # a mono session: no stream changes its trajectory
            "note": unused_samples_reason("mono", stream),  # type: ignore[arg-type]
            "warnings": [],  # gaps are said only for an IMU the session fuses
        }
        stored = service(client).store.read_samples(sid, stream)  # type: ignore[arg-type]
        assert stored.t_ns.tolist() == [ns(s["t"]) for s in batch]
        np.testing.assert_array_equal(stored.values, np.array([expected[stream](s) for s in batch]))
    metrics = client.get("/metrics").text
    for stream in batches:
        assert f'slam_samples_appended_total{{stream="{stream}"}} 50' in metrics


def test_the_csv_operation_takes_csv_only(client: TestClient) -> None:
    sid = new_session(client)
    text = CSV_HEADER + "1403636579758555392,0.1,0.2,0.3,0,0,9.8\n"
    r = client.post(
        f"/v1/sessions/{sid}/imu/csv", content=text.encode(), headers={"content-type": "text/csv"}
    )
    assert r.status_code == 202 and r.json()["appended"] == 1, r.text
    assert service(client).store.read_samples(sid, "imu").t_ns.tolist() == [1403636579758555392]
    body = [{"t": 1403636580.0, "gyro": [0.0, 0.0, 0.0], "accel": [0.0, 0.0, 9.8]}]
    r = client.post(f"/v1/sessions/{sid}/imu/csv", json=body)
    assert r.status_code == 415 and "text/csv" in r.json()["detail"]
    bad = client.post(f"/v1/sessions/{sid}/imu/csv", content=b"1,2,3\n", headers={"content-type": "text/csv"})
    assert bad.status_code == 422 and bad.json()["errors"][0]["loc"] == ["body", "line 1"]


def test_euroc_csv_imu_is_stored_as_numpy_reads_it(client: TestClient) -> None:
    sid = new_session(client)
    rng = np.random.default_rng(11)
    t0 = 1403636579758555392
    rows = [
        f"{t0 + 5_000_000 * i}," + ",".join(repr(float(x)) for x in (*g, *a))
        for i, (g, a) in enumerate(zip(rng.normal(0, 0.3, (40, 3)), rng.normal(0, 4, (40, 3)), strict=True))
    ]
    text = CSV_HEADER + "\n".join(rows) + "\n\n"
    r = client.post(
        f"/v1/sessions/{sid}/imu", content=text.encode(), headers={"content-type": "text/csv; charset=utf-8"}
    )
    assert r.status_code == 202, r.text
    assert r.json()["appended"] == 40
    oracle = np.loadtxt(io.StringIO(text), delimiter=",", comments="#", dtype=np.float64)
    stored = service(client).store.read_samples(sid, "imu")
    assert stored.t_ns.tolist() == [
        t0 + 5_000_000 * i for i in range(40)
    ]  # exact nanoseconds (no float trip)
    np.testing.assert_array_equal(stored.values, oracle[:, 1:])


def test_a_resent_batch_is_counted_as_duplicates(client: TestClient) -> None:
    sid = new_session(client)
    batch = [imu(1.0), imu(1.005), imu(1.01)]
    assert client.post(f"/v1/sessions/{sid}/imu", json=batch).json()["appended"] == 3
    again = client.post(f"/v1/sessions/{sid}/imu", json=batch)
    assert again.status_code == 202 and (again.json()["appended"], again.json()["duplicates"]) == (0, 3)
    # A retried batch that goes on past what is stored: the old part is a no-op, the new part appended.
    longer = client.post(f"/v1/sessions/{sid}/imu", json=[*batch[1:], imu(1.015), imu(1.02)])
    assert (longer.json()["appended"], longer.json()["duplicates"]) == (2, 2)
    assert len(service(client).store.read_samples(sid, "imu").t_ns) == 5


@FAST
@given(cut=st.integers(1, 9), n=st.integers(2, 10))
def test_streams_are_monotonic_across_batches(client: TestClient, cut: int, n: int) -> None:
    """Splitting a strictly increasing stream into two batches stores it; the halves in reverse order
    do not (the later batch is older than what is stored)."""
    sid = new_session(client)
    samples = [{"t": 10.0 + 0.01 * i, "v": 0.5, "omega": 0.01 * i} for i in range(n + cut)]
    first, second = samples[:cut], samples[cut:]
    assert client.post(f"/v1/sessions/{sid}/odometry", json=first).status_code == 202
    assert client.post(f"/v1/sessions/{sid}/odometry", json=second).status_code == 202
    other = new_session(client)
    assert client.post(f"/v1/sessions/{other}/odometry", json=second).status_code == 202
    body = problem(client.post(f"/v1/sessions/{other}/odometry", json=first), 409)
    assert "sample 0" in body["detail"] and "not after the last stored sample" in body["detail"]
    stored = service(client).store.read_samples(other, "odometry")
    assert len(stored.t_ns) == len(second)  # the refused batch left nothing


def test_a_changed_resend_is_a_conflict(client: TestClient) -> None:
    sid = new_session(client)
    assert (
        client.post(
            f"/v1/sessions/{sid}/gps", json=[{"t": 1.0, "p_w": [1.0, 2.0, 3.0], "sigma": 1.0}]
        ).status_code
        == 202
    )
    body = problem(
        client.post(f"/v1/sessions/{sid}/gps", json=[{"t": 1.0, "p_w": [1.0, 2.0, 3.5], "sigma": 1.0}]), 409
    )
    assert "differs from the stored one" in body["detail"]


# ---------------------------------------------------------------------------------- error paths
@pytest.mark.parametrize(
    ("stream", "batch", "loc", "needle"),
    [
        (
            "imu",
            [imu(1.0), {"t": 1.1, "gyro": [0.0, "x", 0.0], "accel": [0.0, 0.0, 9.8]}],
            ["body", 1, "gyro", 1],
            "number",
        ),
        ("imu", [imu(1.0), imu(1.1, a=(0.0, 0.0, 500.0))], ["body", 1, "accel"], "limit of 160"),
        ("imu", [imu(1.0), imu(1.1, g=(40.0, 0.0, 0.0))], ["body", 1, "gyro"], "limit of 35"),
        ("imu", [imu(1.0), imu(0.9)], ["body"], "samples[1].t"),
        ("imu", [imu(1.0), imu(1.0)], ["body"], "samples[1].t"),
        (
            "imu",
            [{"t": 1.0, "gyro": [0.0, 0.0], "accel": [0.0, 0.0, 9.8]}],
            ["body", 0, "gyro"],
            "at least 3",
        ),
        (
            "imu",
            [{"t": -1.0, "gyro": [0.0, 0.0, 0.0], "accel": [0.0, 0.0, 9.8]}],
            ["body", 0, "t"],
            "greater than",
        ),
        (
            "imu",
            [{"t": "1.0", "gyro": [0.0, 0.0, 0.0], "accel": [0.0, 0.0, 9.8]}],
            ["body", 0, "t"],
            "number",
        ),
        ("imu", [{**imu(1.0), "mag": [0, 0, 0]}], ["body", 0, "mag"], "Extra inputs"),
        ("imu", [], ["body"], "at least 1"),
        ("imu", {"t": 1.0}, ["body"], "array"),
        ("odometry", [{"t": 1.0, "v": 200.0, "omega": 0.0}], ["body", 0, "v"], "less than 100"),
        ("odometry", [{"t": 1.0, "v": 1.0}], ["body", 0, "omega"], "Field required"),
        ("gps", [{"t": 1.0, "p_w": [0.0, 0.0, 0.0], "sigma": 0.0}], ["body", 0, "sigma"], "greater than 0"),
        ("gps", [{"t": 1.0, "p_w": [2e7, 0.0, 0.0], "sigma": 1.0}], ["body", 0, "p_w"], "limit"),
    ],
)
def test_an_invalid_json_batch_is_a_422_naming_index_and_field(
    client: TestClient, stream: str, batch: Any, loc: list[Any], needle: str
) -> None:
    sid = new_session(client)
    body = problem(client.post(f"/v1/sessions/{sid}/{stream}", json=batch), 422)
    assert any(e["loc"] == loc and needle in e["msg"] for e in body["errors"]), body
    assert len(service(client).store.read_samples(sid, stream).t_ns) == 0  # type: ignore[arg-type]


@pytest.mark.parametrize("text", ["[1, 2", '[{"t": NaN, "gyro": [0,0,0], "accel": [0,0,9]}]', "[Infinity]"])
def test_malformed_or_non_finite_json_is_a_422(client: TestClient, text: str) -> None:
    sid = new_session(client)
    problem(
        client.post(
            f"/v1/sessions/{sid}/imu", content=text.encode(), headers={"content-type": "application/json"}
        ),
        422,
    )


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("1000,0,0,0,0,0,9.8\n2000,0,0,0,0,9.8\n", "line 2: expected 7"),
        ("1000,0,0,0,0,0,9.8\n-5,0,0,0,0,0,9.8\n", "line 2: timestamp '-5'"),
        ("1000,0,0,0,0,0,9.8\n2000,0,nan,0,0,0,9.8\n", "line 2: values must be finite"),
        ("1000,0,0,0,0,0,9.8\n2000,0,zero,0,0,0,9.8\n", "line 2: a gyro / accel value is not a number"),
        ("1000,0,0,0,0,0,9.8\n1000,0,0,0,0,0,9.8\n", "line 2: timestamp 1000 ns is not after"),
        ("1000,0,0,0,0,0,999\n", "line 1: |accel|"),
        ("# only a header\n", "no samples"),
    ],
)
def test_an_invalid_csv_is_a_422_naming_the_line(client: TestClient, text: str, needle: str) -> None:
    sid = new_session(client)
    r = client.post(f"/v1/sessions/{sid}/imu", content=text.encode(), headers={"content-type": "text/csv"})
    body = problem(r, 422)
    assert needle in body["detail"], body
    assert len(service(client).store.read_samples(sid, "imu").t_ns) == 0


def test_a_csv_that_is_not_utf8_is_a_422(client: TestClient) -> None:
    sid = new_session(client)
    body = problem(
        client.post(
            f"/v1/sessions/{sid}/imu", content=b"1000,\xff\xfe", headers={"content-type": "text/csv"}
        ),
        422,
    )
    assert "UTF-8" in body["detail"]


@pytest.mark.parametrize(
    ("stream", "content_type"),
    [
        ("odometry", "text/csv"),
        ("gps", "text/csv"),
        ("imu", "text/plain"),
        ("imu", None),
        ("imu", "multipart/form-data"),
    ],
)
def test_other_media_types_are_a_415(client: TestClient, stream: str, content_type: str | None) -> None:
    sid = new_session(client)
    headers = {} if content_type is None else {"content-type": content_type}
    body = problem(
        client.post(f"/v1/sessions/{sid}/{stream}", content=b"1000,0,0,0,0,0,9.8\n", headers=headers), 415
    )
    accepted = "application/json, text/csv" if stream == "imu" else "application/json"
    assert body["detail"].endswith(f"send one of {accepted}")


def test_a_json_suffix_media_type_is_json(client: TestClient) -> None:
    sid = new_session(client)
    r = client.post(
        f"/v1/sessions/{sid}/imu",
        content=json.dumps([imu(1.0)]).encode(),
        headers={"content-type": "application/vnd.slam+json"},
    )
    assert r.status_code == 202, r.text


@pytest.mark.parametrize("stream", ["imu", "odometry", "gps"])
def test_an_unknown_session_is_a_404(client: TestClient, stream: str) -> None:
    problem(client.post(f"/v1/sessions/nosuch/{stream}", json=[imu(1.0)]), 404)


def test_a_closed_session_takes_no_samples(client: TestClient) -> None:
    sid = new_session(client)
    service(client).store.set_session_state(sid, "closed", owner=None)
    body = problem(client.post(f"/v1/sessions/{sid}/imu", json=[imu(1.0)]), 409)
    assert "closed" in body["detail"]
