"""The store over PostgreSQL (psycopg 3), for several API processes and workers on many machines.

:class:`PgStore` is :class:`service.store.Store` with the connection underneath swapped: every
query of the SQLite store runs here too, rewritten where the dialects differ (:func:`pg_sql`:
``?`` placeholders, ``rowid``, ``INSERT OR REPLACE``, two-argument ``MAX``), so the two stores
cannot drift apart in what they store or answer. The schema is the SQLite store's, migration by
migration (:data:`PG_MIGRATIONS` is :data:`service.store.MIGRATIONS` translated), and carries the
same :data:`service.store.SCHEMA_VERSION` in the table ``gmac_schema``.

What changes with many writers (SQLite serializes them all with ``BEGIN IMMEDIATE``):

- a batch's index is allocated under a row lock on its rig (``SELECT ... FOR UPDATE``), so two API
  replicas accepting batches for one rig give them distinct, increasing indexes in commit order;
- the queue's head is claimed with ``SELECT ... FOR UPDATE SKIP LOCKED`` (a worker never waits on a
  row another transaction holds; it looks again);
- one worker per rig is held by a session-level advisory lock (:meth:`PgStore.lease`), released by
  the server when the holder's connection goes, as the SQLite store's ``flock`` is by the kernel.

Payloads and records go to the blob store (a shared directory or fsspec URL), never the database.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Any

from service.blobs import BlobStore, LocalBlobs
from service.store import MIGRATIONS, SCHEMA_VERSION, SchemaError, Store


def _pg_ddl(sql: str) -> str:
    """A migration of the SQLite store in PostgreSQL's dialect (times as float8, not float4)."""
    sql = sql.replace("id INTEGER PRIMARY KEY AUTOINCREMENT", "id BIGSERIAL PRIMARY KEY")
    events = "CREATE TABLE IF NOT EXISTS events (\n"
    sql = sql.replace(events, events + "    id BIGSERIAL PRIMARY KEY,\n")
    return re.sub(r"\bREAL\b", "DOUBLE PRECISION", sql)


PG_MIGRATIONS: list[tuple[int, str]] = [(v, _pg_ddl(sql)) for v, sql in MIGRATIONS]

# exact phrases of the SQLite store's queries and what they become here
_REWRITES: list[tuple[str, str]] = [
    (
        "SELECT rowid, * FROM events WHERE rig_id = ? AND rowid > ? ORDER BY rowid LIMIT ?",
        "SELECT id AS rowid, * FROM events WHERE rig_id = ? AND id > ? ORDER BY id LIMIT ?",
    ),
    (
        "INSERT OR REPLACE INTO calibrations (rig_id, version, batch_idx, created, doc) "
        "VALUES (?, ?, ?, ?, ?)",
        "INSERT INTO calibrations (rig_id, version, batch_idx, created, doc) VALUES (?, ?, ?, ?, ?) "
        "ON CONFLICT (rig_id, version) DO UPDATE SET batch_idx = EXCLUDED.batch_idx, "
        "created = EXCLUDED.created, doc = EXCLUDED.doc",
    ),
    ("MAX(attempts - 1, 0)", "GREATEST(attempts - 1, 0)"),
    # add_batch: the rig's row lock orders index allocation between API replicas
    ("SELECT 1 FROM rigs WHERE id = ?", "SELECT 1 FROM rigs WHERE id = ? FOR UPDATE"),
    # claim: the queue's head, never waiting on a row another transaction holds
    (
        "SELECT attempts FROM batches WHERE id = ? AND status = 'queued'",
        "SELECT attempts FROM batches WHERE id = ? AND status = 'queued' FOR UPDATE SKIP LOCKED",
    ),
]


@lru_cache(maxsize=512)
def pg_sql(sql: str) -> str:
    """The SQLite store's ``sql`` in PostgreSQL's dialect."""
    for old, new in _REWRITES:
        if old in sql:
            sql = sql.replace(old, new)
    if "PRAGMA" in sql:
        raise ValueError(f"pg_sql: SQLite-only statement: {sql}")
    return sql.replace("?", "%s")


class Row(dict[str, Any]):
    """A result row read by name (``r["id"]``) or position (``r[0]``), like ``sqlite3.Row``."""

    def __init__(self, names: Sequence[str], values: Sequence[Any]) -> None:
        super().__init__(zip(names, values, strict=True))
        self._values = tuple(values)

    def __getitem__(self, key: Any) -> Any:
        if isinstance(key, int):
            return self._values[key]
        return super().__getitem__(key)


