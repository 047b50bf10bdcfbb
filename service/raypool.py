"""Rig workers as Ray actors (``--workers ray``): one named actor per active rig, anywhere in the
cluster, holding the rig's engine.

The actor ``rig-<rig_id>`` (namespace ``GMAC_RAY_NAMESPACE``) is created on demand by whichever API
process first sees work for the rig (``get_if_exists``, so replicas racing to create it get the
same one) and is detached: it outlives the API process that made it, so the API processes stay
stateless. Its constructor takes the rig's lease (an advisory lock in PostgreSQL, ``flock`` on
SQLite) and rebuilds the engine from the rig's records in the blob store; ``drain`` applies the
rig's queued batches in index order, exactly as a local worker process does
(:class:`service.worker.RigWorker`).

Failures: ``max_restarts=-1`` and ``max_task_retries=-1``: when the node holding an actor goes, Ray
starts it again on another node, where it rebuilds its engine from the records and goes on with
the queue's head. Delivery is at least once (a batch whose attempt died with the node is attempted
again) and the store makes it exactly once: a batch is applied by the one transaction that moves it
from ``queued`` to ``applied`` (``WHERE status = 'queued'``), its record is written before that
commit under the engine's next version, and only records of applied batches are replayed. An actor
idle for ``GMAC_WORKER_IDLE_S`` exits (``exit_actor``: no restart) and is made again when work comes.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from service.settings import Settings
from service.store import Store
from service.workers import WorkerPool

log = logging.getLogger("gmac.raypool")
LEASE_WAIT_S = 60.0  # a predecessor that is not yet dead (its node is going) holds the lease


def actor_name(rig_id: str) -> str:
    return f"rig-{rig_id}"


class RigActor:
    """The body of a rig's Ray actor (wrapped with ``ray.remote`` by :func:`_remote_class`)."""

    def __init__(
        self, store_url: str, blobs: str | None, data_dir: str, rig_id: str, max_attempts: int, idle_s: float
    ) -> None:
        from service.stores import open_store
        from service.worker import RigWorker, fail_if_spent, rebuild_failed

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
        self.rig_id = rig_id
        self.max_attempts = max_attempts
        self.idle_s = idle_s
        self.store = open_store(store_url, blobs, data_dir=Path(data_dir))
        self.last_work = time.monotonic()
        self.worker: Any = None
        self.error: str | None = None
        self.applied = 0
        deadline = time.monotonic() + LEASE_WAIT_S
        self._lease: AbstractContextManager[bool] = self.store.lease(
            rig_id, give_up=lambda: time.monotonic() > deadline
        )
        if not self._lease.__enter__():
            self.error = "the rig's lease is held by another worker"
            return
        first = self.store.next_queued(rig_id)
        if first is not None and fail_if_spent(self.store, first, max_attempts):
            first = None
        try:
            self.worker = RigWorker(self.store, rig_id, max_attempts)
        except LookupError:
            self.error = "rig deleted"
        except Exception as exc:  # a corrupt record: the batch that needs the engine shows why
            log.exception("rig %s: cannot rebuild the engine", rig_id)
            self.error = f"engine rebuild failed: {type(exc).__name__}: {exc}"
            if first is not None:
                rebuild_failed(self.store, first, exc, max_attempts)

    def where(self) -> dict[str, Any]:
        import ray

        return {"node": ray.get_runtime_context().get_node_id(), "pid": os.getpid(), "applied": self.applied}

    def drain(self) -> int:
        """Apply the rig's queued batches in order; returns how many were finished. Exits the actor
        (no restart) when it cannot work or has been idle for ``idle_s``."""
        from service.worker import drain

        if self.worker is None:
            self._exit(self.error or "no engine")
        # until the queue is empty (a claimed batch is always applied; see service.worker.drain)
        n = drain(self.worker, poll_s=0.05, idle_s=0.0, keep_going=lambda: True)
        self.applied += n
        if n:
            self.last_work = time.monotonic()
        if n == 0 and (
            time.monotonic() - self.last_work > self.idle_s or self.store.rig_config(self.rig_id) is None
        ):
            self._exit("idle")
        return n

    def _exit(self, why: str) -> None:
        import ray

        log.info("rig %s: actor exits (%s)", self.rig_id, why)
        self._lease.__exit__(None, None, None)
        self.store.close()
        ray.actor.exit_actor()


_REMOTE: Any = None


