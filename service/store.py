"""Durable state: records in SQLite (WAL, synchronous=FULL) under the data directory, payloads and
measurement records as files beside it.

Layout::

    DATA/gmac.sqlite3                      rigs, batches, calibrations, events, keys, audit
    DATA/server.lock                       held by the one server using this directory
    DATA/rigs/<rig_id>/batches/<batch_id>.payload   the uploads as received, in one file
    DATA/rigs/<rig_id>/records/record-<version>.npz   the engine's per-batch measurements
    DATA/rigs/<rig_id>/worker.lock         held by the rig's one worker process

A batch's payload (every image and depth map, bundled in one file: one fsync) is written and
fsynced *before* its row is committed, so a committed (and so acknowledged) batch always has its
payload; a crash between the two leaves only an orphan file, removed at a later start once it is
older than any upload could be (a payload another process is about to commit is never touched).
Once a batch's measurement record is durable its payload is no longer needed and is deleted after
the configured retention.

The database carries its schema version (``PRAGMA user_version``); :data:`MIGRATIONS` brings an
older database forward, step by step, in one transaction each. A database from a newer GMAC is
refused rather than guessed at.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import secrets
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from service.blobs import BlobStore, LocalBlobs

SCHEMA_V1 = """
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

# v2: tenancy (keys, rig owners, audit), attempts per batch, idempotency digests, payload retention
SCHEMA_V2 = """
ALTER TABLE rigs ADD COLUMN tenant TEXT NOT NULL DEFAULT 'default';
ALTER TABLE batches ADD COLUMN attempts INTEGER NOT NULL DEFAULT 0;
ALTER TABLE batches ADD COLUMN digest TEXT;
ALTER TABLE batches ADD COLUMN payload_gone REAL;
CREATE INDEX IF NOT EXISTS events_rig ON events (rig_id);
CREATE INDEX IF NOT EXISTS rigs_tenant ON rigs (tenant, created);
CREATE TABLE IF NOT EXISTS keys (
    id TEXT PRIMARY KEY,
    hash TEXT NOT NULL UNIQUE,
    tenant TEXT NOT NULL,
    role TEXT NOT NULL,
    name TEXT,
    created REAL NOT NULL,
    revoked REAL
);
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    created REAL NOT NULL,
    key_id TEXT NOT NULL,
    tenant TEXT NOT NULL,
    action TEXT NOT NULL,
    rig_id TEXT,
    batch_id TEXT,
    request_id TEXT,
    detail TEXT
);
"""

MIGRATIONS: list[tuple[int, str]] = [(1, SCHEMA_V1), (2, SCHEMA_V2)]
SCHEMA_VERSION = MIGRATIONS[-1][0]
ROLES = ("admin", "write", "read")
KEY_PREFIX = "gmac_"


class QueueFullError(Exception):
    """The rig already has as many batches waiting as the settings allow."""


class RigGoneError(Exception):
    """The rig was deleted while the request was being answered."""


class IdempotencyConflictError(Exception):
    """The idempotency key was used before for a batch with different content."""

    def __init__(self, batch_id: str) -> None:
        super().__init__(batch_id)
        self.batch_id = batch_id


class SchemaError(Exception):
    """The database was written by a newer GMAC (its schema version is unknown here)."""


