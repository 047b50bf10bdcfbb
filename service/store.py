"""Durable state: records in SQLite (WAL, synchronous=FULL) under the data directory, payloads and
measurement records as files beside it.

Layout::

    DATA/gmac.sqlite3                      rigs, batches, calibrations, events
    DATA/rigs/<rig_id>/batches/<batch_id>.payload   the uploads as received, in one file
    DATA/rigs/<rig_id>/records/record-<version>.npz   the engine's per-batch measurements
    DATA/rigs/<rig_id>/worker.lock         held by the rig's one worker process

A batch's payload (every image and depth map, bundled in one file: one fsync) is written and
fsynced *before* its row is committed, so a committed (and so acknowledged) batch always has its
payload; a crash between the two leaves only an orphan file, removed at the next start.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS rigs (
    id TEXT PRIMARY KEY,
    name TEXT,
    config TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS batches (
    id TEXT PRIMARY KEY,
    rig_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    t REAL NOT NULL,
    status TEXT NOT NULL,
    error TEXT,
    created REAL NOT NULL,
    applied_at REAL,
    stats TEXT,
    meta TEXT NOT NULL,
    idem TEXT,
    record_version INTEGER,
    UNIQUE (rig_id, idx),
    UNIQUE (rig_id, idem)
);
CREATE INDEX IF NOT EXISTS batches_queue ON batches (rig_id, status, idx);
CREATE TABLE IF NOT EXISTS calibrations (
    rig_id TEXT NOT NULL,
    version INTEGER NOT NULL,
    batch_idx INTEGER NOT NULL,
    created REAL NOT NULL,
    doc TEXT NOT NULL,
    PRIMARY KEY (rig_id, version)
);
CREATE TABLE IF NOT EXISTS events (
    rig_id TEXT NOT NULL,
    batch_idx INTEGER NOT NULL,
    type TEXT NOT NULL,
    camera TEXT NOT NULL,
    created REAL NOT NULL
);
"""


