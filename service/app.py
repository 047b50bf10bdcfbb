"""The REST service: FastAPI routes over the durable store; solving happens in worker processes.

See ``service/API.md`` for the contract. A batch is acknowledged (202) only after its payload
files are fsynced and its row committed; bad input gets a 4xx naming the field and changes
nothing. The routes are in :mod:`service.api` (a router per resource), what they depend on in
:mod:`service.deps`, the ASGI layers in :mod:`service.middleware`, the metrics in
:mod:`service.metrics` and the error handlers in :mod:`service.errors`.
"""

from __future__ import annotations

import json
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from service import errors
from service.api import api_router
from service.api.pages import BrowserKey
from service.deps import Runtime
from service.metrics import Metrics
from service.middleware import AccessLog, Auth, BodyLimit
from service.settings import Settings
from service.store import DataDirLock
from service.stores import open_store, sqlite_dir
from service.workers import WorkerPool

log = logging.getLogger("gmac.service")


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service over ``settings.data_dir`` (the data-directory lock and the workers come with the
    app's lifespan: a second server on the same directory fails to start)."""
    cfg = settings or Settings()
    runtime = Runtime()
    runtime.settings = cfg

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # SQLite: one server per data directory (its lock); PostgreSQL: any number of API processes
        lock = DataDirLock(sqlite_dir(cfg.store_url) or cfg.data_dir)
        if cfg.embedded:
            lock.acquire()
        try:
            store = open_store(cfg.store_url, cfg.blobs_url, data_dir=cfg.data_dir)
            store.purge_dangling()
            removed = store.remove_orphans(cfg.orphan_age_s)
            if removed:
                log.warning("removed %d orphan payload files older than %.0f s", removed, cfg.orphan_age_s)

            def housekeeping() -> None:
                if cfg.payload_retention_s >= 0:
                    store.expire_payloads(cfg.payload_retention_s)

            pool: WorkerPool
            if cfg.workers == "ray":
                from service.raypool import RayPool

                pool = RayPool(store, cfg, housekeeping=housekeeping)
            else:
                pool = WorkerPool(
                    store,
                    cfg.data_dir,
                    cfg.worker_poll_s,
                    idle_s=cfg.worker_idle_s,
                    max_attempts=cfg.max_attempts,
                    housekeeping=housekeeping,
                    store_url=cfg.store_url,
                    blobs=cfg.blobs_url,
                )
            runtime.store, runtime.pool, runtime.lock = store, pool, lock
            app.state.store = store
            app.state.pool = pool
            for rig_id in store.rigs_with_queued():
                pool.ensure(rig_id)
            pool.start()
            try:
                yield
            finally:
                pool.shutdown()
                store.close()
        finally:
            lock.release()

    app = FastAPI(
        title="GMAC calibration service",
        version="1",
        description="Target-free extrinsic calibration of multi-camera RGB-D rigs: frame batches in, "
        "live calibration out. See service/API.md.",
        lifespan=lifespan,
    )
    app.state.runtime = runtime
    app.state.metrics = Metrics(lambda: runtime if hasattr(runtime, "pool") else None)
    errors.install(app, cfg)
    app.include_router(api_router(cfg))
    # added innermost first: BodyLimit, Auth, AccessLog, and outermost the pages' BrowserKey
    app.add_middleware(
        BodyLimit,
        max_bytes=cfg.max_request_bytes,
        timeout_s=cfg.request_timeout_s,
        deadline_s=cfg.body_deadline_s,
        metrics=app.state.metrics,
    )
    app.add_middleware(
        Auth,
        runtime=runtime,
        bootstrap_key=cfg.api_key,
        timeout_s=cfg.request_timeout_s,
        deadline_s=cfg.body_deadline_s,
        insecure_open=cfg.insecure_open,
        router=app.router,
    )
    app.add_middleware(AccessLog, metrics=app.state.metrics)
    app.add_middleware(BrowserKey)
    return app


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document (for tests and docs), without starting anything."""
    doc: dict[str, Any] = json.loads(json.dumps(create_app(Settings()).openapi()))
    return doc
