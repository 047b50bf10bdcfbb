"""The REST service: FastAPI routes over the durable store; solving happens in worker processes.

See ``service/API.md`` for the contract. A batch is acknowledged (202) only after its payload
files are fsynced and its row committed; bad input gets a 4xx naming the field and changes
nothing.

Three pure ASGI layers wrap the routes, outermost first: :class:`AccessLog` (request id, one JSON
log line and the metrics per request, and a JSON 500 for anything a route let escape, so a server
error is both counted and shaped like every other error), :class:`Auth` (the key is resolved and
its role checked *before* any body is read, on every route but ``/healthz`` and ``/readyz``,
documentation included) and :class:`BodyLimit` (413 for oversize bodies, 408 for stalled ones).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import re
import sqlite3
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import view
from service.models import (
    AuditLog,
    BatchAck,
    BatchList,
    BatchStatus,
    Calibration,
    ErrorBody,
    Events,
    Health,
    History,
    Ready,
    Rig,
    RigCreate,
    RigList,
)
from service.multipart import read_multipart
from service.payload import InputError, check_files, check_rig, parse_meta
from service.settings import Settings
from service.store import (
    DataDirLock,
    IdempotencyConflictError,
    QueueFullError,
    RigGoneError,
    Store,
    hash_key,
    is_disk_full,
)
from service.stores import open_store, sqlite_dir
from service.workers import WorkerPool

access_log = logging.getLogger("gmac.access")
log = logging.getLogger("gmac.service")
REQUEST_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")
OPEN_PATHS = {"/healthz", "/readyz"}
ADMIN_PATHS = {"/metrics", "/audit"}
BATCH_ROUTE = "/rigs/{rig_id}/batches"
PAGE_MAX = 1000
OPEN_RECHECK_S = 1.0
CURSOR_MAX = 2**62  # SQLite integers are 64-bit


class BodyTooLargeError(Exception):
    pass


class BodyTimeoutError(Exception):
    pass


def _err(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": message}, headers=headers)


class ApiError(Exception):
    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = headers


@dataclass(frozen=True)
class Principal:
    """Who is asking: a key's id, its tenant (whose rigs it sees) and its role."""

    key_id: str
    tenant: str
    role: str

    @property
    def scope(self) -> str | None:
        """The tenant whose rigs this principal sees (None: every rig, for an admin)."""
        return None if self.role == "admin" else self.tenant


OPEN = Principal("open", "default", "admin")  # no key configured anywhere: a laptop
BOOTSTRAP = Principal("env", "default", "admin")


class Runtime:
    """What the lifespan builds and the middlewares need (they exist before it runs)."""

    store: Store
    pool: WorkerPool
    lock: DataDirLock


async def _drain(receive: Receive, timeout: float) -> None:
    """Read and discard the rest of a body (nothing kept), so a refused upload's client reads the
    answer instead of a reset connection."""
    while True:
        try:
            msg = await asyncio.wait_for(receive(), timeout)
        except (TimeoutError, BodyTooLargeError):
            return
        if msg["type"] != "http.request" or not msg.get("more_body", False):
            return


class BodyLimit:
    """413 for bodies over the limit (by ``Content-Length`` up front, and by counting otherwise);
    a body that sends nothing for ``timeout_s`` raises :class:`BodyTimeoutError` (408)."""

    def __init__(self, app: ASGIApp, max_bytes: int, timeout_s: float) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None:
            if not length.isdigit():
                await _err(400, "Content-Length: expected a number of bytes")(scope, receive, send)
                return
            if int(length) > self.max_bytes:
                await _err(413, f"body: {int(length)} bytes exceeds the limit of {self.max_bytes}")(
                    scope, receive, send
                )
                return
        seen = 0

        async def counted() -> Message:
            nonlocal seen
            try:
                msg = await asyncio.wait_for(receive(), self.timeout_s)
            except TimeoutError as exc:
                raise BodyTimeoutError() from exc
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLargeError()
            return msg

        await self.app(scope, counted, send)