def _remote_class() -> Any:
    global _REMOTE
    if _REMOTE is None:
        import ray

        _REMOTE = ray.remote(RigActor)
    return _REMOTE


class RayPool(WorkerPool):
    """The :class:`WorkerPool` interface over Ray actors: ``ensure`` gets or creates the rig's
    actor and asks it to drain (one request in flight per rig from this process); the monitor
    thread (inherited) does so for every rig with queued batches and runs the housekeeping, and
    also wakes every live actor now and then so idle ones release themselves."""

    def __init__(self, store: Store, cfg: Settings, housekeeping: Callable[[], None] | None = None) -> None:
        import ray

        super().__init__(
            store,
            cfg.data_dir,
            cfg.worker_poll_s,
            idle_s=cfg.worker_idle_s,
            max_attempts=cfg.max_attempts,
            housekeeping=housekeeping,
        )
        self.cfg = cfg
        self.namespace = cfg.ray_namespace
        if not ray.is_initialized():
            ray.init(
                address=cfg.ray_address,
                namespace=cfg.ray_namespace,
                ignore_reinit_error=True,
                log_to_driver=False,
                include_dashboard=False,
            )
        self._inflight: dict[str, Any] = {}
        self._ray_lock = threading.Lock()
        self._last_sweep = 0.0

    def _actor(self, rig_id: str) -> Any:
        return (
            _remote_class()
            .options(
                name=actor_name(rig_id),
                namespace=self.namespace,
                get_if_exists=True,
                lifetime="detached",
                max_restarts=-1,
                max_task_retries=-1,
                num_cpus=self.cfg.ray_cpus,
                scheduling_strategy="SPREAD",  # rigs over the nodes, not packed onto the first
            )
            .remote(
                self.cfg.store_url,
                self.cfg.blobs_url,
                str(self.cfg.data_dir),
                rig_id,
                self.cfg.max_attempts,
                self.cfg.worker_idle_s,
            )
        )

    def ensure(self, rig_id: str, force: bool = False) -> None:
        import ray

        with self._ray_lock:
            ref = self._inflight.get(rig_id)
            if ref is not None:
                ready, _ = ray.wait([ref], timeout=0)
                if not ready:
                    return
                self._inflight.pop(rig_id, None)
                try:
                    ray.get(ref)
                except Exception as exc:  # the actor exited (idle) or died: made again on demand
                    log.debug("rig %s: drain ended: %s", rig_id, exc)
            try:
                self._inflight[rig_id] = self._actor(rig_id).drain.remote()
                self.started += 1
                self.last_start_error = None
            except Exception as exc:  # the cluster refused (no resources, head unreachable)
                self.start_errors += 1
                self.last_start_error = f"{type(exc).__name__}: {exc}"
                log.error("rig %s: actor did not start: %s", rig_id, self.last_start_error)

    def _live_names(self) -> list[str]:
        import ray

        try:
            return [n for n in ray.util.list_named_actors() if str(n).startswith("rig-")]
        except Exception:
            return []

    def ensure_known(self) -> None:
        """Wake every live rig actor (an idle one exits), at most every few seconds."""
        if time.monotonic() - self._last_sweep < max(2.0, self.idle_s / 2):
            return
        self._last_sweep = time.monotonic()
        for name in self._live_names():
            self.ensure(name.removeprefix("rig-"))

    def _watch(self) -> None:
        last_housekeeping = 0.0
        while not self._stop.wait(1.0):
            try:
                for rig_id in self.store.rigs_with_queued():
                    self.ensure(rig_id)
                self.ensure_known()
                if self.housekeeping is not None and time.monotonic() - last_housekeeping > 5.0:
                    last_housekeeping = time.monotonic()
                    self.housekeeping()
            except Exception:  # the monitor must outlive a transient database or cluster error
                log.exception("ray worker monitor")

    def stop(self, rig_id: str) -> None:
        import ray

        with self._ray_lock:
            self._inflight.pop(rig_id, None)
        try:
            ray.kill(ray.get_actor(actor_name(rig_id), namespace=self.namespace), no_restart=True)
        except ValueError:
            pass  # no such actor
        except Exception:
            log.debug("rig %s: could not stop the actor", rig_id, exc_info=True)

    def alive(self) -> int:
        return len(self._live_names())

    def backing_off(self) -> int:
        return 0

    def shutdown(self) -> None:
        """Stop this process's monitor; the actors are the cluster's and stay (other API processes
        use them; idle ones exit by themselves)."""
        self._stop.set()
