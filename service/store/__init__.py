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

import contextlib
import os
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import update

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
from service.store.schema import alembic_version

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
        this machine's file system, a PostgreSQL advisory lock otherwise. A lease that ends on a
        deleted rig removes what its lock file may have left of the rig's folder."""
        if self.dialect == "postgresql":
            with advisory_lease(self.engine, rig_id, give_up) as held:
                yield held
            return
        folder = self.blobs.local_dir(rig_folder(rig_id))
        if folder is None:
            folder = self.data_dir / rig_folder(rig_id)
            folder.mkdir(parents=True, exist_ok=True)
        try:
            with flock_lease(folder, give_up) as held:
                yield held
        finally:
            with contextlib.suppress(OSError):
                if self.rig_config(rig_id) is None:  # deleted meanwhile: no lock file may outlive it
                    self.blobs.delete_prefix(rig_folder(rig_id))
                    shutil.rmtree(folder, ignore_errors=True)

    def writable(self) -> None:
        """Raise unless a database write and a blob write both go through: a row really written (a
        no-op update of the schema revision, so SQLite's WAL or PostgreSQL's heap take a page),
        and a small file."""
        with self.transaction() as conn:
            conn.execute(update(alembic_version).values(version_num=alembic_version.c.version_num))
        # one server per SQLite data directory; API replicas on PostgreSQL share the blobs
        probe = ".ready-probe" if self.dialect == "sqlite" else f".ready-probe-{time.time_ns()}"
        self.blobs.put(probe, b"ok")
        self.blobs.delete(probe)

    def health(self, min_free_bytes: int = 0) -> list[str]:
        """What keeps the store from taking a batch now (empty: nothing), for /readyz: the database
        or the blobs refusing a write, less than ``min_free_bytes`` free on the disk of the data
        directory or the blobs, or an upload refused by a full disk or database since the last one
        that was stored."""
        problems: list[str] = []
        try:
            self.writable()
        except Exception as exc:
            problems.append(f"not writable: {type(exc).__name__}: {exc}")
        disks = (
            [(f"data directory {self.data_dir}", free_bytes(self.data_dir))]
            if self.dialect == "sqlite"
            else []
        )
        disks.append((f"blobs {self.blobs.url}", self.blobs.free_bytes()))
        for name, free in disks:
            if free is not None and free < min_free_bytes:
                problems.append(f"disk: {name}: {free} bytes free (under {min_free_bytes})")
                break  # one disk, usually: said once
        if self.full is not None:
            when, why = self.full
            problems.append(f"full: an upload was refused {time.time() - when:.0f} s ago ({why})")
        return problems


def free_bytes(folder: Path) -> int | None:
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return int(st.f_bavail * st.f_frsize)
