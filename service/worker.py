"""One worker process per rig: applies the rig's batches in order with the incremental engine.

The API process never solves (the GIL would stall its event loop, docs/method.md); it starts a worker
process per rig with queued batches. The worker holds ``worker.lock`` on the rig's folder (so an
orphan from a killed server finishes its batch and exits before a new one starts), rebuilds the
engine from the rig's stored measurement records, then loops: take the lowest queued batch,
decode its payload, ``Engine.add_batch``, write the measurement record (fsynced), and commit the
batch's status, the new calibration version and its events in one transaction.

An attempt at a batch is counted in its row just before the worker applies it (once the engine is
rebuilt), so a batch that kills its worker (a crash the worker cannot catch) is failed once it has
used ``max_attempts``, and only a worker that really tried spends one: a worker whose server died
looks for its parent before it claims the next batch, never between a claim and the work, so an
orphan finishes the batch it claimed and then exits (the next server's worker waits on the lease
meanwhile). A rebuild that fails counts as an attempt at the batch that needed it. A batch whose
own data is at fault (it does not decode, the engine refuses it) fails at once; a transient error
(a write refused) leaves it queued with the error shown and is retried after a backoff, up to the
same cap. A full disk or database (``ENOSPC``, SQLite's "database or disk is full", PostgreSQL's
``disk_full``) is not the batch's fault and spends nothing: the batch stays queued, with the wait
shown, and is tried again on the same attempt until the storage takes it. After any failure the
engine is rebuilt from the records (it may be half-updated). The worker exits when its parent
dies, its rig is deleted, or it has been idle for ``idle_s`` (the API process starts it again when
a batch comes).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from gmac_graph.io.scene import CALIBRATION_FORMAT, json_safe
from gmac_graph.pipeline import camera_estimate
from gmac_graph.priors import PriorEstimate, make_prior
from gmac_graph.solve.engine import Engine, EngineOptions
from gmac_graph.solve.records import BatchRecord
from service.payload import cameras_of, load_batch
from service.store import BatchRow, Store, is_disk_full

log = logging.getLogger("gmac.worker")


class MissingPriorError(ValueError):
    """A ``prior: "scene"`` rig's first applied batch has no priors (the batch that had them failed)."""


class RecordError(Exception):
    """A stored measurement record cannot be read (truncated, corrupt, unknown format)."""


# what one attempt at a batch came to
DONE = "done"  # applied or failed: the batch is finished
RETRY = "retry"  # a transient error: try again on a new attempt after a backoff
WAIT = "wait"  # the storage is full: try again on the same attempt once it takes writes
FULL_WAIT_MAX_S = 10.0


