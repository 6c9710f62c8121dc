"""service.store.api_keys: API key rows (the hashing and its tests are service/keys.py's): insert once,
look up by id and by lookup prefix, revoke once, count revoked ones too."""

from __future__ import annotations

import pytest

from slam_service.service.store import ConflictError, NotFoundError
from slam_service.service.store.api_keys import ApiKeys


def _insert(api_keys: ApiKeys, key_id: str, lookup: str = "look") -> None:
    api_keys.insert_api_key(
        key_id, f"name of {key_id}", lookup=lookup, kdf="scrypt:n=2", salt=b"s", hash=b"h"
    )


def test_a_key_round_trips_and_its_secrets_stay_out_of_its_repr(api_keys: ApiKeys) -> None:
    record = api_keys.insert_api_key(
        "k1", "ci", lookup="ab12", kdf="scrypt:n=16384,r=8,p=1", salt=b"\x00salt", hash=b"\xffhash"
    )
    assert api_keys.get_api_key("k1") == record
    assert (record.name, record.lookup, record.kdf, record.salt, record.hash) == (
        "ci",
        "ab12",
        "scrypt:n=16384,r=8,p=1",
        b"\x00salt",
        b"\xffhash",
    )
    assert not record.revoked and record.revoked_ns is None
    assert "salt" not in repr(record) and "ab12" not in repr(record)
    with pytest.raises(ConflictError, match="API key 'k1' already exists"):
        _insert(api_keys, "k1")
    with pytest.raises(NotFoundError, match="API key 'nope' not found"):
        api_keys.get_api_key("nope")


def test_lookup_listing_revocation_and_count(api_keys: ApiKeys) -> None:
    _insert(api_keys, "a", lookup="same")
    _insert(api_keys, "b", lookup="same")
    _insert(api_keys, "c", lookup="other")
    assert sorted(k.id for k in api_keys.api_keys_by_lookup("same")) == ["a", "b"]
    assert api_keys.api_keys_by_lookup("none") == []
    revoked = api_keys.revoke_api_key("b")
    assert revoked.revoked and revoked.revoked_ns is not None
    assert api_keys.revoke_api_key("b").revoked_ns == revoked.revoked_ns  # the first revocation stays
    assert [k.id for k in api_keys.list_api_keys()] == ["a", "b", "c"]  # by creation time
    assert [k.id for k in api_keys.list_api_keys(include_revoked=False)] == ["a", "c"]
    assert api_keys.api_key_count() == 3
    with pytest.raises(NotFoundError):
        api_keys.revoke_api_key("nope")
