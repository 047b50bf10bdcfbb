"""Durable state: records in a database (SQLite in the data directory, or PostgreSQL) through
SQLAlchemy Core, payloads and measurement records in a blob store (:mod:`service.blobs`).

Layout of a data directory (SQLite, the default)::

    DATA/gmac.sqlite3                      rigs, batches, calibrations, events, keys, audit
    DATA/server.lock                       held by the one server using this directory
    DATA/rigs/<rig_id>/batches/<batch_id>.payload   the uploads as received, in one file
    DATA/rigs/<rig_id>/records/record-<version>.npz   the engine's per-batch measurements
    DATA/rigs/<rig_id>/worker.lock         held by the rig's one worker process

The parts: :mod:`~service.store.schema` (tables, migrations by Alembic), :mod:`~service.store.db`
(the engine and its transactions), :mod:`~service.store.keys` (keys and audit),
:mod:`~service.store.rigs`, :mod:`~service.store.queue` (batches), :mod:`~service.store.history`
(calibrations, events, records), :mod:`~service.store.locks` (per backend) and
:mod:`~service.store.framing` (what the blobs hold). :func:`service.stores.open_store` picks the
database by URL.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from service.store.errors import (
    DataDirLockedError,
    IdempotencyConflictError,
    QueueFullError,
    RigGoneError,
    SchemaError,
    StorageError,
    is_disk_full,
)
from service.store.framing import (
    RECORD_FORMAT,
    RECORD_MAGIC,
    bundle,
    frame_record,
    payload_digest,
    unbundle,
    unframe_record,
)
from service.store.history import History
from service.store.keys import KEY_PREFIX, ROLES, KeyRow, Keys, hash_key
from service.store.locks import DataDirLock, advisory_lease, flock_lease
from service.store.queue import BatchRow, Queue
from service.store.rigs import Rigs, rig_folder

__all__ = [
    "KEY_PREFIX",
    "RECORD_FORMAT",
    "RECORD_MAGIC",
    "ROLES",
    "BatchRow",
    "DataDirLock",
    "DataDirLockedError",
    "IdempotencyConflictError",
    "KeyRow",
    "QueueFullError",
    "RigGoneError",
    "SchemaError",
    "StorageError",
    "Store",
    "bundle",
    "frame_record",
    "hash_key",
    "is_disk_full",
    "payload_digest",
    "unbundle",
    "unframe_record",
]


class Store(Keys, Rigs, Queue, History):
    """The store: a database and a blob store. Thread-safe (a pool of connections); every process
    opens its own."""

    @contextmanager
    def lease(self, rig_id: str, give_up: Any = None) -> Iterator[bool]:
        """Hold the rig's one-worker lease for the block (yields False if ``give_up()`` said stop
        first, or the rig is gone): a ``flock`` on the rig's ``worker.lock`` where its folder is on
        this machine's file system, a PostgreSQL advisory lock otherwise."""
        if self.dialect == "postgresql":
            with advisory_lease(self.engine, rig_id, give_up) as held:
                yield held
            return
        folder = self.blobs.local_dir(rig_folder(rig_id))
        if folder is None:
            folder = self.data_dir / rig_folder(rig_id)
            folder.mkdir(parents=True, exist_ok=True)
        with flock_lease(folder, give_up) as held:
            yield held

    def writable(self) -> None:
        """Raise unless a write transaction and a file write both go through (for /readyz)."""
        with self.transaction():
            pass
        probe = ".ready-probe"
        self.blobs.put(probe, b"ok")
        self.blobs.delete(probe)
