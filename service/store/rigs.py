"""Rigs: their rows (config, owner) and their folders of payloads and records."""

from __future__ import annotations

import json
import time
import uuid
from typing import Any

from sqlalchemy import Connection, Row, delete, func, insert, select

from service.blobs import LocalBlobs
from service.store.db import Database
from service.store.keys import write_audit
from service.store.schema import batches, calibrations, events, rigs

RIG_TABLES = (batches, calibrations, events)  # the rows a rig owns beside its own


def rig_folder(rig_id: str) -> str:
    return f"rigs/{rig_id}"


class Rigs(Database):
    def create_rig(self, config: dict[str, Any], name: str | None, tenant: str = "default") -> str:
        rig_id = uuid.uuid4().hex
        if isinstance(self.blobs, LocalBlobs):
            self.blobs.makedirs(f"{rig_folder(rig_id)}/batches")
            self.blobs.makedirs(f"{rig_folder(rig_id)}/records")
        with self.transaction() as conn:
            conn.execute(
                insert(rigs).values(
                    id=rig_id, name=name, config=json.dumps(config), created=time.time(), tenant=tenant
                )
            )
        return rig_id

    def rig(self, rig_id: str, tenant: str | None = None) -> dict[str, Any] | None:
        """The rig, if it exists and (with ``tenant``) belongs to that tenant."""
        with self.read() as conn:
            row = conn.execute(select(rigs).where(rigs.c.id == rig_id)).first()
            if row is None or (tenant is not None and row.tenant != tenant):
                return None
            return _rig_public(conn, row)

    def rigs(self, tenant: str | None = None) -> list[dict[str, Any]]:
        q = select(rigs).order_by(rigs.c.created)
        if tenant is not None:
            q = q.where(rigs.c.tenant == tenant)
        with self.read() as conn:
            return [_rig_public(conn, r) for r in conn.execute(q).all()]

    def rig_count(self) -> int:
        with self.read() as conn:
            return int(conn.execute(select(func.count()).select_from(rigs)).scalar_one())

    def rig_config(self, rig_id: str) -> dict[str, Any] | None:
        with self.read() as conn:
            config = conn.execute(select(rigs.c.config).where(rigs.c.id == rig_id)).scalar()
        return json.loads(config) if config is not None else None

    def delete_rig(self, rig_id: str, audit: dict[str, Any] | None = None) -> bool:
        """Delete the rig's rows (one transaction; a concurrent upload's commit either lands before
        and is deleted with them, or after and finds no rig), then its files."""
        with self.transaction() as conn:
            n = conn.execute(delete(rigs).where(rigs.c.id == rig_id)).rowcount
            for table in RIG_TABLES:
                conn.execute(delete(table).where(table.c.rig_id == rig_id))
            if n and audit is not None:
                write_audit(conn, action="rig.delete", rig_id=rig_id, **audit)
        self.blobs.delete_prefix(rig_folder(rig_id))
        return bool(n)

    def purge_dangling(self) -> int:
        """Rows of rigs that no longer exist (left by a delete racing an upload before v2)."""
        n = 0
        with self.transaction() as conn:
            for table in RIG_TABLES:
                n += conn.execute(delete(table).where(table.c.rig_id.not_in(select(rigs.c.id)))).rowcount
        return n


def rig_exists(conn: Connection, rig_id: str, lock: bool = False) -> bool:
    """Whether the rig is there (``lock``: and hold its row until the transaction ends, so index
    allocation for one rig is serialized between API processes on PostgreSQL; SQLite's write
    transactions are serialized anyway)."""
    q = select(rigs.c.id).where(rigs.c.id == rig_id)
    return conn.execute(q.with_for_update() if lock else q).first() is not None


def _rig_public(conn: Connection, row: Row[Any]) -> dict[str, Any]:
    config = json.loads(row.config)
    counts = {
        r.status: r.n
        for r in conn.execute(
            select(batches.c.status, func.count().label("n"))
            .where(batches.c.rig_id == row.id)
            .group_by(batches.c.status)
        )
    }
    version = conn.execute(select(func.max(calibrations.c.version)).where(calibrations.c.rig_id == row.id))
    return {
        "id": row.id,
        "name": row.name,
        "cameras": config["cameras"],
        "reference": config["reference"],
        "prior": config["prior"],
        "created": row.created,
        "batches": sum(counts.values()),
        "applied": counts.get("applied", 0),
        "failed": counts.get("failed", 0),
        "queued": counts.get("queued", 0),
        "version": int(version.scalar() or 0),
    }