class Auth:
    """Resolves ``X-API-Key`` to a :class:`Principal` (in ``scope["gmac.principal"]``) and checks
    its role against the method before the route runs, so nothing of the body is parsed for a
    caller who may not send it. Keys: the bootstrap key of the settings (admin) and the hashed keys
    in the database; with neither, the service is open (every caller an admin)."""

    def __init__(
        self, app: ASGIApp, runtime: Runtime, bootstrap_key: str | None, timeout_s: float, router: Any
    ) -> None:
        self.app = app
        self.runtime = runtime
        self.router = router
        self.bootstrap_hash = hash_key(bootstrap_key) if bootstrap_key else None
        self.timeout_s = timeout_s
        self._open_until = 0.0  # monotonic time until which "no keys anywhere" is taken as known

    def resolve(self, given: str | None) -> Principal | None:
        if given:
            if self.bootstrap_hash is not None and hmac.compare_digest(hash_key(given), self.bootstrap_hash):
                return BOOTSTRAP
            row = self.runtime.store.key_by_secret(given)
            return Principal(row.id, row.tenant, row.role) if row is not None else None
        if self.bootstrap_hash is None and self.runtime.store.active_keys() == 0:
            self._open_until = time.monotonic() + OPEN_RECHECK_S
            return OPEN
        return None

    def open_known(self) -> bool:
        """No key anywhere, as checked less than OPEN_RECHECK_S ago (a laptop's requests then skip
        the database and the thread hop; a first key made with `gmac keys` applies within it)."""
        return self.bootstrap_hash is None and time.monotonic() < self._open_until

    def _routed(self, scope: Scope) -> bool:
        """Whether a route takes this method on this path (else the app answers 404 or 405)."""
        return any(route.matches(scope)[0] == Match.FULL for route in self.router.routes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in OPEN_PATHS or not self._routed(scope):
            await self.app(scope, receive, send)  # open, or a 404/405 that reads no body
            return
        headers = dict(scope["headers"])
        given = headers.get(b"x-api-key", b"").decode("latin-1") or None
        principal = (
            OPEN if given is None and self.open_known() else await run_in_threadpool(self.resolve, given)
        )
        denied: tuple[int, str] | None = None
        if principal is None:
            denied = (401, "X-API-Key: missing or wrong (this service needs an API key)")
        elif scope["path"] in ADMIN_PATHS and principal.role != "admin":
            denied = (
                403,
                f"X-API-Key: {scope['path']} needs an admin key (this key's role is {principal.role})",
            )
        elif scope["method"] not in ("GET", "HEAD", "OPTIONS") and principal.role == "read":
            denied = (403, "X-API-Key: this key is read-only (role read); writing needs role write or admin")
        if denied is not None:
            if headers.get(b"content-length", b"0") != b"0" or b"transfer-encoding" in headers:
                await _drain(receive, self.timeout_s)
            await _err(*denied)(scope, receive, send)
            return
        scope["gmac.principal"] = principal
        await self.app(scope, receive, send)


class Metrics:
    """Counters for /metrics (Prometheus text format)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.requests: dict[tuple[str, str, int], int] = defaultdict(int)
        self.seconds: dict[tuple[str, str], float] = defaultdict(float)
        self.acknowledged = 0
        self.rejected = 0

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        with self._lock:
            self.requests[(method, route, status)] += 1
            self.seconds[(method, route)] += seconds
            # acknowledgements are counted by the route (a replay is not a new batch)
            if method == "POST" and route == BATCH_ROUTE and 400 <= status < 500:
                self.rejected += 1

    def render(self, store: Store, pool: WorkerPool) -> str:
        lines = [
            "# HELP gmac_http_requests_total HTTP requests by method, route and status.",
            "# TYPE gmac_http_requests_total counter",
        ]
        with self._lock:
            for (m, r, s), n in sorted(self.requests.items()):
                lines.append(f'gmac_http_requests_total{{method="{m}",route="{r}",status="{s}"}} {n}')
            lines += [
                "# HELP gmac_http_request_seconds_total Time spent answering, by method and route.",
                "# TYPE gmac_http_request_seconds_total counter",
            ]
            for (m, r), sec in sorted(self.seconds.items()):
                lines.append(f'gmac_http_request_seconds_total{{method="{m}",route="{r}"}} {sec:.6f}')
            lines += [
                "# HELP gmac_batches_acknowledged_total Batches acknowledged (202) since start.",
                "# TYPE gmac_batches_acknowledged_total counter",
                f"gmac_batches_acknowledged_total {self.acknowledged}",
                "# HELP gmac_batches_rejected_total Batch uploads refused (4xx) since start.",
                "# TYPE gmac_batches_rejected_total counter",
                f"gmac_batches_rejected_total {self.rejected}",
            ]
        lines += ["# HELP gmac_batches Stored batches by status.", "# TYPE gmac_batches gauge"]
        counts = store.counts()
        for status in ("queued", "applied", "failed"):
            lines.append(f'gmac_batches{{status="{status}"}} {counts.get(status, 0)}')
        lines += [
            "# HELP gmac_batch_retries Attempts beyond the first over stored batches.",
            "# TYPE gmac_batch_retries gauge",
            f"gmac_batch_retries {store.attempt_total()}",
            "# HELP gmac_rigs Rigs stored.",
            "# TYPE gmac_rigs gauge",
            f"gmac_rigs {store.rig_count()}",
            "# HELP gmac_workers Live worker processes.",
            "# TYPE gmac_workers gauge",
            f"gmac_workers {pool.alive()}",
            "# HELP gmac_workers_backing_off Rigs whose worker failed and waits before its next start.",
            "# TYPE gmac_workers_backing_off gauge",
            f"gmac_workers_backing_off {pool.backing_off()}",
            "# HELP gmac_worker_starts_total Worker processes started since start.",
            "# TYPE gmac_worker_starts_total counter",
            f"gmac_worker_starts_total {pool.started}",
            "# HELP gmac_worker_crashes_total Worker processes that exited non-zero since start.",
            "# TYPE gmac_worker_crashes_total counter",
            f"gmac_worker_crashes_total {pool.crashes}",
            "# HELP gmac_worker_start_errors_total Worker processes that could not be started.",
            "# TYPE gmac_worker_start_errors_total counter",
            f"gmac_worker_start_errors_total {pool.start_errors}",
        ]
        return "\n".join(lines) + "\n"


class AccessLog:
    """Outermost layer: a request id (the client's ``X-Request-ID`` if it is a plain token, else a
    new one; echoed back), one structured log line and a metrics observation per request, and a
    JSON 500 for an exception no route handled (logged with its traceback and the request id)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        given = dict(scope["headers"]).get(b"x-request-id", b"").decode("latin-1")
        rid = given if REQUEST_ID.fullmatch(given) else uuid.uuid4().hex[:16]
        scope["gmac.request_id"] = rid
        status = 0
        sent = 0
        started = False

        async def send_with_id(msg: Message) -> None:
            nonlocal status, sent, started
            if msg["type"] == "http.response.start":
                started = True
                status = int(msg["status"])
                msg = {**msg, "headers": [*msg.get("headers", []), (b"x-request-id", rid.encode())]}
            elif msg["type"] == "http.response.body":
                sent += len(msg.get("body", b""))
            await send(msg)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception as exc:
            if started:
                raise
            if _caused_by(exc, BodyTooLargeError):
                response = _err(413, "body: exceeds the size limit")
            elif _caused_by(exc, BodyTimeoutError):
                response = _err(408, "body: the upload stalled (nothing received within the request timeout)")
            else:
                log.exception("request %s: %s %s failed", rid, scope["method"], scope["path"])
                response = _err(500, f"internal error (request id {rid}); the server log has the details")
            await response(scope, receive, send_with_id)
        finally:
            seconds = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.observe(scope["method"], route, status or 500, seconds)
            principal = scope.get("gmac.principal")
            if access_log.isEnabledFor(logging.INFO):
                access_log.info(
                    json.dumps(
                        {
                            "ts": round(time.time(), 3),
                            "request_id": rid,
                            "method": scope["method"],
                            "path": scope["path"],
                            "route": route,
                            "status": status or 500,
                            "ms": round(seconds * 1000, 2),
                            "bytes_out": sent,
                            "key": getattr(principal, "key_id", None),
                            "client": (scope.get("client") or ("", 0))[0],
                        }
                    )
                )


ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "malformed body (JSON or multipart)"},
    401: {"model": ErrorBody, "description": "missing or wrong X-API-Key (when the service has keys)"},
    403: {"model": ErrorBody, "description": "the key's role does not allow this (read-only, not admin)"},
    404: {"model": ErrorBody, "description": "unknown rig or batch (or one another key's tenant owns)"},
    408: {"model": ErrorBody, "description": "the upload stalled longer than GMAC_REQUEST_TIMEOUT_S"},
    409: {"model": ErrorBody, "description": "the idempotency key was used for a different batch"},
    413: {"model": ErrorBody, "description": "body larger than GMAC_MAX_REQUEST_BYTES"},
    415: {"model": ErrorBody, "description": "wrong content type"},
    422: {"model": ErrorBody, "description": "a field is invalid (the message names it)"},
    429: {"model": ErrorBody, "description": "the rig's queue is full; retry after Retry-After seconds"},
    503: {"model": ErrorBody, "description": "storage refused a write; retry after Retry-After seconds"},
    507: {"model": ErrorBody, "description": "the disk is full"},
}


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {c: ERRORS[c] for c in codes}


