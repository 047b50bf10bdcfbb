"""The REST service: FastAPI routes over the durable store; solving happens in worker processes.

See ``service/API.md`` for the contract. A batch is acknowledged (202) only after its payload
files are fsynced and its row committed; bad input gets a 4xx naming the field and changes
nothing.
"""

from __future__ import annotations

import hmac
import json
import threading
import time
from collections import defaultdict
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.models import (
    BatchAck,
    BatchStatus,
    Calibration,
    ErrorBody,
    Events,
    Health,
    History,
    Rig,
    RigCreate,
    RigList,
)
from service.multipart import read_multipart
from service.payload import InputError, check_files, check_rig, parse_meta
from service.settings import Settings
from service.store import QueueFullError, Store
from service.workers import WorkerPool


class BodyTooLargeError(Exception):
    pass


def _err(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": message}, headers=headers)


class ApiError(Exception):
    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = headers


class BodyLimit:
    """413 for bodies over the limit: by ``Content-Length`` up front, and by counting otherwise."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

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
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLargeError()
            return msg

        await self.app(scope, counted, send)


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

    def render(self, store: Store, workers: int) -> str:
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
            "# HELP gmac_rigs Rigs stored.",
            "# TYPE gmac_rigs gauge",
            f"gmac_rigs {len(store.rigs())}",
            "# HELP gmac_workers Live worker processes.",
            "# TYPE gmac_workers gauge",
            f"gmac_workers {workers}",
        ]
        return "\n".join(lines) + "\n"


ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "malformed body (JSON or multipart)"},
    401: {"model": ErrorBody, "description": "missing or wrong X-API-Key (when the service has one)"},
    404: {"model": ErrorBody, "description": "unknown rig or batch"},
    413: {"model": ErrorBody, "description": "body larger than GMAC_MAX_REQUEST_BYTES"},
    415: {"model": ErrorBody, "description": "wrong content type"},
    422: {"model": ErrorBody, "description": "a field is invalid (the message names it)"},
    429: {"model": ErrorBody, "description": "the rig's queue is full; retry after Retry-After seconds"},
}


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {c: ERRORS[c] for c in codes}


# /metrics answers text/plain, but its 401 is JSON like every error (with ``model``, FastAPI would
# document the 401 in the route's text/plain media type)
METRICS_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {
        "description": ERRORS[401]["description"],
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}},
    }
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


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service over ``settings.data_dir`` (workers start with the app's lifespan)."""
    cfg = settings or Settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(cfg.data_dir)
        store.remove_orphans()
        pool = WorkerPool(store, cfg.data_dir, cfg.worker_poll_s)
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

    app = FastAPI(
        title="GMAC calibration service",
        version="1",
        description="Target-free extrinsic calibration of multi-camera RGB-D rigs: frame batches in, "
        "live calibration out. See service/API.md.",
        lifespan=lifespan,
    )

    def store_of(request: Request) -> Store:
        store: Store = request.app.state.store
        return store

    def require_key(request: Request) -> None:
        if cfg.api_key is None:
            return
        given = request.headers.get("x-api-key", "")
        if not hmac.compare_digest(given.encode(), cfg.api_key.encode()):
            raise ApiError(401, "X-API-Key: missing or wrong (this service needs an API key)")

    guarded = [Depends(require_key)]

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return _err(exc.status, exc.message, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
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

    @app.middleware("http")
    async def _observe(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        t0 = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        metrics.observe(request.method, path, response.status_code, time.perf_counter() - t0)
        return response

    app.add_middleware(BodyLimit, max_bytes=cfg.max_request_bytes)

    def rig_or_404(store: Store, rig_id: str) -> dict[str, Any]:
        rig = store.rig(rig_id)
        if rig is None:
            raise ApiError(404, f"rig {rig_id!r}: unknown rig id")
        return rig

    @app.get("/healthz", response_model=Health, tags=["service"])
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get(
        "/metrics",
        response_class=PlainTextResponse,
        dependencies=guarded,
        responses=METRICS_ERRORS,
        tags=["service"],
    )
    def get_metrics(request: Request) -> str:
        return metrics.render(store_of(request), request.app.state.pool.alive())

    @app.post(
        "/rigs",
        status_code=201,
        response_model=Rig,
        dependencies=guarded,
        responses=_errors(400, 401, 413, 422),
        tags=["rigs"],
    )
    def create_rig(body: RigCreate, request: Request) -> dict[str, Any]:
        config = check_rig(body.model_dump(), cfg.max_cameras, cfg.max_pixels)
        store = store_of(request)
        rig_id = store.create_rig(config, config.get("name"))
        return rig_or_404(store, rig_id)

    @app.get("/rigs", response_model=RigList, dependencies=guarded, responses=_errors(401), tags=["rigs"])
    def list_rigs(request: Request) -> dict[str, Any]:
        return {"rigs": store_of(request).rigs()}

    @app.get(
        "/rigs/{rig_id}", response_model=Rig, dependencies=guarded, responses=_errors(401, 404), tags=["rigs"]
    )
    def get_rig(rig_id: str, request: Request) -> dict[str, Any]:
        return rig_or_404(store_of(request), rig_id)

    @app.delete(
        "/rigs/{rig_id}", status_code=204, dependencies=guarded, responses=_errors(401, 404), tags=["rigs"]
    )
    def delete_rig(rig_id: str, request: Request) -> Response:
        store = store_of(request)
        rig_or_404(store, rig_id)
        request.app.state.pool.stop(rig_id)
        store.delete_rig(rig_id)
        return Response(status_code=204)

    @app.post(
        "/rigs/{rig_id}/batches",
        status_code=202,
        response_model=BatchAck,
        dependencies=guarded,
        responses=_errors(400, 401, 404, 413, 415, 422, 429),
        openapi_extra=BATCH_BODY,
        tags=["batches"],
    )
    async def submit_batch(rig_id: str, request: Request) -> Any:
        store = store_of(request)
        rig = await run_in_threadpool(store.rig, rig_id)
        if rig is None:
            raise ApiError(404, f"rig {rig_id!r}: unknown rig id")
        ctype = request.headers.get("content-type", "")
        if not ctype.startswith("multipart/form-data"):
            metrics.rejected += 1
            raise ApiError(415, f"body: expected multipart/form-data, got {ctype or 'no content type'}")
        try:
            parts = await read_multipart(ctype, request.stream(), max_parts=2 * cfg.max_cameras + 4)
        except Exception as exc:
            metrics.rejected += 1
            if _caused_by(exc, BodyTooLargeError):
                raise BodyTooLargeError() from exc
            raise ApiError(400, f"body: malformed multipart/form-data ({exc})") from exc
        try:
            meta_text: str | None = None
            files: dict[str, bytes] = {}
            for part in parts:
                if part.name == "meta":
                    meta_text = part.data.decode("utf-8", errors="replace")
                elif part.filename is not None:
                    if part.name in files:
                        raise InputError(f"{part.name}: sent twice")
                    files[part.name] = bytes(part.data)
                else:
                    raise InputError(
                        f"{part.name}: unexpected field (expected meta, image.<camera id>, depth.<camera id>)"
                    )
            accepted = await run_in_threadpool(_accept, store, rig, meta_text, files)
        except InputError:
            metrics.rejected += 1
            raise
        ack, is_new = accepted
        if is_new:
            metrics.acknowledged += 1
        request.app.state.pool.ensure(rig_id)
        return JSONResponse(status_code=202, content=ack)

    def _accept(store: Store, rig: dict[str, Any], meta_text: str | None, files: dict[str, bytes]) -> Any:
        config = store.rig_config(rig["id"])
        if config is None:
            raise ApiError(404, f"rig {rig['id']!r}: unknown rig id")
        meta = parse_meta(meta_text, config, first_batch=rig["batches"] == 0)
        stored = check_files(files, config, meta)
        key = meta.pop("idempotency_key")
        try:
            return store.add_batch(rig["id"], meta["t"], meta, stored, key, cfg.queue_length)
        except QueueFullError as exc:
            raise ApiError(
                429,
                f"rig {rig['id']!r}: {cfg.queue_length} batches are already waiting; retry later",
                headers={"Retry-After": "1"},
            ) from exc

    @app.get(
        "/rigs/{rig_id}/batches/{batch_id}",
        response_model=BatchStatus,
        dependencies=guarded,
        responses=_errors(401, 404),
        tags=["batches"],
    )
    def get_batch(rig_id: str, batch_id: str, request: Request) -> dict[str, Any]:
        store = store_of(request)
        rig_or_404(store, rig_id)
        row = store.batch(rig_id, batch_id)
        if row is None:
            raise ApiError(404, f"batch {batch_id!r}: no such batch in rig {rig_id!r}")
        return row.public()

    @app.get(
        "/rigs/{rig_id}/calibration",
        response_model=Calibration,
        dependencies=guarded,
        responses=_errors(401, 404),
        tags=["calibration"],
    )
    def get_calibration(rig_id: str, request: Request) -> Any:
        store = store_of(request)
        rig_or_404(store, rig_id)
        doc = store.calibration(rig_id)
        if doc is None:
            raise ApiError(404, f"rig {rig_id!r}: no calibration yet (no batch has been folded in)")
        return JSONResponse(content=doc)

    @app.get(
        "/rigs/{rig_id}/calibration/history",
        response_model=History,
        dependencies=guarded,
        responses=_errors(401, 404),
        tags=["calibration"],
    )
    def get_history(rig_id: str, request: Request) -> Any:
        store = store_of(request)
        rig_or_404(store, rig_id)
        return JSONResponse(content={"versions": store.history(rig_id)})

    @app.get(
        "/rigs/{rig_id}/events",
        response_model=Events,
        dependencies=guarded,
        responses=_errors(401, 404),
        tags=["calibration"],
    )
    def get_events(rig_id: str, request: Request) -> dict[str, Any]:
        store = store_of(request)
        rig_or_404(store, rig_id)
        return {"events": store.events(rig_id)}

    return app


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document (for tests and docs), without starting anything."""
    doc: dict[str, Any] = json.loads(json.dumps(create_app(Settings()).openapi()))
    return doc
