"""Who makes a request, and how often: the ``X-API-Key`` dependency and per-key rate limits.

:func:`principal_dependency` builds the FastAPI dependency every ``/v1`` route takes: the header is
checked by :meth:`slam_service.service.keys.KeyRing.authenticate` (open mode while no key was ever created;
from the first key on a missing, malformed, unknown or revoked key is a 401 problem with a
``WWW-Authenticate`` challenge), then the principal spends one token of its bucket (:class:`RateLimiter`);
an empty bucket is a 429 problem with ``Retry-After``. Authentication comes first, so only real keys (and
the one open-mode principal) ever get a bucket: the limiter's memory is bounded by the number of keys.

Failed authentications are limited per client address (:func:`client_bucket`: the address, or its /64
for IPv6, where one host holds a whole prefix): each failure spends a token of the address's bucket of
:data:`AUTH_FAILURE_BURST` tokens, refilled at :data:`AUTH_FAILURE_RATE_PER_S`. Once it is empty, every
``/v1`` request from that address is a 429 with ``Retry-After``, checked before the key is looked at, so
that guessing keys goes no faster and costs the server no lookup; a correct key from that address is
refused too until a token is back (it cannot be told apart from a guess). Successful requests spend
nothing of it: clients behind one address are limited by their keys' buckets only. The address is the
peer's, or the one uvicorn takes from ``X-Forwarded-For`` of a trusted proxy (``forwarded_allow_ips``).

The key ring reads the store (and hashes a key's first use with scrypt, ~0.2 s), so it runs in a worker
thread, never on the event loop (DESIGN.md, "Process model").
"""

from __future__ import annotations

import asyncio
import ipaddress
import math
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Annotated, Final

from fastapi import Request, Security
from fastapi.security import APIKeyHeader

from api.problems import ApiError
from slam_service.service.keys import AuthError, KeyRing, Principal

API_KEY_HEADER: Final = "X-API-Key"
OPEN_MODE_BUCKET: Final = "(open mode)"
"""Bucket of the requests made without a key while the server is in open mode (one shared bucket)."""
AUTH_FAILURE_BURST: Final = 20
"""Failed authentications a client address may make at once (the bucket of :func:`principal_dependency`)."""
AUTH_FAILURE_RATE_PER_S: Final = 0.5
"""Failed authentications per second a client address may make once its burst is spent (one every 2 s)."""

api_key_scheme: Final = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,  # open mode needs no key; the dependency decides
    scheme_name="ApiKey",
    description=(
        "An API key made by `slam-service keys create`. Not needed while the server has no key at all "
        "(open mode); from the first key on, every /v1 request needs one. Failed authentications are "
        f"limited per client address (IPv6: per /64): after {AUTH_FAILURE_BURST}, then more than one "
        f"every {1 / AUTH_FAILURE_RATE_PER_S:g} s, every /v1 request from that address is answered 429 "
        "with Retry-After, a valid key's too, until the address's budget refills."
    ),
)


class RateLimitError(Exception):
    """Invalid rate limiter parameters (the message names the parameter)."""