# /metrics answers text/plain, but its 401/403 are JSON like every error (with ``model``, FastAPI would
# document the 401 in the route's text/plain media type)
METRICS_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {
        "description": ERRORS[code]["description"],
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}},
    }
    for code in (401, 403)
}


BATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["meta"],
                    "properties": {
                        "meta": {
                            "type": "string",
                            "description": 'JSON: {"t": float, "depth_scale": {cam: units per metre}, '
                            '"priors": {cam: 4x4 T_ref_cam}, "idempotency_key": str}',
                        },
                    },
                    "additionalProperties": {
                        "type": "string",
                        "format": "binary",
                        "description": "image.<camera id> (PNG/JPEG) and optional depth.<camera id> "
                        "(16-bit PNG or float32 .npy in metres)",
                    },
                }
            }
        },
    }
}


def _caused_by(exc: BaseException, cls: type[BaseException]) -> bool:
    """Whether ``exc`` is, wraps (an exception group) or was raised from a ``cls``."""
    if isinstance(exc, cls):
        return True
    if isinstance(exc, BaseExceptionGroup):
        return any(_caused_by(e, cls) for e in exc.exceptions)
    inner = exc.__cause__ or exc.__context__
    return inner is not None and _caused_by(inner, cls)


def _allowed_methods(app: FastAPI, scope: Scope) -> str:
    """Every method of every route whose path matches the request's (for a 405's ``Allow``): FastAPI
    has one route per method, and Starlette's 405 names only the first route's methods."""
    methods: set[str] = set()
    for route in app.router.routes:
        match, _ = route.matches(scope)
        if match != Match.NONE:
            methods |= getattr(route, "methods", None) or set()
    return ", ".join(sorted(methods))


