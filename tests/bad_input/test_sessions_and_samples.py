"""Bad session setups and sample batches against a real uvicorn server on loopback: each case is a request
and what a client must get back (status, problem body naming the field, key, coefficient, line or limit),
never a 500. Oversized batches are refused while parsing: the parser's own count shows the body past the
limit is never parsed."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import httpx
import pytest

from api import json_body, routes_samples
from api.problems import PROBLEM_JSON
from api.routes_results import results_router
from api.schemas.common import MAX_BATCH_BYTES, MAX_BATCH_SAMPLES
from api.service_app import build_service_app
from api.settings import Settings
from slam_service.io import imu_csv
from slam_service.service.server import ThreadedServer

CAMERA: dict[str, Any] = {
    "model": "pinhole",
    "width": 640,
    "height": 480,
    "intrinsics": {"fu": 500.0, "fv": 500.0, "cu": 319.5, "cv": 239.5},
}
FISHEYE: dict[str, Any] = {
    "model": "fisheye",
    "width": 512,
    "height": 512,
    "intrinsics": {"fu": 190.0, "fv": 190.0, "cu": 255.5, "cv": 255.5},
    "distortion": {"model": "equidistant", "coefficients": [0.0035, 0.0007, -0.002, 0.0002]},
}
IMU_NOISE = {
    "gyro_noise_density": 1.7e-4,
    "gyro_random_walk": 1.9e-5,
    "accel_noise_density": 2e-3,
    "accel_random_walk": 3e-3,
    "rate_hz": 200.0,
}
IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
MONO = {"sensor": "mono", "cameras": [CAMERA]}
JSON = {"content-type": "application/json"}
CSV = {"content-type": "text/csv"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    app = build_service_app(
        Settings(data_dir=tmp_path_factory.mktemp("bad_input") / "data"), routers=[results_router]
    )
    with ThreadedServer(app) as s:
        yield s


@pytest.fixture
def http(server: ThreadedServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=120.0) as c:
        yield c


def session(http: httpx.Client, setup: dict[str, Any] = MONO) -> str:
    r = http.post("/v1/sessions", json=setup)
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def problem(r: httpx.Response, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    body: dict[str, Any] = r.json()
    assert body["status"] == status and body["detail"]
    return body


def with_camera(**changes: Any) -> dict[str, Any]:
    setup = copy.deepcopy(MONO)
    setup["cameras"][0].update(changes)
    return setup


def imu_rows(n: int) -> list[dict[str, Any]]:
    return [{"t": 1.0 + i * 0.005, "gyro": [0.0, 0.0, 0.0], "accel": [0.0, 0.0, 9.81]} for i in range(n)]


# ------------------------------------------------------------------------------ session setups
@dataclass(frozen=True)
class SetupCase:
    name: str
    body: str  # the raw JSON text: some cases are not expressible as a dict (repeated keys)
    loc: list[str | int]
    needles: tuple[str, ...]
    status: int = 422


def _dumps(doc: dict[str, Any]) -> str:
    return json.dumps(doc)


def _config(config: dict[str, Any]) -> str:
    return _dumps({**MONO, "config": config})


SETUP_CASES = [
    # a bad config was a 500 at creation (validated only in the worker)
    SetupCase(
        "config: unknown detector",
        _config({"features": {"name": "surf"}}),
        ["body", "config", "features", "name"],
        ("'harris'",),
    ),
    SetupCase(
        "config: a typo'd key",
        _config({"tracking": {"ratoi": 0.8}}),
        ["body", "config", "tracking", "ratoi"],
        ("Extra inputs are not permitted",),
    ),
    SetupCase(
        "config: out of range",
        _config({"backend": {"pixel_sigma": -1}}),
        ["body", "config", "backend", "pixel_sigma"],
        ("greater than 0",),
    ),
    SetupCase(
        "config: a cross-field rule",
        _config({"backend": {"lag": 2.5}}),
        ["body", "config", "backend"],
        ("lag in keyframes must be an integer",),
    ),
    SetupCase(
        "config: not an object",
        _config({"features": 3}),
        ["body", "config", "features"],
        ("DetectorConfig",),
    ),
    # distortion the model cannot invert over the image was accepted
    SetupCase(
        "radtan k1 = 1e300",
        _dumps(with_camera(distortion={"model": "radtan", "coefficients": [1e300, 0.0, 0.0, 0.0]})),
        ["body", "cameras", 0],
        ("distortion.coefficients[0] (k1 = 1e+300)", "non-invertible over the image"),
    ),
    SetupCase(
        "radtan k3 = -1e300",
        _dumps(with_camera(distortion={"model": "radtan", "coefficients": [-0.28, 0.07, 0.0, 0.0, -1e300]})),
        ["body", "cameras", 0],
        ("distortion.coefficients[4] (k3 = -1e+300)",),
    ),
    SetupCase(
        "radtan folding over inside the image",  # k1 = -1: |x_d| peaks at 0.385, the corner is at 0.8
        _dumps(with_camera(distortion={"model": "radtan", "coefficients": [-1.0, 0.0, 0.0, 0.0]})),
        ["body", "cameras", 0],
        ("distortion.coefficients[0] (k1 = -1)", "pixel (-0.5, -0.5) has no undistorted ray"),
    ),
    SetupCase(
        "equidistant k1 = 1e300",
        _dumps(
            {
                "sensor": "mono",
                "cameras": [
                    {**FISHEYE, "distortion": {"model": "equidistant", "coefficients": [1e300, 0, 0, 0]}}
                ],
            }
        ),
        ["body", "cameras", 0],
        ("distortion.coefficients[0] (k1 = 1e+300)", "inscribed circle"),
    ),
    # a repeated key was silently the last one
    SetupCase(
        "repeated top-level key",
        '{"sensor": "stereo", "sensor": "mono", "cameras": [' + json.dumps(CAMERA) + "]}",
        ["body"],
        ("duplicate key 'sensor'",),
    ),
    SetupCase(
        "repeated nested key",
        _dumps(MONO).replace('"fu": 500.0', '"fu": 500.0, "fu": 5.0'),
        ["body"],
        ("duplicate key 'fu'", "keys: fu, fv, cu, cv"),
    ),
    # an integer Python's int() refuses (> 4300 digits) was a 400 "error parsing the body"
    SetupCase(
        "a 5,000-digit integer",
        _dumps(MONO).replace('"width": 640', '"width": ' + "6" * 5000),
        ["body"],
        ("a JSON integer of 5000 digits", "at most 4300 digits"),
    ),
]


@pytest.mark.parametrize("case", SETUP_CASES, ids=[c.name for c in SETUP_CASES])
def test_a_bad_setup_is_refused_naming_what_is_wrong(http: httpx.Client, case: SetupCase) -> None:
    before = len(http.get("/v1/sessions").json()["sessions"])
    body = problem(http.post("/v1/sessions", content=case.body, headers=JSON), case.status)
    assert case.loc in [e["loc"] for e in body["errors"]], body
    for needle in case.needles:
        assert needle in body["detail"], body
    assert len(http.get("/v1/sessions").json()["sessions"]) == before  # nothing was created


@pytest.mark.parametrize(
    "setup",
    [
        {**MONO, "config": {"features": {"name": "orb"}, "backend": {"lag": 5}}},
        with_camera(distortion={"model": "radtan", "coefficients": [-0.28, 0.07, 2e-4, 2e-5]}),
        {"sensor": "mono", "cameras": [FISHEYE]},  # its corners lie outside the lens's view: that is fine
    ],
    ids=["valid config", "EuRoC-like radtan", "TUM VI-like fisheye"],
)
def test_good_setups_still_create_sessions(http: httpx.Client, setup: dict[str, Any]) -> None:
    r = http.post("/v1/sessions", json=setup)
    assert r.status_code == 201, r.text
    assert r.json()["setup"]["config"] == setup.get("config")


# ------------------------------------------------------------------------------ sample batches
@dataclass(frozen=True)
class BatchCase:
    name: str
    path: str
    body: str | bytes
    headers: dict[str, str]
    status: int
    loc: list[str | int]
    needles: tuple[str, ...]
    setup: dict[str, Any] = field(default_factory=lambda: MONO)


_CSV_ROW = ",0,0,0,0,0,9.81\n"
BATCH_CASES = [
    # IMU CSV timestamps: a 5,000-digit stamp was a 500; full-width digits were stored
    BatchCase(
        "csv: 5,000-digit timestamp",
        "imu",
        "1" * 5000 + _CSV_ROW,
        CSV,
        422,
        ["body", "line 1"],
        ("1 to 20 ASCII digits", "got 5000 characters"),
    ),
    BatchCase(
        "csv: 21-digit timestamp",
        "imu/csv",
        "0" * 21 + _CSV_ROW,
        CSV,
        422,
        ["body", "line 1"],
        ("got 21 characters",),
    ),
    BatchCase(
        "csv: full-width digits",
        "imu",
        "#timestamp\n\uff11\uff12\uff13" + _CSV_ROW,
        CSV,
        422,
        ["body", "line 2"],
        ("timestamp '\uff11\uff12\uff13' is not a non-negative integer",),
    ),
    BatchCase(
        "csv: Arabic-Indic digits in a value",
        "imu/csv",
        "1,0,0,\u0661,0,0,9.81\n",
        CSV,
        422,
        ["body", "line 1"],
        ("is not a number",),
    ),
    # repeated keys in sample objects
    BatchCase(
        "imu: repeated key",
        "imu",
        '[{"t": 1.0, "gyro": [0, 0, 0], "accel": [0, 0, 9.8]}, {"t": 2.0, "t": 1.5, "gyro": [0, 0, 0], '
        '"accel": [0, 0, 9.8]}]',
        JSON,
        422,
        ["body", 1],
        ("duplicate key 't'",),
    ),
    BatchCase(
        "odometry: repeated key",
        "odometry",
        '[{"t": 1.0, "v": 1.0, "omega": 0.0, "v": 9.0}]',
        JSON,
        422,
        ["body", 0],
        ("duplicate key 'v'",),
    ),
    BatchCase(
        "gps: repeated key",
        "gps",
        '[{"t": 1.0, "p_w": [0, 0, 0], "sigma": 1.0, "sigma": 0.001}]',
        JSON,
        422,
        ["body", 0],
        ("duplicate key 'sigma'",),
    ),
    # a 5,000-digit JSON integer was a 500 (int()'s digit limit, raised inside the JSON decoder)
    BatchCase(
        "imu: 5,000-digit t",
        "imu",
        '[{"t": 1.0, "gyro": [0, 0, 0], "accel": [0, 0, 9.8]}, {"t": ' + "1" * 5000 + ', "gyro": [0, 0, 0], '
        '"accel": [0, 0, 9.8]}]',
        JSON,
        422,
        ["body", 1],
        ("a JSON integer of 5000 digits",),
    ),
    BatchCase("json: not an array", "gps", '{"t": 1.0}', JSON, 422, ["body"], ("JSON array",)),
    BatchCase(
        "json: broken after an element",
        "odometry",
        '[{"t": 1.0, "v": 1.0, "omega": 0.0} {"t": 2.0}]',
        JSON,
        422,
        ["body"],
        ("expected ',' or ']'",),
    ),
]


@pytest.mark.parametrize("case", BATCH_CASES, ids=[c.name for c in BATCH_CASES])
def test_a_bad_batch_is_refused_naming_what_is_wrong(http: httpx.Client, case: BatchCase) -> None:
    sid = session(http, case.setup)
    r = http.post(f"/v1/sessions/{sid}/{case.path}", content=case.body, headers=case.headers)
    body = problem(r, case.status)
    assert case.loc in [e["loc"] for e in body["errors"]], body
    for needle in case.needles:
        assert needle in body["detail"], body


# ----------------------------------------------------------------- oversized batches, while parsing
def _count_calls(monkeypatch: pytest.MonkeyPatch, module: Any, name: str) -> Callable[[], int]:
    calls = 0
    original = getattr(module, name)

    def counting(*args: Any) -> Any:
        nonlocal calls
        calls += 1
        return original(*args)

    monkeypatch.setattr(module, name, counting)
    return lambda: calls


def test_a_million_json_samples_are_refused_at_the_first_past_the_limit(
    http: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    """1e6 compact samples fit the byte limit; the parser stops at sample 100,001 (was: all 1e6 parsed
    into models, then 422)."""
    sid = session(http)
    parsed = _count_calls(monkeypatch, json_body, "decode_element")
    rows = [{"t": i / 1000, "gyro": [0, 0, 0], "accel": [0, 0, 9]} for i in range(1, 1_000_001)]
    body = json.dumps(rows, separators=(",", ":"))
    assert len(body) < MAX_BATCH_BYTES  # not refused by size: the count is what stops it
    r = http.post(f"/v1/sessions/{sid}/imu", content=body, headers=JSON)
    got = problem(r, 422)
    assert f"more than {MAX_BATCH_SAMPLES} imu samples in one batch" in got["detail"]
    assert got["errors"][0]["loc"] == ["body", MAX_BATCH_SAMPLES]
    assert parsed() == MAX_BATCH_SAMPLES  # the other 900,000 samples were never decoded


def test_a_million_csv_samples_are_refused_at_the_first_past_the_limit(
    http: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    sid = session(http)
    parsed = _count_calls(monkeypatch, imu_csv, "_sample")
    body = "".join(f"{i}{_CSV_ROW}" for i in range(1, 1_000_001))
    r = http.post(f"/v1/sessions/{sid}/imu/csv", content=body, headers=CSV)
    got = problem(r, 422)
    assert f"line {MAX_BATCH_SAMPLES + 1}: more than {MAX_BATCH_SAMPLES} samples" in got["detail"]
    assert parsed() == MAX_BATCH_SAMPLES


def test_a_body_over_the_byte_limit_is_413_before_it_is_parsed(
    http: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    sid = session(http)
    monkeypatch.setattr(routes_samples, "MAX_BATCH_BYTES", 4096)
    parsed = _count_calls(monkeypatch, json_body, "decode_element")
    body = json.dumps(imu_rows(100)).encode()
    assert len(body) > 4096
    r = http.post(f"/v1/sessions/{sid}/imu", content=body, headers=JSON)  # Content-Length
    assert problem(r, 413)["limit_bytes"] == 4096
    # a chunked body (no Content-Length) is cut off once it passes the limit
    r = http.post(f"/v1/sessions/{sid}/imu", content=iter([body[:3000], body[3000:]]), headers=JSON)
    assert "larger than the limit of 4096 bytes" in problem(r, 413)["detail"]
    assert parsed() == 0
    # within the limit the same route takes it
    r = http.post(f"/v1/sessions/{sid}/imu", content=json.dumps(imu_rows(10)), headers=JSON)
    assert r.status_code == 202, r.text


# ----------------------------------------------------------- samples the session does not use
@pytest.mark.parametrize(
    ("setup", "stream", "sample", "needle"),
    [
        (MONO, "imu", imu_rows(1)[0], "sensor 'mono' has no IMU in its setup"),
        (
            MONO,
            "odometry",
            {"t": 1.0, "v": 1.0, "omega": 0.1},
            "the session's setup does not fuse wheel odometry (aiding.odometry is false)",
        ),
        (
            MONO,
            "gps",
            {"t": 1.0, "p_w": [1.0, 2.0, 3.0], "sigma": 1.0},
            "the session's setup does not fuse GPS fixes (aiding.gps is false)",
        ),
    ],
    ids=["imu to mono", "odometry", "gps"],
)
def test_samples_a_session_does_not_use_are_acknowledged_as_unused(
    http: httpx.Client, setup: dict[str, Any], stream: str, sample: dict[str, Any], needle: str
) -> None:
    """They were stored with a plain 202: the acknowledgement now says they are stored, not used."""
    sid = session(http, setup)
    r = http.post(f"/v1/sessions/{sid}/{stream}", json=[sample])
    assert r.status_code == 202, r.text
    ack = r.json()
    assert ack["appended"] == 1 and ack["used"] is False
    assert needle in ack["note"]
    assert (
        "stored, not used" in ack["note"] or "stored and reach the keyframes, not the estimate" in ack["note"]
    )


STEREO_INERTIAL = {
    "sensor": "stereo-inertial",
    "cameras": [
        {**CAMERA, "T_b_c": IDENTITY},
        {**CAMERA, "T_b_c": [[1.0, 0.0, 0.0, 0.1], *IDENTITY[1:]]},
    ],
    "imu": IMU_NOISE,
}


@pytest.mark.parametrize(
    ("body", "headers", "status", "needle"),
    [
        (
            '[{"t": 2.0, "gyro": [0, 0, NaN], "accel": [0, 0, 9.8]}]',
            JSON,
            422,
            "body.0.gyro.2: Input should be a finite number",
        ),
        ("2000000000,0,0,nan,0,0,9.8\n", CSV, 422, "line 1: values must be finite"),
        (
            '[{"t": 0.5, "gyro": [0, 0, 0], "accel": [0, 0, 9.8]}]',
            JSON,
            409,
            "not after the last stored sample",
        ),
        ("1500000000,0,0,0,0,0,9.8\n1400000000,0,0,0,0,0,9.8\n", CSV, 422, "line 2: timestamp"),
        ('[{"t": 2.0, "gyro": [0, 0], "accel": [0, 0, 9.8]}]', JSON, 422, "gyro"),
        ("2000000000,0,0,0,0,9.8\n", CSV, 422, "line 1: expected 7"),
    ],
    ids=[
        "json NaN",
        "csv nan",
        "older than stored",
        "csv not increasing",
        "json 2 gyro values",
        "csv 6 columns",
    ],
)
def test_a_bad_batch_to_an_inertial_session_keeps_what_was_stored(
    http: httpx.Client, body: str, headers: dict[str, str], status: int, needle: str
) -> None:
    """A stereo-inertial session fuses its IMU: a bad batch after good ones is refused naming what is
    wrong, and the stored samples are exactly those before it (the batch is all-or-nothing)."""
    sid = session(http, STEREO_INERTIAL)
    good = "".join(
        f"{t},0.01,0.02,0.03,0.1,0.2,9.8\n" for t in range(1_000_000_000, 1_100_000_000, 5_000_000)
    )
    ack = http.post(f"/v1/sessions/{sid}/imu", content=good, headers=CSV)
    assert ack.status_code == 202 and ack.json()["used"] is True and ack.json()["note"] is None
    r = http.post(f"/v1/sessions/{sid}/imu", content=body, headers=headers)
    refused = problem(r, status)
    assert needle in json.dumps(refused), refused
    # what is stored: the good batch only, as a re-send of it proves (all 20 duplicates, none appended)
    again = http.post(f"/v1/sessions/{sid}/imu", content=good, headers=CSV).json()
    assert (again["appended"], again["duplicates"]) == (0, 20)
    later = "1200000000,0,0,0,0,0,9.8\n"
    assert http.post(f"/v1/sessions/{sid}/imu", content=later, headers=CSV).json()["appended"] == 1


# ------------------------------------------------------------------------- ground truth as JSON
def test_a_repeated_key_in_a_json_ground_truth_is_refused_and_nothing_is_stored(http: httpx.Client) -> None:
    """It was stored with the last value of the key (the first silently replaced)."""
    sid = session(http)
    pose = '{"t": 1.0, "position": [0, 0, 0], "quaternion": [1, 0, 0, 0]}'
    repeated = '{"t": 2.0, "t": 0.5, "position": [0, 0, 1], "quaternion": [1, 0, 0, 0]}'
    body = problem(
        http.put(
            f"/v1/sessions/{sid}/ground-truth", content=f'{{"poses": [{pose}, {repeated}]}}', headers=JSON
        ),
        422,
    )
    assert "duplicate key 't'" in body["detail"] and ["body"] in [e["loc"] for e in body["errors"]]
    # nothing was stored: the same poses without the repeated key are the session's first ground truth
    r = http.put(
        f"/v1/sessions/{sid}/ground-truth",
        content=f'{{"poses": [{pose}, {pose.replace("1.0", "2.0")}]}}',
        headers=JSON,
    )
    assert r.status_code == 201, r.text
    assert r.json()["poses"] == 2


def test_an_imu_gap_over_the_horizon_is_stored_and_said(http: httpx.Client) -> None:
    """A dropout is data: the batch is stored whole, and the answer names the gap, the samples around it and
    the horizon (the frames in it will be tracked without IMU); a gap within the horizon says nothing."""
    sid = session(http, STEREO_INERTIAL)
    rows = imu_rows(4) + [{**row, "t": row["t"] + 2.0} for row in imu_rows(3)]  # 1.985 s between [3] and [4]
    r = http.post(f"/v1/sessions/{sid}/imu", json=rows)
    assert r.status_code == 202, r.text
    ack = r.json()
    assert ack["appended"] == 7 and ack["used"] is True
    assert len(ack["warnings"]) == 1
    assert ack["warnings"][0].startswith(
        "IMU gap of 1.985 s between samples[3] (t = 1.015000000 s) and samples[4]"
    )
    assert "over the server's imu_wait_s of" in ack["warnings"][0]
    r = http.post(f"/v1/sessions/{sid}/imu", json=[{**row, "t": row["t"] + 10.0} for row in imu_rows(5)])
    assert r.status_code == 202 and r.json()["warnings"] == []