class QueueFullError(Exception):
    """The rig already has as many batches waiting as the settings allow."""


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

    def public(self) -> dict[str, Any]:
        return {
            "batch_id": self.id,
            "rig_id": self.rig_id,
            "index": self.index,
            "t": self.t,
            "status": self.status,
            "error": self.error,
            "created": self.created,
            "applied_at": self.applied_at,
            "stats": self.stats,
        }


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_durably(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and fsync it (the caller fsyncs the folder)."""
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


class Store:
    """One SQLite database (WAL) plus the payload folders. Thread-safe (one connection, a lock);
    every process opens its own ``Store``."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.db_path = self.data_dir / "gmac.sqlite3"
        self._lock = threading.RLock()
        self._db = sqlite3.connect(self.db_path, timeout=30.0, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA busy_timeout=30000")
        with self._lock:
            self._db.executescript(SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` (rolled back on error): writers are serialized."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def query(self, sql: str, args: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return list(self._db.execute(sql, args).fetchall())

    # ----- paths ------------------------------------------------------------------------------------

    def rig_dir(self, rig_id: str) -> Path:
        return self.data_dir / "rigs" / rig_id

    def payload_path(self, rig_id: str, batch_id: str) -> Path:
        return self.rig_dir(rig_id) / "batches" / f"{batch_id}.payload"

    def read_payload(self, rig_id: str, batch_id: str) -> dict[str, bytes]:
        return unbundle(self.payload_path(rig_id, batch_id).read_bytes())

    def record_path(self, rig_id: str, version: int) -> Path:
        return self.rig_dir(rig_id) / "records" / f"record-{version:06d}.npz"

    # ----- rigs -------------------------------------------------------------------------------------

    def create_rig(self, config: dict[str, Any], name: str | None) -> str:
        rig_id = uuid.uuid4().hex
        (self.rig_dir(rig_id) / "batches").mkdir(parents=True)
        (self.rig_dir(rig_id) / "records").mkdir()
        with self.transaction() as db:
            db.execute(
                "INSERT INTO rigs (id, name, config, created) VALUES (?, ?, ?, ?)",
                (rig_id, name, json.dumps(config), time.time()),
            )
        return rig_id

    def rig(self, rig_id: str) -> dict[str, Any] | None:
        rows = self.query("SELECT * FROM rigs WHERE id = ?", (rig_id,))
        return self._rig_public(rows[0]) if rows else None

    def rigs(self) -> list[dict[str, Any]]:
        return [self._rig_public(r) for r in self.query("SELECT * FROM rigs ORDER BY created")]

    def rig_config(self, rig_id: str) -> dict[str, Any] | None:
        rows = self.query("SELECT config FROM rigs WHERE id = ?", (rig_id,))
        return json.loads(rows[0]["config"]) if rows else None

    def _rig_public(self, row: sqlite3.Row) -> dict[str, Any]:
        config = json.loads(row["config"])
        counts = {
            r["status"]: r["n"]
            for r in self.query(
                "SELECT status, COUNT(*) AS n FROM batches WHERE rig_id = ? GROUP BY status", (row["id"],)
            )
        }
        version = self.query("SELECT MAX(version) AS v FROM calibrations WHERE rig_id = ?", (row["id"],))[0][
            "v"
        ]
        return {
            "id": row["id"],
            "name": row["name"],
            "cameras": config["cameras"],
            "reference": config["reference"],
            "prior": config["prior"],
            "created": row["created"],
            "batches": sum(counts.values()),
            "applied": counts.get("applied", 0),
            "failed": counts.get("failed", 0),
            "queued": counts.get("queued", 0),
            "version": int(version or 0),
        }

    def delete_rig(self, rig_id: str) -> bool:
        with self.transaction() as db:
            n = db.execute("DELETE FROM rigs WHERE id = ?", (rig_id,)).rowcount
            db.execute("DELETE FROM batches WHERE rig_id = ?", (rig_id,))
            db.execute("DELETE FROM calibrations WHERE rig_id = ?", (rig_id,))
            db.execute("DELETE FROM events WHERE rig_id = ?", (rig_id,))
        shutil.rmtree(self.rig_dir(rig_id), ignore_errors=True)
        return bool(n)

    # ----- batches ----------------------------------------------------------------------------------

    def add_batch(
        self,
        rig_id: str,
        t: float,
        meta: dict[str, Any],
        files: dict[str, bytes],
        idempotency_key: str | None,
        queue_length: int,
    ) -> tuple[dict[str, Any], bool]:
        """Store a batch durably: payload files (fsynced) first, then its row. Returns the
        acknowledgement and whether it is new (False: the idempotency key was seen before).
        Raises :class:`QueueFullError` (nothing stored) when the rig has ``queue_length`` waiting."""
        if idempotency_key is not None:
            seen = self._by_key(rig_id, idempotency_key)
            if seen is not None:
                return seen, False
        batch_id = uuid.uuid4().hex
        path = self.payload_path(rig_id, batch_id)
        try:
            write_durably(path, bundle(files))
            _fsync_dir(path.parent)
            with self.transaction() as db:
                if idempotency_key is not None:
                    row = db.execute(
                        "SELECT id, idx FROM batches WHERE rig_id = ? AND idem = ?", (rig_id, idempotency_key)
                    ).fetchone()
                    if row is not None:
                        path.unlink(missing_ok=True)
                        return self._ack(rig_id, row["id"], row["idx"]), False
                queued = db.execute(
                    "SELECT COUNT(*) FROM batches WHERE rig_id = ? AND status = 'queued'", (rig_id,)
                ).fetchone()[0]
                if queued >= queue_length:
                    raise QueueFullError()
                idx = db.execute(
                    "SELECT COALESCE(MAX(idx) + 1, 0) FROM batches WHERE rig_id = ?", (rig_id,)
                ).fetchone()[0]
                db.execute(
                    "INSERT INTO batches (id, rig_id, idx, t, status, created, meta, idem) "
                    "VALUES (?, ?, ?, ?, 'queued', ?, ?, ?)",
                    (batch_id, rig_id, idx, t, time.time(), json.dumps(meta), idempotency_key),
                )
        except BaseException:
            path.unlink(missing_ok=True)
            raise
        return self._ack(rig_id, batch_id, idx), True

    def _by_key(self, rig_id: str, key: str) -> dict[str, Any] | None:
        rows = self.query("SELECT id, idx FROM batches WHERE rig_id = ? AND idem = ?", (rig_id, key))
        return self._ack(rig_id, rows[0]["id"], rows[0]["idx"]) if rows else None

    @staticmethod
    def _ack(rig_id: str, batch_id: str, idx: int) -> dict[str, Any]:
        return {"batch_id": batch_id, "rig_id": rig_id, "index": int(idx), "status": "queued"}

    def batch(self, rig_id: str, batch_id: str) -> BatchRow | None:
        rows = self.query("SELECT * FROM batches WHERE rig_id = ? AND id = ?", (rig_id, batch_id))
        return _batch_row(rows[0]) if rows else None

    def next_queued(self, rig_id: str) -> BatchRow | None:
        rows = self.query(
            "SELECT * FROM batches WHERE rig_id = ? AND status = 'queued' ORDER BY idx LIMIT 1", (rig_id,)
        )
        return _batch_row(rows[0]) if rows else None

    def applied_batches(self, rig_id: str) -> list[BatchRow]:
        rows = self.query(
            "SELECT * FROM batches WHERE rig_id = ? AND status = 'applied' ORDER BY record_version", (rig_id,)
        )
        return [_batch_row(r) for r in rows]

    def rigs_with_queued(self) -> list[str]:
        return [
            r["rig_id"] for r in self.query("SELECT DISTINCT rig_id FROM batches WHERE status = 'queued'")
        ]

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
        with self.transaction() as db:
            db.execute(
                "UPDATE batches SET status = ?, error = ?, applied_at = ?, stats = ?, record_version = ? "
                "WHERE id = ? AND status = 'queued'",
                (
                    status,
                    error,
                    now,
                    json.dumps(stats) if stats is not None else None,
                    record_version,
                    row.id,
                ),
            )
            if calibration is not None:
                db.execute(
                    "INSERT OR REPLACE INTO calibrations (rig_id, version, batch_idx, created, doc) "
                    "VALUES (?, ?, ?, ?, ?)",
                    (row.rig_id, int(calibration["version"]), row.index, now, json.dumps(calibration)),
                )
            for ev in events:
                db.execute(
                    "INSERT INTO events (rig_id, batch_idx, type, camera, created) VALUES (?, ?, ?, ?, ?)",
                    (row.rig_id, int(ev["batch_index"]), ev["type"], ev["camera"], now),
                )

    # ----- calibrations and events --------------------------------------------------------------

    def calibration(self, rig_id: str) -> dict[str, Any] | None:
        rows = self.query(
            "SELECT doc FROM calibrations WHERE rig_id = ? ORDER BY version DESC LIMIT 1", (rig_id,)
        )
        return json.loads(rows[0]["doc"]) if rows else None

    def history(self, rig_id: str) -> list[dict[str, Any]]:
        out = []
        for r in self.query("SELECT * FROM calibrations WHERE rig_id = ? ORDER BY version", (rig_id,)):
            doc = json.loads(r["doc"])
            out.append(
                {
                    "version": r["version"],
                    "batch_index": r["batch_idx"],
                    "created": r["created"],
                    "cameras": {
                        cid: {k: cam[k] for k in ("T_ref_cam", "sigma_rot_deg", "sigma_trans_m")}
                        for cid, cam in doc["cameras"].items()
                    },
                }
            )
        return out

    def events(self, rig_id: str) -> list[dict[str, Any]]:
        return [
            {"type": r["type"], "camera": r["camera"], "batch": r["batch_idx"], "created": r["created"]}
            for r in self.query("SELECT * FROM events WHERE rig_id = ? ORDER BY rowid", (rig_id,))
        ]

    def counts(self) -> dict[str, int]:
        return {
            r["status"]: r["n"]
            for r in self.query("SELECT status, COUNT(*) AS n FROM batches GROUP BY status")
        }

    def remove_orphans(self) -> int:
        """Payload files with no batch row (a crash between writing and committing)."""
        known = {r["id"] for r in self.query("SELECT id FROM batches")}
        n = 0
        for rig in (self.data_dir / "rigs").glob("*"):
            for path in (rig / "batches").glob("*.payload"):
                if path.stem not in known:
                    path.unlink(missing_ok=True)
                    n += 1
        return n


BUNDLE_MAGIC = b"GMACPAY1"


def bundle(files: dict[str, bytes]) -> bytes:
    """Several named blobs in one: magic, header length, a JSON header {name: [offset, size]}."""
    header: dict[str, list[int]] = {}
    offset = 0
    for name, data in files.items():
        header[name] = [offset, len(data)]
        offset += len(data)
    head = json.dumps(header).encode()
    return b"".join([BUNDLE_MAGIC, len(head).to_bytes(4, "big"), head, *files.values()])


def unbundle(data: bytes) -> dict[str, bytes]:
    if not data.startswith(BUNDLE_MAGIC):
        raise ValueError("payload: not a GMAC payload bundle")
    n = int.from_bytes(data[8:12], "big")
    header = json.loads(data[12 : 12 + n])
    base = 12 + n
    return {name: data[base + off : base + off + size] for name, (off, size) in header.items()}


def _batch_row(r: sqlite3.Row) -> BatchRow:
    return BatchRow(
        id=r["id"],
        rig_id=r["rig_id"],
        index=int(r["idx"]),
        t=float(r["t"]),
        status=r["status"],
        error=r["error"],
        created=float(r["created"]),
        applied_at=r["applied_at"],
        stats=json.loads(r["stats"]) if r["stats"] else None,
        meta=json.loads(r["meta"]),
        record_version=r["record_version"],
    )