def _location(loc: tuple[Any, ...]) -> str:
    parts = [str(p) for p in loc if p not in ("body",)]
    return ".".join(parts) or "body"


def _page(rows: list[dict[str, Any]], limit: int, cursor: str) -> Any:
    """``next``: the cursor of the last row when the page is full (there may be more), else None."""
    return rows[-1][cursor] if len(rows) == limit and rows else None


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service over ``settings.data_dir`` (the data-directory lock and the workers come with the
    app's lifespan: a second server on the same directory fails to start)."""
    cfg = settings or Settings()
    metrics = Metrics()
    runtime = Runtime()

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

    def store_of(request: Request) -> Store:
        return runtime.store

    def who(request: Request) -> Principal:
        principal: Principal = request.scope.get("gmac.principal", OPEN)
        return principal

    def audit_of(request: Request) -> dict[str, Any]:
        p = who(request)
        return {"key_id": p.key_id, "tenant": p.tenant, "request_id": request.scope.get("gmac.request_id")}

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return _err(exc.status, exc.message, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if _caused_by(exc, BodyTooLargeError):
            return _err(413, f"body: exceeds the limit of {cfg.max_request_bytes} bytes")
        if _caused_by(exc, BodyTimeoutError):
            return _err(408, f"body: the upload stalled (nothing received for {cfg.request_timeout_s:g} s)")
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = _allowed_methods(request.app, request.scope)
        return _err(exc.status_code, str(exc.detail), headers)

    @app.exception_handler(InputError)
    async def _input_error(request: Request, exc: InputError) -> JSONResponse:
        return _err(exc.status, exc.message)

    @app.exception_handler(BodyTooLargeError)
    async def _too_large(request: Request, exc: BodyTooLargeError) -> JSONResponse:
        return _err(413, f"body: exceeds the limit of {cfg.max_request_bytes} bytes")

    @app.exception_handler(BodyTimeoutError)
    async def _stalled(request: Request, exc: BodyTimeoutError) -> JSONResponse:
        return _err(408, f"body: the upload stalled (nothing received for {cfg.request_timeout_s:g} s)")

    async def _storage(request: Request, exc: Exception) -> JSONResponse:
        rid = request.scope.get("gmac.request_id")
        log.error("request %s: storage refused a write: %s", rid, exc)
        if is_disk_full(exc):
            return _err(507, f"storage: the disk is full ({exc}); nothing was stored")
        return _err(503, f"storage: a write failed ({exc}); nothing was stored", {"Retry-After": "5"})

    app.add_exception_handler(OSError, _storage)
    app.add_exception_handler(sqlite3.OperationalError, _storage)
    try:  # the PostgreSQL store's connection refused (cluster mode; psycopg is optional)
        import psycopg

        app.add_exception_handler(psycopg.OperationalError, _storage)
    except ImportError:
        pass

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        first = errs[0] if errs else {"loc": ("body",), "msg": "invalid", "type": ""}
        if first.get("type") == "json_invalid":
            ctx = first.get("ctx")
            why = ctx.get("error", first["msg"]) if isinstance(ctx, dict) else first["msg"]
            return _err(400, f"body: not valid JSON ({why})")
        where = _location(tuple(first.get("loc", ())))
        return _err(422, f"{where}: {first['msg']}")

    app.add_middleware(BodyLimit, max_bytes=cfg.max_request_bytes, timeout_s=cfg.request_timeout_s)
    app.add_middleware(
        Auth, runtime=runtime, bootstrap_key=cfg.api_key, timeout_s=cfg.request_timeout_s, router=app.router
    )
    app.add_middleware(AccessLog, metrics=metrics)

    def rig_or_404(store: Store, rig_id: str, request: Request) -> dict[str, Any]:
        rig = store.rig(rig_id, who(request).scope)
        if rig is None:
            raise ApiError(404, f"rig {rig_id!r}: unknown rig id")
        return rig

    Limit = Query(default=PAGE_MAX, ge=1, le=PAGE_MAX, description="rows per page")
    After = Query(
        default=0, ge=0, le=CURSOR_MAX, description="the previous page's `next` (0: from the start)"
    )

    @app.get("/healthz", response_model=Health, tags=["service"])
    def healthz() -> dict[str, str]:
        """Liveness: the process answers (see /readyz for whether it can take work)."""
        return {"status": "ok"}

    @app.get(
        "/readyz",
        response_model=Ready,
        responses={
            503: {"model": ErrorBody, "description": "not ready (the detail says which check failed)"}
        },
        tags=["service"],
    )
    def readyz() -> Any:
        """Readiness: the data directory is this server's, the store takes writes, workers start."""
        checks: dict[str, str] = {}
        try:
            runtime.store.writable()
            checks["store"] = "writable"
        except Exception as exc:
            checks["store"] = f"not writable: {type(exc).__name__}: {exc}"
        if cfg.embedded:
            checks["data_dir_lock"] = "held" if runtime.lock.held else "not held"
        why = runtime.pool.startable()
        checks["workers"] = "startable" if why is None else f"the last start failed: {why}"
        bad = [f"{k}: {v}" for k, v in checks.items() if v not in ("writable", "held", "startable")]
        if bad:
            return _err(503, "not ready: " + "; ".join(bad), {"Retry-After": "5"})
        return {"status": "ready", "checks": checks}

    @app.get(
        "/metrics",
        response_class=PlainTextResponse,
        responses=METRICS_ERRORS,
        tags=["service"],
    )
    def get_metrics(request: Request) -> str:
        return metrics.render(store_of(request), runtime.pool)

    @app.get("/audit", response_model=AuditLog, responses=_errors(401, 403, 422), tags=["service"])
    def get_audit(request: Request, after: int = After, limit: int = Limit) -> Any:
        """Who created, deleted or wrote to which rig (admin keys only), oldest first."""
        rows = store_of(request).audit_log(None, after, limit)
        return {"entries": rows, "next": _page(rows, limit, "id")}

    @app.post(
        "/rigs",
        status_code=201,
        response_model=Rig,
        responses=_errors(400, 401, 403, 413, 422),
        tags=["rigs"],
    )
    def create_rig(body: RigCreate, request: Request) -> dict[str, Any]:
        config = check_rig(body.model_dump(), cfg.max_cameras, cfg.max_pixels)
        store = store_of(request)
        p = who(request)
        rig_id = store.create_rig(config, config.get("name"), p.tenant)
        store.audit(action="rig.create", rig_id=rig_id, **audit_of(request))
        return rig_or_404(store, rig_id, request)

    @app.get("/rigs", response_model=RigList, responses=_errors(401), tags=["rigs"])
    def list_rigs(request: Request) -> dict[str, Any]:
        return {"rigs": store_of(request).rigs(who(request).scope)}

    @app.get("/rigs/{rig_id}", response_model=Rig, responses=_errors(401, 404), tags=["rigs"])
    def get_rig(rig_id: str, request: Request) -> dict[str, Any]:
        return rig_or_404(store_of(request), rig_id, request)

    @app.delete("/rigs/{rig_id}", status_code=204, responses=_errors(401, 403, 404), tags=["rigs"])
    def delete_rig(rig_id: str, request: Request) -> Response:
        store = store_of(request)
        rig_or_404(store, rig_id, request)
        runtime.pool.stop(rig_id)
        if not store.delete_rig(rig_id, audit=audit_of(request)):
            raise ApiError(404, f"rig {rig_id!r}: unknown rig id")
        runtime.pool.stop(rig_id)  # one an upload racing the delete may have started
        return Response(status_code=204)

    def retry_after(store: Store, rig_id: str) -> str:
        """Seconds until the rig's queue frees a slot, from its measured drain rate (the mean time
        between its recent completions), 2 s before any batch has finished."""
        drain = store.drain_seconds(rig_id)
        return str(max(1, min(300, math.ceil(drain if drain is not None else 2.0))))

    def queue_full(store: Store, rig_id: str) -> ApiError:
        return ApiError(
            429,
            f"rig {rig_id!r}: {cfg.queue_length} batches are already waiting; retry later",
            headers={"Retry-After": retry_after(store, rig_id)},
        )

    @app.post(
        "/rigs/{rig_id}/batches",
        status_code=202,
        response_model=BatchAck,
        responses=_errors(400, 401, 403, 404, 408, 409, 413, 415, 422, 429, 503, 507),
        openapi_extra=BATCH_BODY,
        tags=["batches"],
    )
    async def submit_batch(rig_id: str, request: Request) -> Any:
        store = store_of(request)
        scope = who(request).scope
        rig = await run_in_threadpool(store.rig, rig_id, scope)
        if rig is None:
            raise ApiError(404, f"rig {rig_id!r}: unknown rig id")
        ctype = request.headers.get("content-type", "")
        if not ctype.startswith("multipart/form-data"):
            raise ApiError(415, f"body: expected multipart/form-data, got {ctype or 'no content type'}")
        if rig["queued"] >= cfg.queue_length:  # refused before the upload is read, let alone written
            await _drain(request.receive, cfg.request_timeout_s)
            raise await run_in_threadpool(queue_full, store, rig_id)
        try:
            parts = await read_multipart(ctype, request.stream(), max_parts=2 * cfg.max_cameras + 4)
        except Exception as exc:
            if _caused_by(exc, BodyTooLargeError):
                raise BodyTooLargeError() from exc
            if _caused_by(exc, BodyTimeoutError):
                raise BodyTimeoutError() from exc
            raise ApiError(400, f"body: malformed multipart/form-data ({exc})") from exc
        meta_text: str | None = None
        files: dict[str, bytes] = {}
        for part in parts:
            if part.name == "meta" and part.filename is None:
                if meta_text is not None:
                    raise InputError("meta: sent twice (expected one meta field)")
                meta_text = part.data.decode("utf-8", errors="replace")
            elif part.filename is not None:
                if part.name in files:
                    raise InputError(f"{part.name}: sent twice")
                files[part.name] = bytes(part.data)
            else:
                raise InputError(
                    f"{part.name}: unexpected field (expected meta, image.<camera id>, depth.<camera id>)"
                )
        ack, is_new = await run_in_threadpool(_accept, store, rig, meta_text, files, audit_of(request))
        if is_new:
            metrics.acknowledged += 1
        runtime.pool.ensure(rig_id, force=True)
        return JSONResponse(status_code=202, content=ack)

    def _accept(
        store: Store,
        rig: dict[str, Any],
        meta_text: str | None,
        files: dict[str, bytes],
        audit: dict[str, Any],
    ) -> Any:
        config = store.rig_config(rig["id"])
        if config is None:
            raise ApiError(404, f"rig {rig['id']!r}: unknown rig id")
        # priors are required while no batch is applied and none is waiting that could be the
        # first; if a waiting one fails, the worker refuses the next unless it has priors too
        meta = parse_meta(
            meta_text, config, first_batch=rig["applied"] == 0 and store.queued_count(rig["id"]) == 0
        )
        stored = check_files(files, config, meta)
        key = meta.pop("idempotency_key")
        try:
            return store.add_batch(rig["id"], meta["t"], meta, stored, key, cfg.queue_length, audit=audit)
        except QueueFullError as exc:
            raise queue_full(store, rig["id"]) from exc
        except RigGoneError as exc:
            raise ApiError(
                404, f"rig {rig['id']!r}: unknown rig id (deleted while the batch arrived)"
            ) from exc
        except IdempotencyConflictError as exc:
            raise ApiError(
                409,
                f"meta.idempotency_key: {key!r} was used for batch {exc.batch_id!r} with different content "
                "(a retry must resend the same batch; use a new key for a new batch)",
            ) from exc

    @app.get(
        "/rigs/{rig_id}/batches",
        response_model=BatchList,
        responses=_errors(401, 404, 422),
        tags=["batches"],
    )
    def list_batches(
        rig_id: str,
        request: Request,
        status: str | None = Query(default=None, pattern="^(queued|applied|failed)$"),
        after: int = Query(
            default=-1, ge=-1, le=CURSOR_MAX, description="the previous page's `next` (-1: from the start)"
        ),
        limit: int = Limit,
    ) -> dict[str, Any]:
        store = store_of(request)
        rig_or_404(store, rig_id, request)
        rows = [r.public() for r in store.batches(rig_id, status, after, limit)]
        return {"batches": rows, "next": _page(rows, limit, "index")}

    @app.get(
        "/rigs/{rig_id}/batches/{batch_id}",
        response_model=BatchStatus,
        responses=_errors(401, 404),
        tags=["batches"],
    )
    def get_batch(rig_id: str, batch_id: str, request: Request) -> dict[str, Any]:
        store = store_of(request)
        rig_or_404(store, rig_id, request)
        row = store.batch(rig_id, batch_id)
        if row is None:
            raise ApiError(404, f"batch {batch_id!r}: no such batch in rig {rig_id!r}")
        return row.public()

    @app.get(
        "/rigs/{rig_id}/calibration",
        response_model=Calibration,
        responses=_errors(401, 404),
        tags=["calibration"],
    )
    def get_calibration(rig_id: str, request: Request) -> Any:
        store = store_of(request)
        rig_or_404(store, rig_id, request)
        doc = store.calibration(rig_id)
        if doc is None:
            raise ApiError(404, f"rig {rig_id!r}: no calibration yet (no batch has been folded in)")
        return JSONResponse(content=doc)

    @app.get(
        "/rigs/{rig_id}/calibration/history",
        response_model=History,
        responses=_errors(401, 404, 422),
        tags=["calibration"],
    )
    def get_history(rig_id: str, request: Request, after: int = After, limit: int = Limit) -> Any:
        store = store_of(request)
        rig_or_404(store, rig_id, request)
        rows = store.history(rig_id, after, limit)
        return JSONResponse(content={"versions": rows, "next": _page(rows, limit, "version")})

    @app.get(
        "/rigs/{rig_id}/events",
        response_model=Events,
        responses=_errors(401, 404, 422),
        tags=["calibration"],
    )
    def get_events(rig_id: str, request: Request, after: int = After, limit: int = Limit) -> dict[str, Any]:
        store = store_of(request)
        rig_or_404(store, rig_id, request)
        rows = store.events(rig_id, after, limit)
        return {"events": rows, "next": _page(rows, limit, "id")}

    view.install(app, cfg)  # the live pages (service/view.py); last, so its key middleware is outermost
    return app


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document (for tests and docs), without starting anything."""
    doc: dict[str, Any] = json.loads(json.dumps(create_app(Settings()).openapi()))
    return doc
