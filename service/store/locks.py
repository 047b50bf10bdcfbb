"""Who may write where, per backend: the data directory's one server (SQLite), and each rig's one
worker (a ``flock`` on the rig's folder for a local data directory, a session-level advisory lock on
PostgreSQL). Every lock is released by the kernel or the database server when its holder dies, so
a kill -9 leaves none behind."""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from sqlalchemy import Engine, text

from service.store.errors import DataDirLockedError

GiveUp = Callable[[], bool] | None
POLL_S = 0.05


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


@contextmanager
def flock_lease(folder: Path, give_up: GiveUp = None) -> Iterator[bool]:
    """An exclusive ``flock`` on ``folder/worker.lock`` for the block (False: ``give_up()`` said
    stop first, or the folder is gone with its rig)."""
    if not folder.is_dir():
        yield False
        return
    try:
        lock = open(folder / "worker.lock", "a+")  # noqa: SIM115 (closed below)
    except FileNotFoundError:  # the rig's folder went meanwhile
        yield False
        return
    with lock:
        while True:
            try:
                fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if give_up is not None and give_up():
                    yield False
                    return
                time.sleep(POLL_S)
        yield True


@contextmanager
def advisory_lease(engine: Engine, name: str, give_up: GiveUp = None) -> Iterator[bool]:
    """A PostgreSQL session-level advisory lock on ``name`` for the block, on a connection of its
    own taken out of the pool (closed at the end, so the lock goes with it, or with the holder)."""
    conn = engine.connect().execution_options(isolation_level="AUTOCOMMIT")
    try:
        conn.detach()  # never returned to the pool still holding the lock
        while True:
            got = conn.execute(text("SELECT pg_try_advisory_lock(hashtextextended(:n, 0))"), {"n": name})
            if got.scalar():
                break
            if give_up is not None and give_up():
                yield False
                return
            time.sleep(POLL_S)
        yield True
    finally:
        conn.close()
