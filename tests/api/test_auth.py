"""api.auth: the token bucket against an independent formulation of the same limit (the generic cell rate
algorithm of ITU-T I.371, exact in Fractions), and the X-API-Key dependency through the service app: open
mode, 401 with a challenge for missing / malformed / unknown / revoked keys, 429 with Retry-After per key
(a stepped clock, no sleeping); failed authentications limited per client address (its bucket, an IPv6
address's /64), a locked-out address refused before its key is looked at."""

from __future__ import annotations

import math
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st

from api.auth import (
    AUTH_FAILURE_BURST,
    AUTH_FAILURE_RATE_PER_S,
    OPEN_MODE_BUCKET,
    RateLimiter,
    RateLimitError,
    client_bucket,
)
from api.problems import PROBLEM_JSON, TYPE_BASE
from api.service_app import ServiceState, build_service_app
from api.settings import Settings

FAST = settings(max_examples=200, deadline=None)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Gcra:
    """GCRA(T = 1/rate, tau = (burst - 1)/rate): a request at t conforms iff t >= TAT - tau; then
    TAT = max(TAT, t) + T. A non-conforming request could conform at TAT - tau."""

    def __init__(self, rate: Fraction, burst: int) -> None:
        self.T = 1 / rate
        self.tau = (burst - 1) / rate
        self.tat: Fraction | None = None

    def request(self, t: Fraction) -> Fraction:
        tat = t if self.tat is None else self.tat
        if t < tat - self.tau:
            return tat - self.tau - t
        self.tat = max(tat, t) + self.T
        return Fraction(0)


# Rates and times are dyadic rationals, so the float bucket computes them exactly.
@FAST
@given(
    rate_exp=st.integers(-3, 3),
    burst=st.integers(1, 6),
    gaps=st.lists(st.integers(0, 64), min_size=1, max_size=60),
)
def test_token_bucket_equals_gcra(rate_exp: int, burst: int, gaps: list[int]) -> None:
    rate = Fraction(2) ** rate_exp
    clock = Clock()
    limiter = RateLimiter(float(rate), burst, clock=clock)
    oracle = Gcra(rate, burst)
    t = Fraction(1000)
    for gap in gaps:
        t += Fraction(gap, 16)
        clock.t = float(t)
        assert limiter.acquire("k") == float(oracle.request(t))


@FAST
@given(burst=st.integers(1, 50), rate=st.sampled_from([0.5, 1.0, 3.0, 100.0]), n=st.integers(1, 200))
def test_a_burst_at_one_instant_admits_exactly_burst(burst: int, rate: float, n: int) -> None:
    limiter = RateLimiter(rate, burst, clock=Clock())
    admitted = sum(limiter.acquire("k") == 0.0 for _ in range(n))
    assert admitted == min(n, burst)
    assert limiter.rejected == n - admitted


def test_buckets_are_per_key_and_refill_at_the_rate() -> None:
    clock = Clock()
    limiter = RateLimiter(2.0, 3, clock=clock)
    assert [limiter.acquire("a") for _ in range(3)] == [0.0, 0.0, 0.0]
    assert limiter.acquire("a") == pytest.approx(0.5)
    assert limiter.acquire("b") == 0.0  # another key has its own bucket
    clock.t += 0.5
    assert limiter.acquire("a") == 0.0
    clock.t += 100.0
    assert limiter.tokens("a") == 3.0  # capped at the burst


def test_full_buckets_are_forgotten_past_the_bucket_cap() -> None:
    clock = Clock()
    limiter = RateLimiter(1.0, 2, clock=clock, max_buckets=3)
    for k in "abc":
        limiter.acquire(k)
    clock.t += 10.0  # a, b, c are full again
    limiter.acquire("d")
    limiter.acquire("e")
    assert len(limiter._buckets) <= 3
    assert limiter.tokens("d") == limiter.tokens("e") == 1.0  # the live buckets were kept


def test_past_the_cap_the_least_recently_used_bucket_goes() -> None:
    clock = Clock()
    limiter = RateLimiter(1.0, 5, clock=clock, max_buckets=10)
    for i in range(11):  # none refills in between: every bucket is in use
        clock.t += 0.01
        limiter.acquire(f"k{i}")
    assert len(limiter._buckets) == 9
    assert "k0" not in limiter._buckets and "k1" not in limiter._buckets and "k10" in limiter._buckets


