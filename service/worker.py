"""One worker process per rig: applies the rig's batches in order with the incremental engine.

The API process never solves (the GIL would stall its event loop, design.md); it starts a worker
process per rig with queued batches. The worker holds ``worker.lock`` on the rig's folder (so an
orphan from a killed server finishes its batch and exits before a new one starts), rebuilds the
engine from the rig's stored measurement records, then loops: take the lowest queued batch,
decode its payload, ``Engine.add_batch``, write the measurement record (fsynced), and commit the
batch's status, the new calibration version and its events in one transaction. A batch that
fails is marked ``failed`` with the error and the engine is rebuilt from the records (it may be
half-updated). The worker exits when its parent dies or its rig is deleted.
"""

from __future__ import annotations

import fcntl
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from gmac_graph.engine import BatchRecord, Engine, EngineOptions
from gmac_graph.priors.base import PriorEstimate
from gmac_graph.priors.features import FeaturesPrior
from gmac_graph.priors.scene_prior import ScenePrior
from gmac_graph.scene import CALIBRATION_FORMAT, json_safe
from service.payload import cameras_of, load_batch
from service.store import BatchRow, Store, _fsync_dir, write_durably

log = logging.getLogger("gmac.worker")


class RigWorker:
    """The engine of one rig and how batches go through it."""

    def __init__(self, store: Store, rig_id: str) -> None:
        self.store = store
        self.rig_id = rig_id
        config = store.rig_config(rig_id)
        if config is None:
            raise LookupError(f"rig {rig_id}: unknown")
        self.config = config
        cams = cameras_of(config)
        self.ids = [c.id for c in cams]
        self.K = [c.K for c in cams]
        self.reference = self.ids.index(config["reference"])
        self.engine = self.rebuild()

    def rebuild(self) -> Engine:
        """The engine from the rig's stored records (every applied batch, in order)."""
        t0 = time.perf_counter()
        records = []
        applied = self.store.applied_batches(self.rig_id)
        for row in applied:
            assert row.record_version is not None
            path = self.store.record_path(self.rig_id, row.record_version)
            records.append(BatchRecord.from_bytes(path.read_bytes(), str(path)))
        engine = Engine.replay(
            self.ids, self.K, self.reference, [np.eye(4)] * len(self.ids), records, EngineOptions()
        )
        self.events = self.store.events(self.rig_id)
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
            return ScenePrior({c: np.asarray(T) for c, T in priors.items()}).estimate(batch)
        if self.engine.version == 0 and self.config["prior"] == "features":
            return FeaturesPrior().estimate(batch)
        return None

    def process(self, row: BatchRow) -> None:
        t0 = time.perf_counter()
        try:
            batch = load_batch(self.store.read_payload(self.rig_id, row.id), self.config, row.meta)
            prior = self.prior_for(row, batch)
            rec = self.engine.add_batch(batch, t=row.t, prior=prior)
            path = self.store.record_path(self.rig_id, rec.index)
            write_durably(path, rec.to_bytes())
            _fsync_dir(path.parent)
        except Exception as exc:  # the batch fails, the rig goes on
            log.exception("rig %s: batch %d failed", self.rig_id, row.index)
            self.store.finish_batch(row, "failed", f"{type(exc).__name__}: {exc}", None, None, None, [])
            self.engine = self.rebuild()
            return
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
        doc = self.calibration(row, stats)
        self.store.finish_batch(row, "applied", None, json_safe(stats), rec.index, doc, new_events)

    def calibration(self, row: BatchRow, stats: dict[str, Any]) -> dict[str, Any]:
        est = self.engine.estimate
        assert est is not None
        cams = {}
        for c, cid in enumerate(self.ids):
            rot, trans = est.sigmas(c)
            cams[cid] = {
                "T_ref_cam": est.T_ref_cam[c].tolist(),
                "sigma_rot_deg": rot,
                "sigma_trans_m": trans,
                "cov": est.cov[c].tolist(),
            }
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
                "last_batch": {"index": row.index, **stats},
            },
            "version": est.version,
            "rig_id": self.rig_id,
        }
        out: dict[str, Any] = json_safe(doc)
        return out


def _parent_alive(parent_pid: int) -> bool:
    return os.getppid() == parent_pid


def worker_main(data_dir: str, rig_id: str, parent_pid: int, poll_s: float) -> None:
    """Entry point of a rig's worker process (spawned by :class:`service.workers.WorkerPool`)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    store = Store(Path(data_dir))
    lock_path = store.rig_dir(rig_id) / "worker.lock"
    if not lock_path.parent.is_dir():
        return
    with open(lock_path, "a+") as lock:
        while True:
            try:
                fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not _parent_alive(parent_pid):
                    return
                time.sleep(0.05)
        try:
            worker = RigWorker(store, rig_id)
        except LookupError:
            return
        idle = 0
        while _parent_alive(parent_pid):
            row = store.next_queued(rig_id)
            if row is None:
                idle += 1
                if idle % 20 == 0 and store.rig_config(rig_id) is None:
                    return  # the rig was deleted
                time.sleep(poll_s)
                continue
            idle = 0
            worker.process(row)