def _row_factory(cursor: Any) -> Callable[[Sequence[Any]], Row]:
    names = [d.name for d in (cursor.description or [])]
    return lambda values: Row(names, values)


class _Conn:
    """The few calls the SQLite store makes on its connection, on a psycopg one."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn

    def execute(self, sql: str, args: Sequence[Any] = ()) -> Any:
        return self.conn.execute(pg_sql(sql), tuple(args))

    def executemany(self, sql: str, rows: Sequence[Sequence[Any]]) -> None:
        with self.conn.cursor() as cur:
            cur.executemany(pg_sql(sql), [tuple(r) for r in rows])


class PgStore(Store):
    """The store on a PostgreSQL database (``postgresql://user@host:port/db``) with blobs in
    ``blobs`` (default: ``data_dir``, which must then be shared by every machine that runs a worker
    or an API process)."""

    url_scheme = "postgresql"

    def __init__(self, url: str, blobs: BlobStore | None = None, data_dir: Path | None = None) -> None:
        import psycopg

        self._psycopg = psycopg
        self.url = url
        self.data_dir = Path(data_dir) if data_dir is not None else Path("gmac-data")
        self.blobs = blobs if blobs is not None else LocalBlobs(self.data_dir)
        if isinstance(self.blobs, LocalBlobs):
            self.data_dir = self.blobs.root
        self.db_path = Path(url)  # for messages only
        self._lock = threading.RLock()
        self._conn = self._connect()
        self.migrate()

    def _connect(self) -> Any:
        conn = self._psycopg.connect(self.url, autocommit=True, row_factory=_row_factory, connect_timeout=10)
        return conn

    def _live(self) -> Any:
        """The connection, reopened if the server dropped it (a restart, a failover)."""
        if self._conn.closed or self._conn.broken:
            self._conn = self._connect()
        return self._conn

    def migrate(self) -> int:
        with self._lock:
            while True:
                with self.transaction() as db:
                    db.conn.execute("SELECT pg_advisory_xact_lock(7411001)")  # one migrator at a time
                    db.conn.execute("CREATE TABLE IF NOT EXISTS gmac_schema (version INTEGER NOT NULL)")
                    got = db.conn.execute("SELECT version FROM gmac_schema").fetchone()
                    if got is None:
                        db.conn.execute("INSERT INTO gmac_schema (version) VALUES (0)")
                    version = int(got[0]) if got is not None else 0
                    if version > SCHEMA_VERSION:
                        raise SchemaError(
                            f"{self.url}: schema version {version} is newer than this GMAC's "
                            f"{SCHEMA_VERSION}; upgrade GMAC"
                        )
                    steps = [(v, sql) for v, sql in PG_MIGRATIONS if v > version]
                    if not steps:
                        return version
                    target, sql = steps[0]
                    for statement in sql.split(";"):
                        if statement.strip():
                            db.conn.execute(statement)
                    db.conn.execute("UPDATE gmac_schema SET version = %s", (target,))

    def schema_version(self) -> int:
        with self._lock:
            return int(self._live().execute("SELECT version FROM gmac_schema").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    @contextmanager
    def transaction(self) -> Iterator[Any]:
        with self._lock:
            conn = self._live()
            with conn.transaction():
                yield _Conn(conn)

    def query(self, sql: str, args: tuple[Any, ...] = ()) -> list[Any]:
        with self._lock:
            return list(self._live().execute(pg_sql(sql), args).fetchall())

    def writable(self) -> None:
        with self.transaction() as db:
            db.conn.execute("SELECT version FROM gmac_schema FOR UPDATE")
        probe = f".ready-probe-{time.time_ns()}"
        self.blobs.put(probe, b"ok")
        self.blobs.delete(probe)

    @contextmanager
    def lease(self, rig_id: str, give_up: Any = None) -> Iterator[bool]:
        """The rig's one-worker lease: a session-level advisory lock on a connection of its own
        (the server releases it when that connection closes, the holder's death included)."""
        conn = self._psycopg.connect(self.url, autocommit=True, connect_timeout=10)
        try:
            while True:
                sql = "SELECT pg_try_advisory_lock(hashtextextended(%s, 0))"
                got = conn.execute(sql, (rig_id,)).fetchone()
                if got is not None and got[0]:
                    break
                if give_up is not None and give_up():
                    yield False
                    return
                time.sleep(0.05)
            yield True
        finally:
            conn.close()
