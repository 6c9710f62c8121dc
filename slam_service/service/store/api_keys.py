"""The ``api_keys`` table: API keys by id, stored as salted hashes (the hashing is
:mod:`slam_service.service.keys`')."""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass, field

from slam_service.service.store.database import Aggregate
from slam_service.service.store.errors import ConflictError, NotFoundError
from slam_service.service.store.rows import record


@dataclass(frozen=True)
class ApiKeyRecord:
    id: str
    name: str
    created_ns: int
    revoked_ns: int | None
    lookup: str = field(repr=False)  # truncated sha256 of the plaintext: an index, not the proof
    kdf: str = field(repr=False)  # e.g. "scrypt:n=16384,r=8,p=1"
    salt: bytes = field(repr=False)
    hash: bytes = field(repr=False)

    @property
    def revoked(self) -> bool:
        return self.revoked_ns is not None


def _api_key(row: sqlite3.Row) -> ApiKeyRecord:
    return record(ApiKeyRecord, row)


class ApiKeys(Aggregate):
    """The API keys in ``db``; a revoked key stays (its id is never reused)."""

    def insert_api_key(
        self, key_id: str, name: str, *, lookup: str, kdf: str, salt: bytes, hash: bytes
    ) -> ApiKeyRecord:
        now = self.db.now()
        with self.db.write() as conn:
            if conn.execute("SELECT 1 FROM api_keys WHERE id = ?", (key_id,)).fetchone() is not None:
                raise ConflictError(f"API key {key_id!r} already exists")
            conn.execute(
                "INSERT INTO api_keys VALUES (?, ?, ?, ?, ?, ?, ?, NULL)",
                (key_id, name, lookup, kdf, salt, hash, now),
            )
        return ApiKeyRecord(key_id, name, now, None, lookup, kdf, salt, hash)

    def get_api_key(self, key_id: str) -> ApiKeyRecord:
        row = self.db.row("SELECT * FROM api_keys WHERE id = ?", (key_id,))
        if row is None:
            raise NotFoundError(f"API key {key_id!r} not found")
        return _api_key(row)

    def api_keys_by_lookup(self, lookup: str) -> list[ApiKeyRecord]:
        return [_api_key(r) for r in self.db.rows("SELECT * FROM api_keys WHERE lookup = ?", (lookup,))]

    def list_api_keys(self, *, include_revoked: bool = True) -> list[ApiKeyRecord]:
        where = "" if include_revoked else " WHERE revoked_ns IS NULL"
        return [_api_key(r) for r in self.db.rows(f"SELECT * FROM api_keys{where} ORDER BY created_ns, id")]

    def api_key_count(self) -> int:
        """Keys ever created, revoked ones included (open mode ends with the first key, keys.py)."""
        return int(self.db.rows("SELECT COUNT(*) FROM api_keys")[0][0])

    def revoke_api_key(self, key_id: str) -> ApiKeyRecord:
        """Revoke a key (revoking it again keeps the first revocation time)."""
        with self.db.write() as conn:
            self.get_api_key(key_id)
            conn.execute(
                "UPDATE api_keys SET revoked_ns = ? WHERE id = ? AND revoked_ns IS NULL",
                (self.db.now(), key_id),
            )
        return self.get_api_key(key_id)
