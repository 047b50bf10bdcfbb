"""Errors of the service: every one answers JSON ``{"detail": ...}`` naming the field and what was
expected. :func:`install` adds the exception handlers to an app; ``ERRORS`` documents the codes."""

from __future__ import annotations

import logging
import sqlite3
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.models import ErrorBody
from service.payload import InputError
from service.routing import allowed_methods
from service.settings import Settings
from service.store import is_disk_full

log = logging.getLogger("gmac.service")


class BodyTooLargeError(Exception):
    pass


class BodyTimeoutError(Exception):
    """The body stalled (nothing for the idle timeout) or missed its overall deadline."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.message = message
        self.reason = reason  # body_stalled or body_deadline (the metric's label)


CLOSE = {"Connection": "close"}  # a 408's body is still coming: the connection is closed after the answer


def error_response(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": message}, headers=headers)


class ApiError(Exception):
    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = headers


def caused_by(exc: BaseException, cls: type[BaseException]) -> BaseException | None:
    """The ``cls`` that ``exc`` is, wraps (an exception group) or was raised from, else None."""
    if isinstance(exc, cls):
        return exc
    if isinstance(exc, BaseExceptionGroup):
        for e in exc.exceptions:
            found = caused_by(e, cls)
            if found is not None:
                return found
        return None
    inner = exc.__cause__ or exc.__context__
    return caused_by(inner, cls) if inner is not None else None


def _location(loc: tuple[Any, ...]) -> str:
    parts = [str(p) for p in loc if p not in ("body",)]
    return ".".join(parts) or "body"


def install(app: FastAPI, cfg: Settings) -> None:
    """The app's exception handlers."""
    too_large = f"body: exceeds the limit of {cfg.max_request_bytes} bytes"

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status, exc.message, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if caused_by(exc, BodyTooLargeError):
            return error_response(413, too_large)
        timeout = caused_by(exc, BodyTimeoutError)
        if isinstance(timeout, BodyTimeoutError):
            return error_response(408, timeout.message, CLOSE)
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = allowed_methods(request.app.router.routes, request.scope)
        return error_response(exc.status_code, str(exc.detail), headers)

    @app.exception_handler(InputError)
    async def _input_error(request: Request, exc: InputError) -> JSONResponse:
        return error_response(exc.status, exc.message)

    @app.exception_handler(BodyTooLargeError)
    async def _too_large(request: Request, exc: BodyTooLargeError) -> JSONResponse:
        return error_response(413, too_large)

    @app.exception_handler(BodyTimeoutError)
    async def _stalled(request: Request, exc: BodyTimeoutError) -> JSONResponse:
        return error_response(408, exc.message, CLOSE)

    async def _storage(request: Request, exc: Exception) -> JSONResponse:
        rid = request.scope.get("gmac.request_id")
        log.error("request %s: storage refused a write: %s", rid, exc)
        if is_disk_full(exc):
            return error_response(507, f"storage: the disk is full ({exc}); nothing was stored")
        return error_response(
            503, f"storage: a write failed ({exc}); nothing was stored", {"Retry-After": "5"}
        )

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
            return error_response(400, f"body: not valid JSON ({why})")
        where = _location(tuple(first.get("loc", ())))
        return error_response(422, f"{where}: {first['msg']}")


ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "malformed body (JSON or multipart)"},
    401: {"model": ErrorBody, "description": "missing or wrong X-API-Key (when the service has keys)"},
    403: {"model": ErrorBody, "description": "the key's role does not allow this (read-only, not admin)"},
    404: {"model": ErrorBody, "description": "unknown rig or batch (or one another key's tenant owns)"},
    408: {
        "model": ErrorBody,
        "description": "the upload stalled longer than GMAC_REQUEST_TIMEOUT_S, or took longer than "
        "GMAC_BODY_DEADLINE_S in all",
    },
    409: {"model": ErrorBody, "description": "the idempotency key was used for a different batch"},
    413: {"model": ErrorBody, "description": "body larger than GMAC_MAX_REQUEST_BYTES"},
    415: {"model": ErrorBody, "description": "wrong content type"},
    422: {"model": ErrorBody, "description": "a field is invalid (the message names it)"},
    429: {"model": ErrorBody, "description": "the rig's queue is full; retry after Retry-After seconds"},
    503: {"model": ErrorBody, "description": "storage refused a write; retry after Retry-After seconds"},
    507: {"model": ErrorBody, "description": "the disk is full"},
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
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
