"""The API process's side of the workers: one process per rig with work, restarted if it dies."""

from __future__ import annotations

import multiprocessing
import os
import threading
from multiprocessing.process import BaseProcess
from pathlib import Path

from service.store import Store


class WorkerPool:
    """Starts ``service.worker.worker_main`` in a spawned process per rig on demand; a monitor
    thread starts workers for rigs with queued batches (after a restart, or when one died)."""

    def __init__(self, store: Store, data_dir: Path, poll_s: float) -> None:
        self.store = store
        self.data_dir = data_dir
        self.poll_s = poll_s
        self._ctx = multiprocessing.get_context("spawn")
        self._procs: dict[str, BaseProcess] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._monitor = threading.Thread(target=self._watch, name="gmac-worker-monitor", daemon=True)

    def start(self) -> None:
        self._monitor.start()

    def ensure(self, rig_id: str) -> None:
        """A live worker for ``rig_id`` (started if absent or dead)."""
        from service.worker import worker_main

        with self._lock:
            proc = self._procs.get(rig_id)
            if proc is not None and proc.is_alive():
                return
            if proc is not None:
                proc.join(timeout=0)
            proc = self._ctx.Process(
                target=worker_main,
                args=(str(self.data_dir), rig_id, os.getpid(), self.poll_s),
                name=f"gmac-worker-{rig_id[:8]}",
                daemon=False,
            )
            proc.start()
            self._procs[rig_id] = proc

    def stop(self, rig_id: str) -> None:
        with self._lock:
            proc = self._procs.pop(rig_id, None)
        if proc is not None and proc.is_alive():
            proc.terminate()
            proc.join(timeout=5)

    def alive(self) -> int:
        with self._lock:
            return sum(1 for p in self._procs.values() if p.is_alive())

    def _watch(self) -> None:
        while not self._stop.wait(1.0):
            try:
                for rig_id in self.store.rigs_with_queued():
                    self.ensure(rig_id)
            except Exception:  # the monitor must outlive a transient database error
                continue

    def shutdown(self) -> None:
        self._stop.set()
        with self._lock:
            procs = list(self._procs.values())
            self._procs.clear()
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