class DataDirLockedError(Exception):
    """Another server already uses this data directory."""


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


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` says the disk (or a quota, or a file-size limit) is full."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return True
    return isinstance(exc, sqlite3.OperationalError) and "full" in str(exc)


def payload_digest(meta: dict[str, Any], files: dict[str, bytes]) -> str:
    """What an idempotent replay must match: the batch's meta and every file, by name."""
    h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(files):
        h.update(b"\0" + name.encode() + b"\0" + len(files[name]).to_bytes(8, "big"))
        h.update(files[name])
    return h.hexdigest()


class DataDirLock:
    """An exclusive ``flock`` on ``DATA/server.lock`` for as long as a server runs (released by the
    kernel when the process dies, so a kill -9 leaves no stale lock)."""

    def __init__(self, data_dir: Path) -> None:
        self.path = Path(data_dir) / "server.lock"
        self._fh: IO[str] | None = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "a+")  # noqa: SIM115 (held open for the server's life)
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise DataDirLockedError(
                f"data directory {self.path.parent} is in use by another gmac server ({holder}); "
                "one server per data directory"
            ) from exc
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        self._fh = fh

    @property
    def held(self) -> bool:
        return self._fh is not None

    def release(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class Store:
    """One SQLite database (WAL) plus the payloads and records in a blob store (by default the
    data directory itself, :class:`service.blobs.LocalBlobs`). Thread-safe (one connection, a
    lock); every process opens its own ``Store``. :class:`service.pgstore.PgStore` is the same
    interface over PostgreSQL; :func:`service.stores.open_store` picks one by URL."""

    url_scheme = "sqlite"

    def __init__(self, data_dir: Path, blobs: BlobStore | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.blobs: BlobStore = blobs if blobs is not None else LocalBlobs(self.data_dir)
        self.db_path = self.data_dir / "gmac.sqlite3"
        self._lock = threading.RLock()
        self._db = sqlite3.connect(self.db_path, timeout=30.0, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA busy_timeout=30000")
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self.migrate()

    def migrate(self) -> int:
        """Bring the schema to :data:`SCHEMA_VERSION` (each step in its own transaction)."""
        with self._lock:
            while True:
                with self.transaction() as db:
                    version = int(db.execute("PRAGMA user_version").fetchone()[0])
                    if version > SCHEMA_VERSION:
                        raise SchemaError(
                            f"{self.db_path}: schema version {version} is newer than this GMAC's "
                            f"{SCHEMA_VERSION}; upgrade GMAC"
                        )
                    steps = [(v, sql) for v, sql in MIGRATIONS if v > version]
                    if not steps:
                        return version
                    target, sql = steps[0]
                    for statement in sql.split(";"):
                        if statement.strip():
                            db.execute(statement)
                    db.execute(f"PRAGMA user_version = {target}")

    def schema_version(self) -> int:
        return int(self.query("PRAGMA user_version")[0][0])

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

    def writable(self) -> None:
        """Raise unless a write transaction and a file write both go through (for /readyz)."""
        with self.transaction() as db:
            db.execute("PRAGMA user_version")
        probe = ".ready-probe"
        self.blobs.put(probe, b"ok")
        self.blobs.delete(probe)

    @contextmanager
    def lease(self, rig_id: str, give_up: Any = None) -> Iterator[bool]:
        """Hold the rig's one-worker lease for the block (yields False if ``give_up()`` said stop
        first, or the rig is gone): an exclusive ``flock`` on the rig's ``worker.lock``, released by
        the kernel when the holder dies. :class:`service.pgstore.PgStore` uses an advisory lock."""
        folder = self.blobs.local_dir(f"rigs/{rig_id}")
        if folder is None:
            folder = self.data_dir / "rigs" / rig_id
            folder.mkdir(parents=True, exist_ok=True)
        if not folder.is_dir():
            yield False
            return
        with open(folder / "worker.lock", "a+") as lock:
            while True:
                try:
                    fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if give_up is not None and give_up():
                        yield False
                        return
                    time.sleep(0.05)
            yield True

    # ----- paths ------------------------------------------------------------------------------------

    def rig_dir(self, rig_id: str) -> Path:
        return self.data_dir / "rigs" / rig_id

    def payload_path(self, rig_id: str, batch_id: str) -> Path:
        return self.rig_dir(rig_id) / "batches" / f"{batch_id}.payload"

    @staticmethod
    def payload_key(rig_id: str, batch_id: str) -> str:
        return f"rigs/{rig_id}/batches/{batch_id}.payload"

    @staticmethod
    def record_key(rig_id: str, version: int) -> str:
        return f"rigs/{rig_id}/records/record-{version:06d}.npz"

    def read_payload(self, rig_id: str, batch_id: str) -> dict[str, bytes]:
        return unbundle(self.blobs.get(self.payload_key(rig_id, batch_id)))

    def record_path(self, rig_id: str, version: int) -> Path:
        return self.rig_dir(rig_id) / "records" / f"record-{version:06d}.npz"

    def write_record(self, rig_id: str, version: int, data: bytes) -> None:
        """A measurement record, durable when this returns (framed with its format byte)."""
        self.blobs.put(self.record_key(rig_id, version), frame_record(data))

    def read_record(self, rig_id: str, version: int) -> bytes:
        key = self.record_key(rig_id, version)
        return unframe_record(self.blobs.get(key), key)

    # ----- keys and audit ---------------------------------------------------------------------------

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
        with self.transaction() as db:
            db.execute(
                "INSERT INTO keys (id, hash, tenant, role, name, created) VALUES (?, ?, ?, ?, ?, ?)",
                (key_id, hash_key(key), tenant, role, name, now),
            )
        return key, KeyRow(key_id, tenant, role, name, now, None)

    def key_by_secret(self, key: str) -> KeyRow | None:
        rows = self.query("SELECT * FROM keys WHERE hash = ? AND revoked IS NULL", (hash_key(key),))
        return _key_row(rows[0]) if rows else None

    def list_keys(self) -> list[KeyRow]:
        return [_key_row(r) for r in self.query("SELECT * FROM keys ORDER BY created")]

    def active_keys(self) -> int:
        return int(self.query("SELECT COUNT(*) FROM keys WHERE revoked IS NULL")[0][0])

    def revoke_key(self, key_id: str) -> bool:
        with self.transaction() as db:
            n = db.execute(
                "UPDATE keys SET revoked = ? WHERE id = ? AND revoked IS NULL", (time.time(), key_id)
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
        db: sqlite3.Connection | None = None,
    ) -> None:
        args = (time.time(), key_id, tenant, action, rig_id, batch_id, request_id, detail)
        sql = (
            "INSERT INTO audit (created, key_id, tenant, action, rig_id, batch_id, request_id, detail) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)"
        )
        if db is not None:
            db.execute(sql, args)
            return
        with self.transaction() as tx:
            tx.execute(sql, args)

    def audit_log(self, tenant: str | None, after: int, limit: int) -> list[dict[str, Any]]:
        where, args = ("id > ?", (after,)) if tenant is None else ("id > ? AND tenant = ?", (after, tenant))
        rows = self.query(f"SELECT * FROM audit WHERE {where} ORDER BY id LIMIT ?", (*args, limit))
        return [{k: r[k] for k in r.keys()} for r in rows]  # noqa: SIM118 (sqlite3.Row)

    # ----- rigs -------------------------------------------------------------------------------------

    def create_rig(self, config: dict[str, Any], name: str | None, tenant: str = "default") -> str:
        rig_id = uuid.uuid4().hex
        if isinstance(self.blobs, LocalBlobs):
            self.blobs.makedirs(f"rigs/{rig_id}/batches")
            self.blobs.makedirs(f"rigs/{rig_id}/records")
        with self.transaction() as db:
            db.execute(
                "INSERT INTO rigs (id, name, config, created, tenant) VALUES (?, ?, ?, ?, ?)",
                (rig_id, name, json.dumps(config), time.time(), tenant),
            )
        return rig_id

    def rig(self, rig_id: str, tenant: str | None = None) -> dict[str, Any] | None:
        """The rig, if it exists and (with ``tenant``) belongs to that tenant."""
        rows = self.query("SELECT * FROM rigs WHERE id = ?", (rig_id,))
        if not rows or (tenant is not None and rows[0]["tenant"] != tenant):
            return None
        return self._rig_public(rows[0])

    def rigs(self, tenant: str | None = None) -> list[dict[str, Any]]:
        if tenant is None:
            rows = self.query("SELECT * FROM rigs ORDER BY created")
        else:
            rows = self.query("SELECT * FROM rigs WHERE tenant = ? ORDER BY created", (tenant,))
        return [self._rig_public(r) for r in rows]

    def rig_count(self) -> int:
        return int(self.query("SELECT COUNT(*) FROM rigs")[0][0])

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

    def delete_rig(self, rig_id: str, audit: dict[str, Any] | None = None) -> bool:
        """Delete the rig's rows (one transaction; a concurrent upload's commit either lands before
        and is deleted with them, or after and finds no rig), then its files."""
        with self.transaction() as db:
            n = db.execute("DELETE FROM rigs WHERE id = ?", (rig_id,)).rowcount
            db.execute("DELETE FROM batches WHERE rig_id = ?", (rig_id,))
            db.execute("DELETE FROM calibrations WHERE rig_id = ?", (rig_id,))
            db.execute("DELETE FROM events WHERE rig_id = ?", (rig_id,))
            if n and audit is not None:
                self.audit(action="rig.delete", rig_id=rig_id, db=db, **audit)
        self.blobs.delete_prefix(f"rigs/{rig_id}")
        return bool(n)

    def purge_dangling(self) -> int:
        """Rows of rigs that no longer exist (left by a delete racing an upload before v2)."""
        with self.transaction() as db:
            n = 0
            for table in ("batches", "calibrations", "events"):
                n += db.execute(f"DELETE FROM {table} WHERE rig_id NOT IN (SELECT id FROM rigs)").rowcount
        return n

    # ----- batches ----------------------------------------------------------------------------------

    def queued_count(self, rig_id: str) -> int:
        return int(
            self.query("SELECT COUNT(*) FROM batches WHERE rig_id = ? AND status = 'queued'", (rig_id,))[0][0]
        )

    def replay(self, rig_id: str, key: str, digest: str) -> BatchRow | None:
        """The batch stored under idempotency ``key`` (None if none); raises
        :class:`IdempotencyConflictError` if its content differs from ``digest``."""
        rows = self.query("SELECT * FROM batches WHERE rig_id = ? AND idem = ?", (rig_id, key))
        if not rows:
            return None
        row = _batch_row(rows[0])
        if rows[0]["digest"] is not None and rows[0]["digest"] != digest:
            raise IdempotencyConflictError(row.id)
        return row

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
                return self._ack(seen), False
        if self.queued_count(rig_id) >= queue_length:  # before writing anything
            raise QueueFullError()
        batch_id = uuid.uuid4().hex
        key = self.payload_key(rig_id, batch_id)
        try:
            try:
                self.blobs.put(key, bundle(files))
            except FileNotFoundError as exc:  # the rig's folder went with a DELETE
                if self.rig_config(rig_id) is None:
                    raise RigGoneError() from exc
                raise
            with self.transaction() as db:
                if db.execute("SELECT 1 FROM rigs WHERE id = ?", (rig_id,)).fetchone() is None:
                    raise RigGoneError()
                if idempotency_key is not None:
                    row = db.execute(
                        "SELECT * FROM batches WHERE rig_id = ? AND idem = ?", (rig_id, idempotency_key)
                    ).fetchone()
                    if row is not None:
                        self.blobs.delete(key)
                        if row["digest"] is not None and row["digest"] != digest:
                            raise IdempotencyConflictError(row["id"])
                        return self._ack(_batch_row(row)), False
                queued = db.execute(
                    "SELECT COUNT(*) FROM batches WHERE rig_id = ? AND status = 'queued'", (rig_id,)
                ).fetchone()[0]
                if queued >= queue_length:
                    raise QueueFullError()
                idx = db.execute(
                    "SELECT COALESCE(MAX(idx) + 1, 0) FROM batches WHERE rig_id = ?", (rig_id,)
                ).fetchone()[0]
                db.execute(
                    "INSERT INTO batches (id, rig_id, idx, t, status, created, meta, idem, digest) "
                    "VALUES (?, ?, ?, ?, 'queued', ?, ?, ?, ?)",
                    (batch_id, rig_id, idx, t, time.time(), json.dumps(meta), idempotency_key, digest),
                )
                if audit is not None:
                    self.audit(action="batch.submit", rig_id=rig_id, batch_id=batch_id, db=db, **audit)
        except BaseException:
            self.blobs.delete(key)
            raise
        return {"batch_id": batch_id, "rig_id": rig_id, "index": int(idx), "status": "queued"}, True

    @staticmethod
    def _ack(row: BatchRow) -> dict[str, Any]:
        return {"batch_id": row.id, "rig_id": row.rig_id, "index": row.index, "status": row.status}

    def batch(self, rig_id: str, batch_id: str) -> BatchRow | None:
        rows = self.query("SELECT * FROM batches WHERE rig_id = ? AND id = ?", (rig_id, batch_id))
        return _batch_row(rows[0]) if rows else None

    def batches(self, rig_id: str, status: str | None, after: int, limit: int) -> list[BatchRow]:
        sql = "SELECT * FROM batches WHERE rig_id = ? AND idx > ?"
        args: tuple[Any, ...] = (rig_id, after)
        if status is not None:
            sql += " AND status = ?"
            args += (status,)
        rows = self.query(sql + " ORDER BY idx LIMIT ?", (*args, limit))
        return [_batch_row(r) for r in rows]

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
            r["rig_id"]
            for r in self.query(
                "SELECT DISTINCT rig_id FROM batches WHERE status = 'queued' "
                "AND rig_id IN (SELECT id FROM rigs)"
            )
        ]

    def drain_seconds(self, rig_id: str, n: int = 8) -> float | None:
        """Mean seconds between the rig's last ``n`` batch completions (its measured drain rate), or
        the last batch's own time when only one has finished; None before any."""
        rows = self.query(
            "SELECT applied_at, stats FROM batches WHERE rig_id = ? AND applied_at IS NOT NULL "
            "ORDER BY applied_at DESC LIMIT ?",
            (rig_id, n),
        )
        if len(rows) >= 2:
            span = float(rows[0]["applied_at"]) - float(rows[-1]["applied_at"])
            return span / (len(rows) - 1)
        if rows and rows[0]["stats"]:
            seconds = json.loads(rows[0]["stats"]).get("seconds")
            return float(seconds) if isinstance(seconds, int | float) else None
        return None

    def claim(self, row: BatchRow) -> int:
        """Count one more attempt at ``row`` (committed before the attempt starts, so a worker that
        dies in it is counted); returns the attempts made before this one."""
        with self.transaction() as db:
            got = db.execute(
                "SELECT attempts FROM batches WHERE id = ? AND status = 'queued'", (row.id,)
            ).fetchone()
            if got is None:
                return -1
            db.execute("UPDATE batches SET attempts = attempts + 1 WHERE id = ?", (row.id,))
        return int(got[0])

    def note_error(self, row: BatchRow, error: str) -> None:
        """The last attempt's error on a batch that stays queued (visible in the API)."""
        with self.transaction() as db:
            db.execute("UPDATE batches SET error = ? WHERE id = ? AND status = 'queued'", (error, row.id))

    def note_crash(self, rig_id: str, error: str) -> None:
        """A worker of ``rig_id`` died: note it on the batch it was attempting (the lowest queued one
        with an attempt counted), unless that attempt already left its own error."""
        with self.transaction() as db:
            db.execute(
                "UPDATE batches SET error = ? WHERE id = (SELECT id FROM batches WHERE rig_id = ? AND "
                "status = 'queued' AND attempts > 0 ORDER BY idx LIMIT 1) AND error IS NULL",
                (error, rig_id),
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
        with self.transaction() as db:
            n = db.execute(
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
            ).rowcount
            if n == 0:  # the rig was deleted meanwhile: nothing to attach a calibration to
                return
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
            if status == "failed":
                db.execute(
                    "INSERT INTO events (rig_id, batch_idx, type, camera, created) VALUES (?, ?, ?, ?, ?)",
                    (row.rig_id, row.index, "batch_failed", "", now),
                )

    def expire_payloads(self, retention_s: float) -> int:
        """Delete the payloads of finished batches older than ``retention_s`` (the record of an
        applied batch is durable before its status is committed, so the payload is not needed)."""
        cutoff = time.time() - retention_s
        rows = self.query(
            "SELECT id, rig_id FROM batches WHERE status != 'queued' AND payload_gone IS NULL "
            "AND applied_at <= ? LIMIT 500",
            (cutoff,),
        )
        for r in rows:
            self.blobs.delete(self.payload_key(r["rig_id"], r["id"]))
        if rows:
            with self.transaction() as db:
                db.executemany(
                    "UPDATE batches SET payload_gone = ? WHERE id = ?", [(time.time(), r["id"]) for r in rows]
                )
        return len(rows)

    # ----- calibrations and events --------------------------------------------------------------

    def calibration(self, rig_id: str) -> dict[str, Any] | None:
        rows = self.query(
            "SELECT doc FROM calibrations WHERE rig_id = ? ORDER BY version DESC LIMIT 1", (rig_id,)
        )
        return json.loads(rows[0]["doc"]) if rows else None

    def history(self, rig_id: str, after: int = 0, limit: int = 1_000_000) -> list[dict[str, Any]]:
        out = []
        for r in self.query(
            "SELECT * FROM calibrations WHERE rig_id = ? AND version > ? ORDER BY version LIMIT ?",
            (rig_id, after, limit),
        ):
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

    def events(self, rig_id: str, after: int = 0, limit: int = 1_000_000) -> list[dict[str, Any]]:
        """The rig's events in order; ``id`` is the cursor for ``after``."""
        return [
            {
                "id": r["rowid"],
                "type": r["type"],
                "camera": r["camera"] or None,
                "batch": r["batch_idx"],
                "created": r["created"],
            }
            for r in self.query(
                "SELECT rowid, * FROM events WHERE rig_id = ? AND rowid > ? ORDER BY rowid LIMIT ?",
                (rig_id, after, limit),
            )
        ]

    def moves(self, rig_id: str) -> list[dict[str, Any]]:
        """The rig's camera_moved events (what the calibration document carries)."""
        return [e for e in self.events(rig_id) if e["type"] == "camera_moved"]

    def counts(self) -> dict[str, int]:
        return {
            r["status"]: r["n"]
            for r in self.query("SELECT status, COUNT(*) AS n FROM batches GROUP BY status")
        }

    def attempt_total(self) -> int:
        """Attempts beyond the first, over every stored batch (retries and crashes)."""
        return int(self.query("SELECT COALESCE(SUM(MAX(attempts - 1, 0)), 0) FROM batches")[0][0])

    def remove_orphans(self, min_age_s: float) -> int:
        """Payload files with no batch row that are older than ``min_age_s`` (a crash between
        writing and committing; a younger one may belong to an upload still in flight)."""
        known = {r["id"] for r in self.query("SELECT id FROM batches")}
        cutoff = time.time() - min_age_s
        n = 0
        for key, mtime in list(self.blobs.list("rigs")):
            parts = key.split("/")
            if len(parts) != 4 or parts[2] != "batches" or not parts[3].endswith(".payload"):
                continue
            batch_id = parts[3].removesuffix(".payload")
            if batch_id in known or mtime > cutoff:
                continue
            if not self.query("SELECT 1 FROM batches WHERE id = ?", (batch_id,)):
                self.blobs.delete(key)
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


RECORD_MAGIC = b"GMACREC"
RECORD_FORMAT = 1


def frame_record(data: bytes) -> bytes:
    """A measurement record file: ``GMACREC`` + one format-version byte + the engine's bytes, so a
    later GMAC can tell which layout it reads."""
    return RECORD_MAGIC + bytes([RECORD_FORMAT]) + data


def unframe_record(data: bytes, where: str) -> bytes:
    """The engine's bytes of a record file (files from before the format byte are read as they are)."""
    if not data.startswith(RECORD_MAGIC):
        return data
    version = data[len(RECORD_MAGIC)] if len(data) > len(RECORD_MAGIC) else -1
    if version != RECORD_FORMAT:
        raise ValueError(f"{where}: record format {version} unknown (this GMAC reads {RECORD_FORMAT})")
    return data[len(RECORD_MAGIC) + 1 :]


def _key_row(r: sqlite3.Row) -> KeyRow:
    return KeyRow(r["id"], r["tenant"], r["role"], r["name"], float(r["created"]), r["revoked"])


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
        attempts=int(r["attempts"]),
    )
