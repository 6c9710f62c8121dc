"""API keys: create, verify, revoke, list.

A key is ``sk_`` + ``secrets.token_urlsafe(32)`` (256 random bits), shown once by :meth:`KeyRing.create`
and never stored. The store keeps a salted scrypt hash (``hashlib.scrypt``, parameters recorded per key)
and, to find the row without hashing against every key, ``lookup`` = the first 16 hex digits of the key's
sha256 (an index only; the proof is the scrypt hash, compared with :func:`hmac.compare_digest`).

scrypt is slow by design, too slow for a request to pay each time: a key verified once is remembered in memory by its sha256 (not reversible for a 256-bit secret), and every later request
still reads the row, so a revocation by another process (``slam-service keys revoke``) takes effect at once.

Open mode: while no key has ever been created, requests need no key (sessions get owner ``None``). From
the first key on, every request needs a valid key; revoking all keys does not reopen the server.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import threading
import uuid
from dataclasses import dataclass, field
from typing import Final

from slam_service.service.store import ApiKeyRecord, NotFoundError, Store, StoreError

KEY_PREFIX: Final = "sk_"
_MAX_KEY_LENGTH: Final = 128  # refuse absurd headers before hashing anything
_KDF = re.compile(r"scrypt:n=(\d+),r=(\d+),p=(\d+)")
_CACHE_SIZE: Final = 4096


class AuthError(Exception):
    """A request's API key is missing, malformed, unknown or revoked (the API answers 401)."""


@dataclass(frozen=True)
class CreatedKey:
    """A new key: its record, and the plaintext, which exists only here."""

    record: ApiKeyRecord
    plaintext: str = field(repr=False)


@dataclass(frozen=True)
class Principal:
    """Who makes a request: ``owner_key_id`` is the key id, or ``None`` in open mode (store owner filter)."""

    owner_key_id: str | None


def _lookup(plaintext: str) -> str:
    return hashlib.sha256(plaintext.encode()).hexdigest()[:16]


def _scrypt(plaintext: str, salt: bytes, kdf: str) -> bytes:
    m = _KDF.fullmatch(kdf)
    if m is None:
        raise StoreError(f"unknown API key hash scheme {kdf!r} (expected scrypt:n=N,r=R,p=P)")
    n, r, p = (int(g) for g in m.groups())
    return hashlib.scrypt(plaintext.encode(), salt=salt, n=n, r=r, p=p, maxmem=256 * n * r * p, dklen=32)


class KeyRing:
    """API keys of one :class:`~.store.Store`; ``n``, ``r``, ``p`` are the scrypt costs of new keys."""

    def __init__(self, store: Store, *, n: int = 2**14, r: int = 8, p: int = 1) -> None:
        if n < 2 or n & (n - 1) or r < 1 or p < 1:
            raise StoreError(f"scrypt needs n a power of two >= 2, r >= 1, p >= 1; got n={n}, r={r}, p={p}")
        self.store = store
        self._kdf = f"scrypt:n={n},r={r},p={p}"
        self._verified: dict[str, str] = {}  # sha256(plaintext) -> key id
        self._lock = threading.Lock()

    def create(self, name: str) -> CreatedKey:
        """A new key named ``name``; the plaintext is returned once and never stored."""
        name = name.strip()
        if not 1 <= len(name) <= 100 or not name.isprintable():
            raise StoreError(f"API key name must be 1 to 100 printable characters, got {name!r}")
        plaintext = KEY_PREFIX + secrets.token_urlsafe(32)
        salt = secrets.token_bytes(16)
        record = self.store.insert_api_key(
            "key_" + uuid.uuid4().hex[:16],
            name,
            lookup=_lookup(plaintext),
            kdf=self._kdf,
            salt=salt,
            hash=_scrypt(plaintext, salt, self._kdf),
        )
        return CreatedKey(record, plaintext)

    def verify(self, plaintext: str) -> ApiKeyRecord | None:
        """The record of a valid, unrevoked key, else ``None``."""
        if not plaintext.startswith(KEY_PREFIX) or len(plaintext) > _MAX_KEY_LENGTH:
            return None
        digest = hashlib.sha256(plaintext.encode()).hexdigest()
        with self._lock:
            key_id = self._verified.get(digest)
        if key_id is not None:
            try:
                record = self.store.get_api_key(key_id)
            except NotFoundError:
                record = None
            if record is None or record.revoked:
                with self._lock:
                    self._verified.pop(digest, None)
                return None
            return record
        for record in self.store.api_keys_by_lookup(digest[:16]):
            if hmac.compare_digest(_scrypt(plaintext, record.salt, record.kdf), record.hash):
                if record.revoked:
                    return None
                with self._lock:
                    if len(self._verified) >= _CACHE_SIZE:
                        self._verified.clear()
                    self._verified[digest] = record.id
                return record
        return None

    def open_mode(self) -> bool:
        """True while no key has ever been created."""
        return self.store.api_key_count() == 0

    def authenticate(self, presented: str | None) -> Principal:
        """The principal of a request carrying ``presented`` (the ``X-API-Key`` header, or ``None``)."""
        if presented is None or presented == "":
            if self.open_mode():
                return Principal(None)
            raise AuthError("this server requires an API key: send it in the X-API-Key header")
        if not presented.startswith(KEY_PREFIX) or len(presented) > _MAX_KEY_LENGTH:
            raise AuthError(
                f"malformed API key: expected {KEY_PREFIX!r} followed by the key, at most "
                f"{_MAX_KEY_LENGTH} characters"
            )
        record = self.verify(presented)
        if record is None:
            raise AuthError("unknown or revoked API key")
        return Principal(record.id)

    def revoke(self, key_id: str) -> ApiKeyRecord:
        """Revoke key ``key_id`` (:class:`~.store.NotFoundError` if there is none); effective at once."""
        record = self.store.revoke_api_key(key_id)
        with self._lock:
            for digest in [d for d, k in self._verified.items() if k == key_id]:
                del self._verified[digest]
        return record

    def list(self, *, include_revoked: bool = True) -> list[ApiKeyRecord]:
        """Keys, oldest first (records carry no plaintext; their hashes are hidden from repr)."""
        return self.store.list_api_keys(include_revoked=include_revoked)