@pytest.mark.parametrize(
    ("args", "needle"),
    [((0.0, 1), "rate_per_s"), ((math.inf, 1), "rate_per_s"), ((1.0, 0), "burst"), ((1.0, True), "burst")],
)
def test_bad_limiter_parameters_are_refused(args: tuple[Any, Any], needle: str) -> None:
    with pytest.raises(RateLimitError, match=needle):
        RateLimiter(*args)


# ------------------------------------------------------------------------------ the dependency
@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def client(tmp_path: Path, clock: Clock) -> Iterator[TestClient]:
    settings = Settings(data_dir=tmp_path / "data", rate_limit_per_s=1.0, rate_limit_burst=3)
    with TestClient(build_service_app(settings, clock=clock)) as c:
        yield c


def service(c: TestClient) -> ServiceState:
    state: ServiceState = c.app.state.service  # type: ignore[attr-defined]
    return state


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    body: dict[str, Any] = r.json()
    assert body["status"] == status and body["detail"]
    return body


def test_open_mode_needs_no_key_and_ends_with_the_first_key(client: TestClient) -> None:
    assert client.get("/v1/sessions").status_code == 200
    assert client.get("/v1/sessions", headers={"X-API-Key": ""}).status_code == 200
    key = service(client).keyring.create("ci")
    body = problem(client.get("/v1/sessions"), 401)
    assert "X-API-Key" in body["detail"]
    assert client.get("/v1/sessions", headers={"X-API-Key": key.plaintext}).status_code == 200


@pytest.mark.parametrize(
    ("presented", "needle"),
    [
        (None, "requires an API key"),
        ("", "requires an API key"),
        ("not-a-key", "malformed API key"),
        ("sk_" + "x" * 200, "malformed API key"),
        ("sk_thisKeyWasNeverIssuedByTheServer0000000000", "unknown or revoked"),
    ],
)
def test_a_bad_key_is_a_401_with_a_challenge(client: TestClient, presented: str | None, needle: str) -> None:
    service(client).keyring.create("someone")
    headers = {} if presented is None else {"X-API-Key": presented}
    r = client.post("/v1/sessions", json={"sensor": "mono"}, headers=headers)  # auth before the body
    body = problem(r, 401)
    assert needle in body["detail"]
    assert r.headers["www-authenticate"] == 'ApiKey header="X-API-Key"'


def test_authentication_comes_before_the_media_type_and_runs_once(client: TestClient) -> None:
    key = service(client).keyring.create("someone")
    assert problem(client.post("/v1/sessions", content=b"x", headers={"content-type": "text/plain"}), 401)
    before = service(client).limiter.tokens(key.record.id)
    headers = {"X-API-Key": key.plaintext, "content-type": "text/plain"}
    problem(client.post("/v1/sessions", content=b"x", headers=headers), 415)
    assert service(client).limiter.tokens(key.record.id) == before - 1.0  # one token per request


def test_a_revoked_key_is_refused_at_once(client: TestClient) -> None:
    ring = service(client).keyring
    key = ring.create("temp")
    headers = {"X-API-Key": key.plaintext}
    assert client.get("/v1/sessions", headers=headers).status_code == 200
    ring.revoke(key.record.id)
    assert "unknown or revoked" in problem(client.get("/v1/sessions", headers=headers), 401)["detail"]


def test_health_endpoints_need_no_key(client: TestClient) -> None:
    service(client).keyring.create("someone")
    for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
        assert client.get(path).status_code == 200, path


def test_rate_limit_is_429_with_retry_after_per_key(client: TestClient, clock: Clock) -> None:
    ring = service(client).keyring
    a, b = ring.create("a"), ring.create("b")
    ha, hb = {"X-API-Key": a.plaintext}, {"X-API-Key": b.plaintext}
    assert [client.get("/v1/sessions", headers=ha).status_code for _ in range(3)] == [200, 200, 200]
    r = client.get("/v1/sessions", headers=ha)
    body = problem(r, 429)
    assert r.headers["retry-after"] == "1" and body["retry_after_s"] == 1
    assert body["type"] == TYPE_BASE + "rate-limited"
    assert a.record.id in body["detail"] and "1 requests/s" in body["detail"] and "burst 3" in body["detail"]
    assert client.get("/v1/sessions", headers=hb).status_code == 200  # b has its own bucket
    clock.t += 1.0
    assert client.get("/v1/sessions", headers=ha).status_code == 200
    assert client.get("/v1/sessions", headers=ha).status_code == 429
    assert "slam_rate_limited_total 2" in client.get("/metrics").text


