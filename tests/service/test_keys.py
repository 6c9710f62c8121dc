"""slam_service.service.keys: the plaintext is never stored (searched for in the database's bytes), the
stored hash is scrypt of the key (recomputed with hashlib), verify / revoke (also from another process's
store), authentication and open mode, and keys seeing only their own sessions."""

from __future__ import annotations

import base64
import hashlib
import hmac
import re
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from slam_service.service import keys as keys_module
from slam_service.service.keys import AuthError, KeyRing, Principal
from slam_service.service.store import ANY_OWNER, NotFoundError, Store, StoreError

FAST = {"n": 2**10, "r": 8, "p": 1}  # cheap scrypt for most tests; the default cost is tested once


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    s = Store(tmp_path / "slam.db")
    yield s
    s.close()


@pytest.fixture
def ring(store: Store) -> KeyRing:
    return KeyRing(store, **FAST)


def _db_bytes(path: Path) -> bytes:
    return b"".join(p.read_bytes() for p in (path, Path(f"{path}-wal")) if p.exists())


def test_plaintext_is_never_stored(store: Store, ring: KeyRing) -> None:
    created = [ring.create(f"client {i}") for i in range(3)]
    ring.revoke(created[0].record.id)
    assert [ring.verify(c.plaintext) is not None for c in created] == [False, True, True]
    raws = []
    for c in created:
        assert re.fullmatch(r"sk_[A-Za-z0-9_-]{43}", c.plaintext)  # token_urlsafe(32): 43 characters
        raws.append(base64.urlsafe_b64decode(c.plaintext[3:] + "="))
        assert len(raws[-1]) == 32
        assert c.plaintext not in repr(c)
    while_open = _db_bytes(store.path)
    store.close()
    after_close = _db_bytes(store.path)  # WAL checkpointed into the main file
    for blob in (while_open, after_close):
        assert b"client 1" in blob  # the search does see the rows' contents
        for c, raw in zip(created, raws, strict=True):
            assert c.plaintext.encode() not in blob
            assert c.plaintext[3:].encode() not in blob
            assert raw not in blob


def test_stored_hash_is_salted_scrypt_of_the_key(store: Store) -> None:
    ring = KeyRing(store)  # default cost
    a, b = ring.create("a"), ring.create("b")
    raw = sqlite3.connect(store.path)
    rows = raw.execute("SELECT id, kdf, salt, hash, lookup FROM api_keys ORDER BY created_ns").fetchall()
    raw.close()
    assert [r[0] for r in rows] == [a.record.id, b.record.id]
    for (_, kdf, salt, digest, lookup), key in zip(rows, (a, b), strict=True):
        assert kdf == "scrypt:n=16384,r=8,p=1" and len(salt) == 16
        assert digest == hashlib.scrypt(key.plaintext.encode(), salt=salt, n=16384, r=8, p=1, dklen=32)
        assert lookup == hashlib.sha256(key.plaintext.encode()).hexdigest()[:16]
    assert rows[0][2] != rows[1][2]  # one salt per key
    assert ring.verify(a.plaintext) == a.record


def test_verify_accepts_only_the_exact_key(ring: KeyRing, monkeypatch: pytest.MonkeyPatch) -> None:
    key = ring.create("me")
    compared: list[int] = []
    real = hmac.compare_digest

    def compare(x: bytes, y: bytes) -> bool:
        compared.append(1)
        return real(x, y)

    monkeypatch.setattr(keys_module.hmac, "compare_digest", compare)
    assert ring.verify(key.plaintext) == key.record
    assert compared == [1]  # the scrypt digests were compared in constant time
    flipped = key.plaintext[:-1] + ("A" if key.plaintext[-1] != "A" else "B")
    for wrong in (
        flipped,
        key.plaintext[:-1],
        key.plaintext + "x",
        key.plaintext[3:],
        "sk_",
        "",
        "x" * 10_000,
    ):
        assert ring.verify(wrong) is None, wrong
    other = KeyRing(ring.store, **FAST).create("other")
    assert ring.verify(other.plaintext) == other.record


