"""Batches: a rig's queue (payload first, then its row), the attempts at its head, and the end of
each batch (applied with its calibration and events, or failed), plus the payloads' housekeeping.

A batch's payload (every image and depth map, bundled in one file: one fsync) is written and made
durable *before* its row is committed, so a committed (and so acknowledged) batch always has its
payload; a crash between the two leaves only an orphan file, removed at a later start once it is
older than any upload could be (a payload another process is about to commit is never touched).
Once a batch's measurement record is durable its payload is no longer needed and is deleted after
the configured retention.
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, Row, case, func, insert, select, update

from service.store.db import Database
from service.store.errors import IdempotencyConflictError, QueueFullError, RigGoneError, is_disk_full
from service.store.framing import bundle, payload_digest, unbundle
from service.store.history import add_events, upsert_calibration
from service.store.keys import write_audit
from service.store.rigs import rig_exists, rig_folder
from service.store.schema import batches, rigs


@dataclass(frozen=True)
class BatchRow:
    id: str
    rig_id: str
    index: int
    t: float
    status: str
    error: str | None
    created: float
    applied_at: float | None
    stats: dict[str, Any] | None
    meta: dict[str, Any]
    record_version: int | None
    attempts: int = 0

    def public(self) -> dict[str, Any]:
        return {
            "batch_id": self.id,
            "rig_id": self.rig_id,
            "index": self.index,
            "t": self.t,
            "status": self.status,
            "error": self.error,
            "attempts": self.attempts,
            "created": self.created,
            "applied_at": self.applied_at,
            "stats": self.stats,
        }


def batch_row(r: Row[Any]) -> BatchRow:
    m = r._mapping  # by name: a Row's attributes include tuple methods (``t``, ``index``)
    return BatchRow(
        id=m["id"],
        rig_id=m["rig_id"],
        index=int(m["idx"]),
        t=float(m["t"]),
        status=m["status"],
        error=m["error"],
        created=float(m["created"]),
        applied_at=m["applied_at"],
        stats=json.loads(m["stats"]) if m["stats"] else None,
        meta=json.loads(m["meta"]),
        record_version=m["record_version"],
        attempts=int(m["attempts"]),
    )


def payload_key(rig_id: str, batch_id: str) -> str:
    return f"rigs/{rig_id}/batches/{batch_id}.payload"


def _ack(row: BatchRow) -> dict[str, Any]:
    return {"batch_id": row.id, "rig_id": row.rig_id, "index": row.index, "status": row.status}


def _queued(rig_id: str) -> Any:
    return (
        select(func.count())
        .select_from(batches)
        .where(batches.c.rig_id == rig_id, batches.c.status == "queued")
    )


def _by_idem(conn: Connection, rig_id: str, key: str) -> Row[Any] | None:
    return conn.execute(select(batches).where(batches.c.rig_id == rig_id, batches.c.idem == key)).first()


# the claim of a queue's head: never waiting on a row another transaction holds (PostgreSQL)
def claim_statement(batch_id: str) -> Any:
    return (
        select(batches.c.attempts)
        .where(batches.c.id == batch_id, batches.c.status == "queued")
        .with_for_update(skip_locked=True)
    )


class Queue(Database):
    payload_key = staticmethod(payload_key)

    def read_payload(self, rig_id: str, batch_id: str) -> dict[str, bytes]:
        return unbundle(self.blobs.get(payload_key(rig_id, batch_id)))

    def queued_count(self, rig_id: str) -> int:
        with self.read() as conn:
            return int(conn.execute(_queued(rig_id)).scalar_one())

    def replay(self, rig_id: str, key: str, digest: str) -> BatchRow | None:
        """The batch stored under idempotency ``key`` (None if none); raises
        :class:`IdempotencyConflictError` if its content differs from ``digest``."""
        with self.read() as conn:
            r = _by_idem(conn, rig_id, key)
        if r is None:
            return None
        if r.digest is not None and r.digest != digest:
            raise IdempotencyConflictError(r.id)
        return batch_row(r)

    def add_batch(
        self,
        rig_id: str,
        t: float,
        meta: dict[str, Any],
        files: dict[str, bytes],
        idempotency_key: str | None,
        queue_length: int,
        audit: dict[str, Any] | None = None,
    ) -> tuple[dict[str, Any], bool]:
        """Store a batch durably: payload files (fsynced) first, then its row. Returns the
        acknowledgement and whether it is new (False: the idempotency key was seen before; the
        answer then carries the batch's current status).

        Raises :class:`QueueFullError` (nothing written) when the rig has ``queue_length`` waiting,
        :class:`RigGoneError` when the rig is deleted meanwhile, :class:`IdempotencyConflictError`
        when the key was used for different content, and ``OSError`` when the disk refuses."""
        digest = payload_digest(meta, files)
        if idempotency_key is not None:
            seen = self.replay(rig_id, idempotency_key, digest)
            if seen is not None:
                return _ack(seen), False
        if self.queued_count(rig_id) >= queue_length:  # before writing anything
            raise QueueFullError()
        batch_id = uuid.uuid4().hex
        key = payload_key(rig_id, batch_id)
        try:
            try:
                self.blobs.put(key, bundle(files))
            except FileNotFoundError as exc:  # the rig's folder went with a DELETE
                with self.read() as conn:
                    gone = not rig_exists(conn, rig_id)
                if gone:
                    raise RigGoneError() from exc
                raise
            with self.transaction() as conn:
                if not rig_exists(conn, rig_id, lock=True):
                    raise RigGoneError()
                if idempotency_key is not None:
                    r = _by_idem(conn, rig_id, idempotency_key)
                    if r is not None:
                        self.blobs.delete(key)
                        if r.digest is not None and r.digest != digest:
                            raise IdempotencyConflictError(r.id)
                        return _ack(batch_row(r)), False
                if conn.execute(_queued(rig_id)).scalar_one() >= queue_length:
                    raise QueueFullError()
                idx = conn.execute(
                    select(func.coalesce(func.max(batches.c.idx) + 1, 0)).where(batches.c.rig_id == rig_id)
                ).scalar_one()
                conn.execute(
                    insert(batches).values(
                        id=batch_id,
                        rig_id=rig_id,
                        idx=idx,
                        t=t,
                        status="queued",
                        created=time.time(),
                        meta=json.dumps(meta),
                        idem=idempotency_key,
                        digest=digest,
                    )
                )
                if audit is not None:
                    write_audit(conn, action="batch.submit", rig_id=rig_id, batch_id=batch_id, **audit)
        except RigGoneError:
            # the DELETE's removal of the rig's folder may have raced this payload: remove what is left
            self.blobs.delete_prefix(rig_folder(rig_id))
            raise
        except BaseException as exc:
            self.blobs.delete(key)
            if is_disk_full(exc):
                self.full = (time.time(), f"{type(exc).__name__}: {exc}")
            raise
        self.full = None
        return {"batch_id": batch_id, "rig_id": rig_id, "index": int(idx), "status": "queued"}, True

    def batch(self, rig_id: str, batch_id: str) -> BatchRow | None:
        with self.read() as conn:
            r = conn.execute(
                select(batches).where(batches.c.rig_id == rig_id, batches.c.id == batch_id)
            ).first()
        return batch_row(r) if r is not None else None

    def batches(self, rig_id: str, status: str | None, after: int, limit: int) -> list[BatchRow]:
        q = select(batches).where(batches.c.rig_id == rig_id, batches.c.idx > after)
        if status is not None:
            q = q.where(batches.c.status == status)
        with self.read() as conn:
            return [batch_row(r) for r in conn.execute(q.order_by(batches.c.idx).limit(limit))]

    def next_queued(self, rig_id: str) -> BatchRow | None:
        q = select(batches).where(batches.c.rig_id == rig_id, batches.c.status == "queued")
        with self.read() as conn:
            r = conn.execute(q.order_by(batches.c.idx).limit(1)).first()
        return batch_row(r) if r is not None else None

    def applied_batches(self, rig_id: str) -> list[BatchRow]:
        q = select(batches).where(batches.c.rig_id == rig_id, batches.c.status == "applied")
        with self.read() as conn:
            return [batch_row(r) for r in conn.execute(q.order_by(batches.c.record_version))]

    def rigs_with_queued(self) -> list[str]:
        q = (
            select(batches.c.rig_id)
            .distinct()
            .where(batches.c.status == "queued", batches.c.rig_id.in_(select(rigs.c.id)))
        )
        with self.read() as conn:
            return list(conn.execute(q).scalars())

    def drain_seconds(self, rig_id: str, n: int = 8) -> float | None:
        """Mean seconds between the rig's last ``n`` batch completions (its measured drain rate), or
        the last batch's own time when only one has finished; None before any."""
        q = (
            select(batches.c.applied_at, batches.c.stats)
            .where(batches.c.rig_id == rig_id, batches.c.applied_at.is_not(None))
            .order_by(batches.c.applied_at.desc())
            .limit(n)
        )
        with self.read() as conn:
            rows = conn.execute(q).all()
        if len(rows) >= 2:
            span = float(rows[0].applied_at) - float(rows[-1].applied_at)
            return span / (len(rows) - 1)
        if rows and rows[0].stats:
            seconds = json.loads(rows[0].stats).get("seconds")
            return float(seconds) if isinstance(seconds, int | float) else None
        return None

    def claim(self, row: BatchRow) -> int:
        """Count one more attempt at ``row`` (committed before the attempt starts, so a worker that
        dies in it is counted); returns the attempts made before this one."""
        with self.transaction() as conn:
            got = conn.execute(claim_statement(row.id)).first()
            if got is None:
                return -1
            conn.execute(
                update(batches).where(batches.c.id == row.id).values(attempts=batches.c.attempts + 1)
            )
        return int(got.attempts)

    def note_error(self, row: BatchRow, error: str) -> None:
        """The last attempt's error on a batch that stays queued (visible in the API)."""
        with self.transaction() as conn:
            conn.execute(
                update(batches)
                .where(batches.c.id == row.id, batches.c.status == "queued")
                .values(error=error)
            )

    def note_crash(self, rig_id: str, error: str) -> None:
        """A worker of ``rig_id`` died: note it on the batch it was attempting (the lowest queued one
        with an attempt counted), unless that attempt already left its own error."""
        head = (
            select(batches.c.id)
            .where(batches.c.rig_id == rig_id, batches.c.status == "queued", batches.c.attempts > 0)
            .order_by(batches.c.idx)
            .limit(1)
            .scalar_subquery()
        )
        with self.transaction() as conn:
            conn.execute(
                update(batches).where(batches.c.id == head, batches.c.error.is_(None)).values(error=error)
            )

    def finish_batch(
        self,
        row: BatchRow,
        status: str,
        error: str | None,
        stats: dict[str, Any] | None,
        record_version: int | None,
        calibration: dict[str, Any] | None,
        events: list[dict[str, Any]],
    ) -> None:
        """Mark a batch applied (with its calibration version and events) or failed, atomically."""
        now = time.time()
        with self.transaction() as conn:
            n = conn.execute(
                update(batches)
                .where(batches.c.id == row.id, batches.c.status == "queued")
                .values(
                    status=status,
                    error=error,
                    applied_at=now,
                    stats=json.dumps(stats) if stats is not None else None,
                    record_version=record_version,
                )
            ).rowcount
            if n == 0:  # the rig was deleted meanwhile: nothing to attach a calibration to
                return
            if calibration is not None:
                upsert_calibration(conn, row.rig_id, int(calibration["version"]), row.index, now, calibration)
            found = [(int(ev["batch_index"]), ev["type"], ev["camera"]) for ev in events]
            if status == "failed":
                found.append((row.index, "batch_failed", ""))
            add_events(conn, row.rig_id, found, now)

    def expire_payloads(self, retention_s: float) -> int:
        """Delete the payloads of finished batches older than ``retention_s`` (the record of an
        applied batch is durable before its status is committed, so the payload is not needed)."""
        cutoff = time.time() - retention_s
        q = (
            select(batches.c.id, batches.c.rig_id)
            .where(
                batches.c.status != "queued", batches.c.payload_gone.is_(None), batches.c.applied_at <= cutoff
            )
            .limit(500)
        )
        with self.read() as conn:
            rows = conn.execute(q).all()
        for r in rows:
            self.blobs.delete(payload_key(r.rig_id, r.id))
        if rows:
            with self.transaction() as conn:
                conn.execute(
                    update(batches)
                    .where(batches.c.id.in_([r.id for r in rows]))
                    .values(payload_gone=time.time())
                )
        return len(rows)

    def counts(self) -> dict[str, int]:
        q = select(batches.c.status, func.count().label("n")).group_by(batches.c.status)
        with self.read() as conn:
            return {r.status: int(r.n) for r in conn.execute(q)}

    def attempt_total(self) -> int:
        """Attempts beyond the first, over every stored batch (retries and crashes)."""
        extra = case((batches.c.attempts > 1, batches.c.attempts - 1), else_=0)
        with self.read() as conn:
            return int(conn.execute(select(func.coalesce(func.sum(extra), 0))).scalar_one())

    def remove_orphans(self, min_age_s: float) -> int:
        """Payload files with no batch row that are older than ``min_age_s`` (a crash between
        writing and committing; a younger one may belong to an upload still in flight)."""
        with self.read() as conn:
            known = set(conn.execute(select(batches.c.id)).scalars())
        cutoff = time.time() - min_age_s
        n = 0
        for key, mtime in list(self.blobs.list("rigs")):
            parts = key.split("/")
            if len(parts) != 4 or parts[2] != "batches" or not parts[3].endswith(".payload"):
                continue
            batch_id = parts[3].removesuffix(".payload")
            if batch_id in known or mtime > cutoff:
                continue
            with self.read() as conn:
                there = conn.execute(select(batches.c.id).where(batches.c.id == batch_id)).first()
            if there is None:
                self.blobs.delete(key)
                n += 1
        return n