def test_a_long_wait_rounds_retry_after_up(tmp_path: Path) -> None:
    clock = Clock()
    settings = Settings(data_dir=tmp_path / "data", rate_limit_per_s=0.3, rate_limit_burst=1)
    with TestClient(build_service_app(settings, clock=clock)) as c:
        assert c.get("/v1/sessions").status_code == 200
        clock.t += 0.1  # 0.03 tokens: the next one in (1 - 0.03) / 0.3 = 3.23 s
        r = c.get("/v1/sessions")
        assert problem(r, 429)["retry_after_s"] == 4 and r.headers["retry-after"] == "4"
        assert "open-mode requests" in r.json()["detail"]
        assert service(c).limiter.tokens(OPEN_MODE_BUCKET) == pytest.approx(0.03)


def test_a_bad_key_spends_no_token(client: TestClient) -> None:
    ring = service(client).keyring
    key = ring.create("a")
    for _ in range(10):
        problem(client.get("/v1/sessions", headers={"X-API-Key": "sk_wrong"}), 401)
    # Authentication comes first: the failed requests spent nothing of the key's (or anyone's) bucket.
    assert service(client).limiter.tokens(key.record.id) == 3.0
    assert service(client).limiter.rejected == 0


# ------------------------------------------------------------------------ failed authentications
def test_retry_in_tells_the_wait_and_spends_nothing() -> None:
    clock = Clock()
    limiter = RateLimiter(0.5, 2, clock=clock)
    assert limiter.retry_in("a") == 0.0 and limiter.tokens("a") == 2.0
    assert limiter.acquire("a") == 0.0 and limiter.acquire("a") == 0.0
    assert limiter.retry_in("a") == 2.0 and limiter.retry_in("a") == 2.0  # (1 - 0) / 0.5, unchanged
    clock.t += 1.5
    assert limiter.retry_in("a") == 0.5 and limiter.rejected == 0


@pytest.mark.parametrize(
    ("host", "bucket"),
    [
        ("10.1.2.3", "10.1.2.3"),
        ("2001:db8:1:2::7", "2001:db8:1:2::/64"),
        ("2001:db8:1:2:ffff::1", "2001:db8:1:2::/64"),  # the same /64: one host, one bucket
        ("2001:db8:1:3::7", "2001:db8:1:3::/64"),
        ("::ffff:10.1.2.3", "10.1.2.3"),  # an IPv4 client on a dual-stack socket
        ("testclient", "testclient"),
        (None, "(unknown address)"),
    ],
)
def test_client_bucket(host: str | None, bucket: str) -> None:
    assert client_bucket(host) == bucket


def test_failed_authentications_lock_the_address_out_then_a_token_comes_back(
    client: TestClient, clock: Clock
) -> None:
    good = service(client).keyring.create("a")
    wrong = {"X-API-Key": "sk_wrong"}
    for _ in range(AUTH_FAILURE_BURST):
        problem(client.get("/v1/sessions", headers=wrong), 401)
    r = client.get("/v1/sessions", headers=wrong)
    body = problem(r, 429)
    wait = math.ceil(1 / AUTH_FAILURE_RATE_PER_S)
    assert r.headers["retry-after"] == str(wait) and body["retry_after_s"] == wait
    assert body["type"] == TYPE_BASE + "rate-limited" and "client testclient" in body["detail"]
    assert f"at most {AUTH_FAILURE_BURST}" in body["detail"]
    # locked out: the valid key too, and without a lookup of the key (nothing spent of its bucket)
    problem(client.get("/v1/sessions", headers={"X-API-Key": good.plaintext}), 429)
    assert service(client).limiter.tokens(good.record.id) == 3.0
    clock.t += 1 / AUTH_FAILURE_RATE_PER_S
    assert client.get("/v1/sessions", headers={"X-API-Key": good.plaintext}).status_code == 200
    problem(client.get("/v1/sessions", headers=wrong), 401)  # the token that came back
    problem(client.get("/v1/sessions", headers=wrong), 429)
