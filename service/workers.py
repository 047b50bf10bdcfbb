"""The API process's side of the workers: one process per rig with work, restarted if it dies.

A worker that exits non-zero (it crashed, or cannot rebuild its engine) is logged, counted, noted on
the batch it was attempting, and restarted after a backoff that doubles with each consecutive
failure (capped), so a rig that cannot make progress costs a start every minute at most, not every
second. A worker that exits 0 (idle, rig deleted) is simply gone until work arrives.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.process import BaseProcess
from pathlib import Path

from service.store import Store

log = logging.getLogger("gmac.workers")
BACKOFF_MAX_S = 60.0


@dataclass
class _RigState:
    proc: BaseProcess | None = None
    failures: int = 0  # consecutive non-zero exits
    not_before: float = 0.0  # monotonic time before which no new start is made
    exits: dict[str, int] = field(default_factory=dict)


class WorkerPool:
    """Starts ``service.worker.worker_main`` in a spawned process per rig on demand; a monitor
    thread starts workers for rigs with queued batches (after a restart, or when one died), and
    runs ``housekeeping`` (payload retention) every few seconds."""

    def __init__(
        self,
        store: Store,
        data_dir: Path,
        poll_s: float,
        idle_s: float = 60.0,
        max_attempts: int = 3,
        housekeeping: Callable[[], None] | None = None,
        store_url: str | None = None,
        blobs: str | None = None,
    ) -> None:
        self.store = store
        self.data_dir = data_dir
        self.store_url = store_url or str(data_dir)  # what a worker opens (a directory or a URL)
        self.blobs = blobs
        self.poll_s = poll_s
        self.idle_s = idle_s
        self.max_attempts = max_attempts
        self.housekeeping = housekeeping
        self._ctx = multiprocessing.get_context("spawn")
        self._rigs: dict[str, _RigState] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._monitor = threading.Thread(target=self._watch, name="gmac-worker-monitor", daemon=True)
        self.started = 0
        self.crashes = 0
        self.start_errors = 0
        self.last_start_error: str | None = None

    def start(self) -> None:
        self._monitor.start()

    def ensure(self, rig_id: str, force: bool = False) -> None:
        """A live worker for ``rig_id`` (started if absent or dead, unless it is backing off after
        failures; ``force`` is for new work, which deserves one prompt try)."""
        from service.worker import worker_main

        with self._lock:
            state = self._rigs.setdefault(rig_id, _RigState())
            proc = state.proc
            if proc is not None and proc.is_alive():
                return
            if proc is not None:
                self._reap(rig_id, state)
            if time.monotonic() < state.not_before and not (force and state.failures <= 1):
                return
            proc = self._ctx.Process(
                target=worker_main,
                args=(
                    self.store_url,
                    rig_id,
                    os.getpid(),
                    self.poll_s,
                    self.idle_s,
                    self.max_attempts,
                    self.blobs,
                ),
                name=f"gmac-worker-{rig_id[:8]}",
                daemon=False,
            )
            try:
                proc.start()
            except Exception as exc:  # fork/exec refused (memory, process limit)
                self.start_errors += 1
                self.last_start_error = f"{type(exc).__name__}: {exc}"
                state.failures += 1
                state.not_before = time.monotonic() + self._backoff(state.failures)
                log.error("rig %s: worker did not start: %s", rig_id, self.last_start_error)
                return
            self.started += 1
            self.last_start_error = None
            state.proc = proc

    @staticmethod
    def _backoff(failures: int) -> float:
        return float(min(2.0 ** (failures - 1), BACKOFF_MAX_S))

    def _reap(self, rig_id: str, state: _RigState) -> None:
        """Account for a worker that has exited (called with the lock held)."""
        proc = state.proc
        assert proc is not None
        proc.join(timeout=0)
        state.proc = None
        code = proc.exitcode
        if code == 0 or code is None:
            state.failures = 0
            return
        self.crashes += 1
        state.failures += 1
        reason = f"signal {-code}" if code < 0 else f"exit code {code}"
        state.exits[reason] = state.exits.get(reason, 0) + 1
        delay = self._backoff(state.failures)
        state.not_before = time.monotonic() + delay
        log.error(
            "rig %s: worker died (%s), %d in a row; next start in %.0f s",
            rig_id,
            reason,
            state.failures,
            delay,
        )
        try:
            self.store.note_crash(rig_id, f"the worker died ({reason}) while applying this batch")
        except Exception:  # the rig may be gone; the note is best effort
            log.debug("rig %s: could not note the crash", rig_id, exc_info=True)

    def stop(self, rig_id: str) -> None:
        with self._lock:
            state = self._rigs.pop(rig_id, None)
        proc = state.proc if state is not None else None
        if proc is not None and proc.is_alive():
            proc.terminate()
            proc.join(timeout=5)

    def alive(self) -> int:
        with self._lock:
            return sum(1 for s in self._rigs.values() if s.proc is not None and s.proc.is_alive())

    def backing_off(self) -> int:
        """Rigs whose worker failed its last start or run and waits for its backoff."""
        with self._lock:
            return sum(1 for s in self._rigs.values() if s.failures > 0)

    def startable(self) -> str | None:
        """None if workers can be started, else why not (for /readyz)."""
        return self.last_start_error

    def _watch(self) -> None:
        last_housekeeping = 0.0
        while not self._stop.wait(1.0):
            try:
                queued = set(self.store.rigs_with_queued())
                with self._lock:
                    for rig_id, state in list(self._rigs.items()):
                        if state.proc is not None and not state.proc.is_alive():
                            self._reap(rig_id, state)
                        if state.proc is None and state.failures == 0 and rig_id not in queued:
                            del self._rigs[rig_id]  # idle and healthy: forget it
                for rig_id in queued:
                    self.ensure(rig_id)
                if self.housekeeping is not None and time.monotonic() - last_housekeeping > 5.0:
                    last_housekeeping = time.monotonic()
                    self.housekeeping()
            except Exception:  # the monitor must outlive a transient database error
                log.exception("worker monitor")
                continue

    def shutdown(self) -> None:
        self._stop.set()
        with self._lock:
            procs = [s.proc for s in self._rigs.values() if s.proc is not None]
            self._rigs.clear()
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