class RateLimiter:
    """Token buckets per key: ``rate_per_s`` tokens a second, at most ``burst`` (per-key rate
    limits). ``clock`` is monotonic seconds (injectable so tests step time instead of sleeping)."""

    def __init__(
        self,
        rate_per_s: float,
        burst: int,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_buckets: int = 100_000,
    ) -> None:
        if not (math.isfinite(rate_per_s) and rate_per_s > 0):
            raise RateLimitError(f"rate_per_s must be a positive finite number, got {rate_per_s!r}")
        if isinstance(burst, bool) or not isinstance(burst, int) or burst < 1:
            raise RateLimitError(f"burst must be an integer >= 1, got {burst!r}")
        if max_buckets < 1:
            raise RateLimitError(f"max_buckets must be >= 1, got {max_buckets!r}")
        self.rate_per_s = float(rate_per_s)
        self.burst = burst
        self.max_buckets = max_buckets
        self.clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[str, tuple[float, float]] = {}  # key -> (tokens, time of that count)
        self.rejected = 0

    def _tokens(self, key: str, now: float) -> float:
        tokens, then = self._buckets.get(key, (float(self.burst), now))
        return min(float(self.burst), tokens + max(0.0, now - then) * self.rate_per_s)

    def acquire(self, key: str) -> float:
        """Spend one token of ``key``'s bucket: 0.0 when allowed, else the seconds until one is available."""
        with self._lock:
            now = self.clock()
            tokens = self._tokens(key, now)
            if tokens >= 1.0:
                self._buckets[key] = (tokens - 1.0, now)
                if len(self._buckets) > self.max_buckets:
                    self._forget_full(now)
                return 0.0
            self._buckets[key] = (tokens, now)
            self.rejected += 1
            return (1.0 - tokens) / self.rate_per_s

    def _forget_full(self, now: float) -> None:
        # A full bucket carries no information (a new bucket starts full): drop those first, then the
        # least recently used down to 90 % of the cap, so that the next scans are far apart.
        for k in [k for k in self._buckets if self._tokens(k, now) >= self.burst]:
            del self._buckets[k]
        excess = len(self._buckets) - (self.max_buckets * 9) // 10
        if excess > 0:
            for k in sorted(self._buckets, key=lambda k: self._buckets[k][1])[:excess]:
                del self._buckets[k]

    def retry_in(self, key: str) -> float:
        """Seconds until ``key`` has a token (0.0 when it has one now), spending nothing."""
        with self._lock:
            tokens = self._tokens(key, self.clock())
        return 0.0 if tokens >= 1.0 else (1.0 - tokens) / self.rate_per_s

    def tokens(self, key: str) -> float:
        """Tokens ``key`` has now (``burst`` for a key never seen)."""
        with self._lock:
            return self._tokens(key, self.clock())


PrincipalDependency = Callable[..., Awaitable[Principal]]


def client_bucket(host: str | None) -> str:
    """The failure bucket of a client address: the address itself, an IPv6 address's /64 prefix."""
    if not host:
        return "(unknown address)"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:  # a Unix socket path, a test client's name
        return host
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:  # ::ffff:a.b.c.d is the IPv4 client a.b.c.d
            return str(ip.ipv4_mapped)
        return str(ipaddress.ip_network(f"{ip}/64", strict=False))
    return str(ip)


def principal_dependency(
    keyring: Callable[[], KeyRing], limiter: RateLimiter, failures: RateLimiter | None = None
) -> PrincipalDependency:
    """The dependency ``Principal`` of a /v1 request: authenticated (401), then rate-limited (429).

    ``keyring`` returns the key ring of the open store (it raises while the service is not started);
    ``failures`` limits failed authentications per client address (module docstring; by default
    :data:`AUTH_FAILURE_BURST` at :data:`AUTH_FAILURE_RATE_PER_S`, on ``limiter``'s clock)."""
    failed = failures or RateLimiter(AUTH_FAILURE_RATE_PER_S, AUTH_FAILURE_BURST, clock=limiter.clock)

    def locked_out(address: str, wait: float) -> ApiError:
        return ApiError.too_many_requests(
            wait,
            f"client {address}: too many failed authentications (at most {failed.burst}, then "
            f"{failed.rate_per_s:g} a second, per client address); every request from it is refused "
            f"for now; retry in {wait:.3g} s with a valid X-API-Key",
        )

    async def authenticate(
        request: Request,
        api_key: Annotated[str | None, Security(api_key_scheme)] = None,
    ) -> Principal:
        address = client_bucket(request.client.host if request.client is not None else None)
        wait = failed.retry_in(address)
        if wait > 0.0:
            raise locked_out(address, wait)
        ring = keyring()
        try:
            principal = await asyncio.to_thread(ring.authenticate, api_key)
        except AuthError as e:
            wait = failed.acquire(address)
            if wait > 0.0:
                raise locked_out(address, wait) from None
            raise ApiError.unauthorized(str(e)) from None
        bucket = principal.owner_key_id or OPEN_MODE_BUCKET
        wait = limiter.acquire(bucket)
        if wait > 0.0:
            who = "open-mode requests" if principal.owner_key_id is None else f"API key {bucket}"
            raise ApiError.too_many_requests(
                wait,
                f"{who} exceeded the rate limit of {limiter.rate_per_s:g} requests/s "
                f"(burst {limiter.burst}); retry in {wait:.3g} s",
            )
        return principal

    return authenticate