def test_revocation_takes_effect_at_once_even_from_another_store(store: Store, ring: KeyRing) -> None:
    key = ring.create("me")
    assert ring.verify(key.plaintext) is not None  # now remembered by this ring
    with Store(store.path) as cli_store:  # e.g. `slam-service keys revoke` in another process
        revoked = KeyRing(cli_store).revoke(key.record.id)
    assert revoked.revoked and revoked.revoked_ns is not None
    assert ring.verify(key.plaintext) is None
    with pytest.raises(AuthError, match="unknown or revoked API key"):
        ring.authenticate(key.plaintext)
    assert ring.revoke(key.record.id).revoked_ns == revoked.revoked_ns  # revoking again changes nothing
    with pytest.raises(NotFoundError, match="API key 'key_nope' not found"):
        ring.revoke("key_nope")


def test_list_keys(ring: KeyRing) -> None:
    a, b = ring.create("alpha"), ring.create("  beta  ")
    ring.revoke(a.record.id)
    assert [(k.name, k.revoked) for k in ring.list()] == [("alpha", True), ("beta", False)]
    assert [k.id for k in ring.list(include_revoked=False)] == [b.record.id]
    assert "hash" not in repr(ring.list()[0]) and "salt" not in repr(ring.list()[0])
    for bad in ("", "   ", "x" * 101, "tab\there"):
        with pytest.raises(StoreError, match="API key name must be 1 to 100 printable characters"):
            ring.create(bad)


def test_open_mode_until_the_first_key(ring: KeyRing) -> None:
    assert ring.open_mode()
    assert ring.authenticate(None) == Principal(None)
    assert ring.authenticate("") == Principal(None)
    with pytest.raises(AuthError, match="unknown or revoked"):
        ring.authenticate("sk_" + "a" * 43)  # a key sent to an open server must still be valid
    key = ring.create("first")
    assert not ring.open_mode()
    with pytest.raises(AuthError, match="requires an API key: send it in the X-API-Key header"):
        ring.authenticate(None)
    with pytest.raises(AuthError, match="malformed API key"):
        ring.authenticate("Bearer abc")
    assert ring.authenticate(key.plaintext) == Principal(key.record.id)
    ring.revoke(key.record.id)
    assert not ring.open_mode()  # revoking every key does not reopen the server
    with pytest.raises(AuthError):
        ring.authenticate(None)


def test_keys_see_only_their_own_sessions(store: Store, ring: KeyRing) -> None:
    open_session = store.create_session("mono", {}, owner_key_id=ring.authenticate(None).owner_key_id)
    alice, bob = ring.create("alice"), ring.create("bob")
    pa, pb = ring.authenticate(alice.plaintext), ring.authenticate(bob.plaintext)
    sa = store.create_session("mono", {"who": "alice"}, owner_key_id=pa.owner_key_id)
    sb = store.create_session("rgbd", {"who": "bob"}, owner_key_id=pb.owner_key_id)
    assert [s.id for s in store.list_sessions(owner=pa.owner_key_id)] == [sa.id]
    assert [s.id for s in store.list_sessions(owner=pb.owner_key_id)] == [sb.id]
    for hidden in (sb.id, open_session.id):
        with pytest.raises(NotFoundError, match=f"session '{hidden}' not found for API key"):
            store.get_session(hidden, owner=pa.owner_key_id)
    op, _ = store.create_operation("upload", {}, owner_key_id=pb.owner_key_id)
    with pytest.raises(NotFoundError):
        store.get_operation(op.id, owner=pa.owner_key_id)
    assert len(store.list_sessions(owner=ANY_OWNER)) == 3


def test_bad_cost_parameters_and_unknown_hash_schemes(store: Store) -> None:
    with pytest.raises(StoreError, match="n a power of two"):
        KeyRing(store, n=1000)
    plaintext = "sk_" + "b" * 43
    lookup = hashlib.sha256(plaintext.encode()).hexdigest()[:16]
    store.insert_api_key("key_legacy", "legacy", lookup=lookup, kdf="md5", salt=b"s", hash=b"h")
    with pytest.raises(StoreError, match="unknown API key hash scheme 'md5'"):
        KeyRing(store, **FAST).verify(plaintext)
