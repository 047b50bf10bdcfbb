"""API keys (stored as SHA-256 hashes, shown once) and the audit log."""

from __future__ import annotations

import hashlib
import secrets
import time
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, Row, func, insert, select, update

from service.store.db import Database
from service.store.schema import audit, keys

ROLES = ("admin", "write", "read")
KEY_PREFIX = "gmac_"


@dataclass(frozen=True)
class KeyRow:
    id: str
    tenant: str
    role: str
    name: str | None
    created: float
    revoked: float | None

    def public(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "tenant": self.tenant,
            "role": self.role,
            "name": self.name,
            "created": self.created,
            "revoked": self.revoked,
        }


def hash_key(key: str) -> str:
    """SHA-256 of a key: keys are 256-bit random secrets, so a fast hash is enough (no dictionary
    to guard against) and a lookup by hash costs one index probe per request."""
    return hashlib.sha256(key.encode()).hexdigest()


def _key_row(r: Row[Any]) -> KeyRow:
    return KeyRow(r.id, r.tenant, r.role, r.name, float(r.created), r.revoked)


def write_audit(
    conn: Connection,
    key_id: str,
    tenant: str,
    action: str,
    rig_id: str | None = None,
    batch_id: str | None = None,
    request_id: str | None = None,
    detail: str | None = None,
) -> None:
    """One audit row, in the caller's transaction."""
    conn.execute(
        insert(audit).values(
            created=time.time(),
            key_id=key_id,
            tenant=tenant,
            action=action,
            rig_id=rig_id,
            batch_id=batch_id,
            request_id=request_id,
            detail=detail,
        )
    )


class Keys(Database):
    def create_key(self, tenant: str | None, role: str, name: str | None = None) -> tuple[str, KeyRow]:
        """A new key for ``tenant`` (None: a tenant of its own, ``key-<id>``) with ``role``; returns
        the key (shown once, stored hashed) and its row."""
        if role not in ROLES:
            raise ValueError(f"role: expected one of {', '.join(ROLES)}, got {role!r}")
        key_id = secrets.token_hex(4)
        tenant = f"key-{key_id}" if tenant is None else tenant
        if not tenant or len(tenant) > 64:
            raise ValueError("tenant: expected 1-64 characters")
        key = f"{KEY_PREFIX}{key_id}_{secrets.token_urlsafe(32)}"
        now = time.time()
        with self.transaction() as conn:
            conn.execute(
                insert(keys).values(
                    id=key_id, hash=hash_key(key), tenant=tenant, role=role, name=name, created=now
                )
            )
        return key, KeyRow(key_id, tenant, role, name, now, None)

    def key_by_secret(self, key: str) -> KeyRow | None:
        with self.read() as conn:
            r = conn.execute(
                select(keys).where(keys.c.hash == hash_key(key), keys.c.revoked.is_(None))
            ).first()
        return _key_row(r) if r is not None else None

    def list_keys(self) -> list[KeyRow]:
        with self.read() as conn:
            return [_key_row(r) for r in conn.execute(select(keys).order_by(keys.c.created))]

    def active_keys(self) -> int:
        with self.read() as conn:
            return int(
                conn.execute(
                    select(func.count()).select_from(keys).where(keys.c.revoked.is_(None))
                ).scalar_one()
            )

    def revoke_key(self, key_id: str) -> bool:
        with self.transaction() as conn:
            n = conn.execute(
                update(keys).where(keys.c.id == key_id, keys.c.revoked.is_(None)).values(revoked=time.time())
            ).rowcount
        return bool(n)

    def audit(
        self,
        key_id: str,
        tenant: str,
        action: str,
        rig_id: str | None = None,
        batch_id: str | None = None,
        request_id: str | None = None,
        detail: str | None = None,
    ) -> None:
        with self.transaction() as conn:
            write_audit(conn, key_id, tenant, action, rig_id, batch_id, request_id, detail)

    def audit_log(self, tenant: str | None, after: int, limit: int) -> list[dict[str, Any]]:
        q = select(audit).where(audit.c.id > after)
        if tenant is not None:
            q = q.where(audit.c.tenant == tenant)
        with self.read() as conn:
            return [dict(r._mapping) for r in conn.execute(q.order_by(audit.c.id).limit(limit))]