class RigWorker:
    """The engine of one rig and how batches go through it."""

    def __init__(self, store: Store, rig_id: str, max_attempts: int = 3) -> None:
        self.store = store
        self.max_attempts = max_attempts
        self.rig_id = rig_id
        config = store.rig_config(rig_id)
        if config is None:
            raise LookupError(f"rig {rig_id}: unknown")
        self.config = config
        cams = cameras_of(config)
        self.ids = [c.id for c in cams]
        self.K = [c.view.K for c in cams]  # the pinhole views' (see gmac_graph.measure.lens)
        self.reference = self.ids.index(config["reference"])
        self.engine = self.rebuild()

    def rebuild(self) -> Engine:
        """The engine from the rig's stored records (every applied batch, in order)."""
        t0 = time.perf_counter()
        records = []
        applied = self.store.applied_batches(self.rig_id)
        for row in applied:
            assert row.record_version is not None
            key = self.store.record_key(self.rig_id, row.record_version)
            try:
                records.append(
                    BatchRecord.from_bytes(self.store.read_record(self.rig_id, row.record_version), key)
                )
            except Exception as exc:  # name the file: the operator has to find it
                raise RecordError(f"{key.rsplit('/', 1)[-1]}: {type(exc).__name__}: {exc}") from exc
        engine = Engine.replay(
            self.ids,
            self.K,
            self.reference,
            [np.eye(4)] * len(self.ids),
            records,
            EngineOptions(),
            make_prior("features").estimate,
        )
        self.events = [{k: e[k] for k in ("type", "camera", "batch")} for e in self.store.moves(self.rig_id)]
        first = applied[0].stats if applied and applied[0].stats else {}
        self.prior_info: dict[str, Any] | None = first.get("prior")
        log.info(
            "rig %s: engine rebuilt from %d records in %.2f s",
            self.rig_id,
            len(records),
            time.perf_counter() - t0,
        )
        return engine

    def prior_for(self, row: BatchRow, batch: Any) -> PriorEstimate | None:
        priors = row.meta.get("priors")
        if priors is not None:
            return make_prior("scene", {c: np.asarray(T) for c, T in priors.items()}).estimate(batch)
        if self.engine.version == 0 and self.config["prior"] == "features":
            return make_prior("features").estimate(batch)
        if self.engine.version == 0 and self.config["prior"] == "scene":
            # the API asked for priors on the first *acknowledged* batch; if that one failed, this
            # would be solved from identity poses and reported with confident sigmas
            raise MissingPriorError(
                "meta.priors: required on the first batch folded into a rig whose prior is 'scene' "
                "(no earlier batch of this rig was applied; resend this one with priors)"
            )
        return None

    def process(self, row: BatchRow, attempt: int = 1) -> str:
        """One attempt at ``row``, up to its committed end: :data:`DONE`, :data:`RETRY` (a transient
        error) or :data:`WAIT` (the storage is full; the attempt is not spent)."""
        t0 = time.perf_counter()
        try:
            batch = load_batch(self.store.read_payload(self.rig_id, row.id), self.config, row.meta)
            prior = self.prior_for(row, batch)
            rec = self.engine.add_batch(batch, t=row.t, prior=prior)
            self.store.write_record(self.rig_id, rec.index, rec.to_bytes())
            new_events, stats = self._stats(row, rec, prior, t0)
            doc = self.calibration(row, stats)
            self.store.finish_batch(row, "applied", None, json_safe(stats), rec.index, doc, new_events)
        except OSError as exc:  # the storage, not the batch
            self.engine = self.rebuild()  # it may be half-updated
            if is_disk_full(exc):
                error = f"waiting for storage (attempt {attempt} not spent): {type(exc).__name__}: {exc}"
                log.warning("rig %s: batch %d: %s", self.rig_id, row.index, error)
                self._note(row, error)
                return WAIT
            error = f"attempt {attempt} of {self.max_attempts}: {type(exc).__name__}: {exc}"
            log.warning("rig %s: batch %d: %s", self.rig_id, row.index, error)
            if attempt >= self.max_attempts:
                self.store.finish_batch(row, "failed", error, None, None, None, [])
                return DONE
            self._note(row, error)
            return RETRY
        except Exception as exc:  # the batch's own data is at fault: it fails, the rig goes on
            log.exception("rig %s: batch %d failed", self.rig_id, row.index)
            self.store.finish_batch(row, "failed", f"{type(exc).__name__}: {exc}", None, None, None, [])
            self.engine = self.rebuild()
            return DONE
        return DONE

    def _note(self, row: BatchRow, error: str) -> None:
        """The error on the queued batch, where the database takes it (it may be the one full)."""
        try:
            self.store.note_error(row, error)
        except OSError as exc:
            log.warning("rig %s: batch %d: could not note the error: %s", self.rig_id, row.index, exc)

    def _stats(
        self, row: BatchRow, rec: BatchRecord, prior: PriorEstimate | None, t0: float
    ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """The batch's new events and stats (and the worker's events and first prior, updated; a
        failed commit rebuilds both)."""
        new_events = [
            {"type": e["type"], "camera": e["camera"], "batch": row.index, "batch_index": row.index}
            for e in rec.stats["events"]
        ]
        stats: dict[str, Any] = {
            "record": rec.index,
            "seconds": time.perf_counter() - t0,
            "engine_seconds": rec.stats.get("seconds"),
            "points": rec.stats.get("points"),
            "unconstrained": rec.stats.get("unconstrained"),
            "suspect": rec.stats.get("suspect"),
            "events": [{k: e[k] for k in ("type", "camera", "batch")} for e in new_events],
            "prior": None
            if prior is None
            else {
                "source": "scene" if row.meta.get("priors") is not None else self.config["prior"],
                "T_ref_cam": {cid: T.tolist() for cid, T in zip(self.ids, prior.T_ref_cam, strict=True)},
                "unplaced": prior.stats.get("unplaced", []),
                "metric": prior.metric,
                "seconds": prior.stats.get("seconds"),
            },
        }
        if rec.index == 0:
            self.prior_info = stats["prior"]
        self.events = self.events + [{k: e[k] for k in ("type", "camera", "batch")} for e in new_events]
        return new_events, stats

    def calibration(self, row: BatchRow, stats: dict[str, Any]) -> dict[str, Any]:
        est = self.engine.estimate
        assert est is not None
        cams = {}
        for c, cid in enumerate(self.ids):
            gain = est.depth_gain[c] if est.depth_gain else None
            gain_cov = est.depth_gain_cov[c] if est.depth_gain_cov else None
            cams[cid] = camera_estimate(est.T_ref_cam[c], est.cov[c], gain, gain_cov).to_json()
        doc = {
            "format": CALIBRATION_FORMAT,
            "reference": self.config["reference"],
            "cameras": cams,
            "prior_source": self.config["prior"],
            "stats": {
                "batches": self.engine.version,
                "version": est.version,
                "events": [{k: e[k] for k in ("type", "camera", "batch")} for e in self.events],
                "epochs": dict(zip(self.ids, est.epochs, strict=True)),
                "prior": self.prior_info,
                # each camera's verdict on this version (gmac_graph.solve.status)
                "camera_status": self.engine.camera_status,
                "last_batch": {"index": row.index, **stats},
            },
            "version": est.version,
            "rig_id": self.rig_id,
        }
        out: dict[str, Any] = json_safe(doc)
        return out


def _parent_alive(parent_pid: int) -> bool:
    return os.getppid() == parent_pid


def worker_main(
    data_dir: str,
    rig_id: str,
    parent_pid: int,
    poll_s: float,
    idle_s: float = 60.0,
    max_attempts: int = 3,
    blobs: str | None = None,
) -> None:
    """Entry point of a rig's worker process (spawned by :class:`service.workers.WorkerPool`;
    ``data_dir`` is the data directory or a store URL, ``blobs`` the blob store's URL).
    Exits 0 when done (idle, rig deleted, parent gone) and 1 when the engine cannot be rebuilt."""
    from service.stores import open_store

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    store = open_store(data_dir, blobs)
    if store.rig_config(rig_id) is None:
        return
    with store.lease(rig_id, give_up=lambda: not _parent_alive(parent_pid)) as held:
        if not held:
            return
        first = store.next_queued(rig_id)
        if first is not None and fail_if_spent(store, first, max_attempts):
            first = None
        try:
            worker = RigWorker(store, rig_id, max_attempts)
        except LookupError:
            return
        except Exception as exc:  # a corrupt record: the batch that needs the engine shows why
            log.exception("rig %s: cannot rebuild the engine", rig_id)
            if first is not None:
                rebuild_failed(store, first, exc, max_attempts)
            raise SystemExit(1) from exc
        drain(worker, poll_s, idle_s, lambda: _parent_alive(parent_pid))


def rebuild_failed(store: Store, row: BatchRow, exc: Exception, max_attempts: int) -> str:
    """A rebuild that raised is an attempt at ``row``, the batch that needed the engine: counted,
    and the batch failed with the error once the attempts are used up; returns the error."""
    error = f"engine rebuild failed: {type(exc).__name__}: {exc}"
    before = store.claim(row)
    if before < 0:
        return error
    if before + 1 >= max_attempts:
        store.finish_batch(row, "failed", f"after {before + 1} attempts: {error}", None, None, None, [])
    else:
        store.note_error(row, error)
    return error


def drain(worker: RigWorker, poll_s: float, idle_s: float, keep_going: Callable[[], bool]) -> int:
    """Apply the rig's queued batches in order until ``keep_going()`` says stop (asked only before
    a claim: a claimed batch is always applied, a batch waiting on a full disk included), the rig
    is deleted, or nothing came for ``idle_s``; returns how many batches were finished."""
    store, rig_id, max_attempts = worker.store, worker.rig_id, worker.max_attempts
    last_work = time.monotonic()
    idle = waits = finished = 0
    waiting: tuple[str, int] | None = None  # a batch on a full disk: (id, attempts before it)
    while waiting is not None or keep_going():
        row: BatchRow | None = None
        before: int | None = None
        try:
            row = store.next_queued(rig_id)
            if row is None:
                waiting = None
                idle += 1
                if idle % 20 == 0 and store.rig_config(rig_id) is None:
                    return finished  # the rig was deleted
                if time.monotonic() - last_work > idle_s:
                    log.info("rig %s: idle for %.0f s, exiting", rig_id, idle_s)
                    return finished
                time.sleep(poll_s)
                continue
            idle = 0
            if waiting is not None and waiting[0] == row.id:
                before = waiting[1]  # its attempt is still the one counted
            else:
                before = store.claim(row)
                if before < 0:
                    continue  # deleted meanwhile, or another transaction holds it
            waiting = None
            if before >= max_attempts:
                fail_if_spent(store, row, max_attempts)
                continue
            outcome = worker.process(row, attempt=before + 1)
        except OSError as exc:  # the database itself (full, gone): nothing is spent; wait
            if not is_disk_full(exc):
                log.warning("rig %s: storage error: %s", rig_id, exc)
            outcome = WAIT
        last_work = time.monotonic()
        if outcome == WAIT:
            waits += 1
            if row is not None and before is not None:
                waiting = (row.id, before)
            time.sleep(min(0.5 * 2.0 ** min(waits, 5), FULL_WAIT_MAX_S))
            continue
        waits = 0
        if outcome == RETRY:
            time.sleep(min(2.0 ** (before or 0), 30.0))
            continue
        finished += 1
    return finished


def fail_if_spent(store: Store, row: BatchRow, max_attempts: int) -> bool:
    """Fail ``row`` if its attempts are used up (earlier workers died in it); returns whether."""
    if row.attempts < max_attempts:
        return False
    why = row.error or "the worker died while applying it"
    store.finish_batch(row, "failed", f"gave up after {row.attempts} attempts: {why}", None, None, None, [])
    log.error("rig %s: batch %d failed after %d attempts: %s", row.rig_id, row.index, row.attempts, why)
    return True
