"""What the store raises, and which storage failures are a full disk."""

from __future__ import annotations

import errno
import sqlite3

from sqlalchemy.exc import DBAPIError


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
    """The database was written by a newer GMAC (its schema revision is unknown here)."""


class DataDirLockedError(Exception):
    """Another server already uses this data directory."""


class StorageError(OSError):
    """The database refused or lost a statement (disk or database full, server gone, locked too
    long). An ``OSError`` like the blob store's failures, so both are one kind of transient error to
    the API (503, or 507 when full) and the workers (retried, never the batch's fault); ``errno`` is
    ``ENOSPC`` when the database says it is full."""


# what the databases say when they cannot grow: SQLite's SQLITE_FULL, PostgreSQL's class 53
# (53100 disk_full, 53200 out_of_memory, 53300 too_many_connections are all "insufficient resources")
_FULL_WORDS = ("database or disk is full", "no space left on device", "disk full", "could not extend file")


def _says_full(text: str) -> bool:
    low = text.lower()
    return any(w in low for w in _FULL_WORDS)


def storage_error(exc: DBAPIError) -> StorageError:
    """The :class:`StorageError` for a database driver's operational error."""
    orig = exc.orig
    sqlstate = getattr(orig, "sqlstate", None)
    full = _says_full(str(orig)) or sqlstate == "53100"
    err = StorageError(errno.ENOSPC if full else errno.EIO, f"{type(orig).__name__}: {orig}".strip())
    return err


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` says the disk (or a quota, or a file-size limit, or the database) is full."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return True
    if isinstance(exc, DBAPIError):
        return is_disk_full(storage_error(exc))
    return isinstance(exc, sqlite3.OperationalError) and _says_full(str(exc))
