"""What a rig has learnt: its calibration versions, its events (camera moved, batch failed), and
the engine's measurement records they were solved from (one blob per applied batch)."""

from __future__ import annotations

import json
from typing import Any

from sqlalchemy import Connection, insert, select

from service.store.db import Database
from service.store.framing import frame_record, unframe_record
from service.store.schema import calibrations, events


def record_key(rig_id: str, version: int) -> str:
    return f"rigs/{rig_id}/records/record-{version:06d}.npz"


def upsert_calibration(
    conn: Connection, rig_id: str, version: int, batch_idx: int, created: float, doc: dict[str, Any]
) -> None:
    """The rig's calibration ``version`` (replacing one a crashed attempt may have left)."""
    from sqlalchemy.dialects import postgresql, sqlite

    dialect_insert: Any = postgresql.insert if conn.dialect.name == "postgresql" else sqlite.insert
    stmt = dialect_insert(calibrations).values(
        rig_id=rig_id, version=version, batch_idx=batch_idx, created=created, doc=json.dumps(doc)
    )
    conn.execute(
        stmt.on_conflict_do_update(
            index_elements=[calibrations.c.rig_id, calibrations.c.version],
            set_={
                "batch_idx": stmt.excluded.batch_idx,
                "created": stmt.excluded.created,
                "doc": stmt.excluded.doc,
            },
        )
    )


def add_events(conn: Connection, rig_id: str, found: list[tuple[int, str, str]], created: float) -> None:
    """Events ``(batch index, type, camera or "")`` of a rig, in the caller's transaction."""
    if found:
        conn.execute(
            insert(events),
            [
                {"rig_id": rig_id, "batch_idx": b, "type": t, "camera": c, "created": created}
                for b, t, c in found
            ],
        )


class History(Database):
    record_key = staticmethod(record_key)

    def write_record(self, rig_id: str, version: int, data: bytes) -> None:
        """A measurement record, durable when this returns (framed with its format byte)."""
        self.blobs.put(record_key(rig_id, version), frame_record(data))

    def read_record(self, rig_id: str, version: int) -> bytes:
        key = record_key(rig_id, version)
        return unframe_record(self.blobs.get(key), key)

    def calibration(self, rig_id: str) -> dict[str, Any] | None:
        q = (
            select(calibrations.c.doc)
            .where(calibrations.c.rig_id == rig_id)
            .order_by(calibrations.c.version.desc())
            .limit(1)
        )
        with self.read() as conn:
            doc = conn.execute(q).scalar()
        return json.loads(doc) if doc is not None else None

    def history(self, rig_id: str, after: int = 0, limit: int = 1_000_000) -> list[dict[str, Any]]:
        q = (
            select(calibrations)
            .where(calibrations.c.rig_id == rig_id, calibrations.c.version > after)
            .order_by(calibrations.c.version)
            .limit(limit)
        )
        with self.read() as conn:
            rows = conn.execute(q).all()
        out = []
        for r in rows:
            doc = json.loads(r.doc)
            out.append(
                {
                    "version": r.version,
                    "batch_index": r.batch_idx,
                    "created": r.created,
                    "cameras": {
                        cid: {k: cam[k] for k in ("T_ref_cam", "sigma_rot_deg", "sigma_trans_m")}
                        for cid, cam in doc["cameras"].items()
                    },
                }
            )
        return out

    def events(self, rig_id: str, after: int = 0, limit: int = 1_000_000) -> list[dict[str, Any]]:
        """The rig's events in order; ``id`` is the cursor for ``after``."""
        q = (
            select(events)
            .where(events.c.rig_id == rig_id, events.c.id > after)
            .order_by(events.c.id)
            .limit(limit)
        )
        with self.read() as conn:
            rows = conn.execute(q).all()
        return [
            {
                "id": r.id,
                "type": r.type,
                "camera": r.camera or None,
                "batch": r.batch_idx,
                "created": r.created,
            }
            for r in rows
        ]

    def moves(self, rig_id: str) -> list[dict[str, Any]]:
        """The rig's camera_moved events (what the calibration document carries)."""
        return [e for e in self.events(rig_id) if e["type"] == "camera_moved"]
