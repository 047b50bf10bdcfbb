"""The database under the store: one SQLAlchemy engine for SQLite or PostgreSQL (psycopg 3), and
the two kinds of transaction every query runs in.

SQLite: WAL, ``synchronous=FULL``, a 30 s busy timeout; the driver's own transaction handling is
off and the store says ``BEGIN IMMEDIATE`` for a write (writers are serialized, so a read-then-write
sees no other writer in between) and a deferred ``BEGIN`` for a read (never waits on a writer).
PostgreSQL: a pool with a liveness check before each use (a connection dropped by a restart or a
failover is replaced); rows a write must own are locked with ``SELECT ... FOR UPDATE``.

A database's operational failure (full, gone, locked too long) comes out as
:class:`service.store.errors.StorageError`, an ``OSError``, like a blob store's.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.exc import OperationalError

from service.blobs import BlobStore, LocalBlobs
from service.store.errors import storage_error
from service.store.schema import upgrade

PG_SCHEMES = ("postgresql://", "postgres://", "postgresql+psycopg://")
SQLITE_FILE = "gmac.sqlite3"
BUSY_TIMEOUT_S = 30.0


def pg_url(url: str) -> str:
    """A PostgreSQL URL for SQLAlchemy with the psycopg 3 driver."""
    for scheme in PG_SCHEMES:
        if url.startswith(scheme):
            return "postgresql+psycopg://" + url.removeprefix(scheme)
    raise ValueError(f"store: {url}: not a postgresql:// URL")


def sqlite_engine(path: Path) -> Engine:
    engine = create_engine(
        f"sqlite:///{path}",
        connect_args={"timeout": BUSY_TIMEOUT_S, "check_same_thread": False},
    )

    @event.listens_for(engine, "connect")
    def _connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # the store says BEGIN itself
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout={int(BUSY_TIMEOUT_S * 1000)}")
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=FULL")
        cur.close()

    @event.listens_for(engine, "begin")
    def _begin(conn: Connection) -> None:
        write = conn.get_execution_options().get("gmac_write", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")

    return engine


def pg_engine(url: str) -> Engine:
    return create_engine(pg_url(url), pool_pre_ping=True, connect_args={"connect_timeout": 10})


class Database:
    """The engine, where it lives (for messages), and its transactions."""

    def __init__(self, url: str, blobs: BlobStore | None, data_dir: Path | None) -> None:
        """``url``: ``postgresql://...`` or a SQLite data directory; ``blobs`` default to the SQLite
        data directory (or ``data_dir``, default ``gmac-data``, for PostgreSQL)."""
        if url.startswith(PG_SCHEMES):
            self.data_dir = Path(data_dir) if data_dir is not None else Path("gmac-data")
            self.blobs: BlobStore = blobs if blobs is not None else LocalBlobs(self.data_dir)
            if isinstance(self.blobs, LocalBlobs):
                self.data_dir = self.blobs.root
            self.where = url.split("@")[-1]  # no password in messages
            self.engine = pg_engine(url)
        else:
            self.data_dir = Path(url)
            self.data_dir.mkdir(parents=True, exist_ok=True)
            self.blobs = blobs if blobs is not None else LocalBlobs(self.data_dir)
            self.where = str(self.data_dir / SQLITE_FILE)
            self.engine = sqlite_engine(self.data_dir / SQLITE_FILE)
        self.dialect = self.engine.dialect.name
        # (when, why) of the last upload refused by a full disk or database, until one is stored
        self.full: tuple[float, str] | None = None
        self.revision = self.migrate()

    def migrate(self) -> str:
        """Bring the schema to the newest revision (one transaction); returns it."""
        with self.transaction() as conn:
            return upgrade(conn, self.where)

    def schema_revision(self) -> str | None:
        from service.store.schema import current_revision

        with self.read() as conn:
            return current_revision(conn)

    def close(self) -> None:
        self.engine.dispose()

    @contextmanager
    def transaction(self) -> Iterator[Connection]:
        """A write transaction (``BEGIN IMMEDIATE`` on SQLite), committed when the block ends,
        rolled back on error."""
        try:
            with self.engine.connect() as conn:
                conn.execution_options(gmac_write=True)
                with conn.begin():
                    yield conn
        except OperationalError as exc:
            raise storage_error(exc) from exc

    @contextmanager
    def read(self) -> Iterator[Connection]:
        """A read-only transaction (one consistent snapshot for the block)."""
        try:
            with self.engine.connect() as conn, conn.begin():
                yield conn
        except OperationalError as exc:
            raise storage_error(exc) from exc
