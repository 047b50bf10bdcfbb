"""The service's own routes: liveness, readiness and the metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import PlainTextResponse

from service.deps import AdminKey, RuntimeDep
from service.errors import METRICS_ERRORS, error_response
from service.models import ErrorBody, Health, Ready

router = APIRouter(tags=["service"])


@router.get("/healthz", response_model=Health)
def healthz() -> dict[str, str]:
    """Liveness: the process answers (see /readyz for whether it can take work)."""
    return {"status": "ok"}


@router.get(
    "/readyz",
    response_model=Ready,
    responses={503: {"model": ErrorBody, "description": "not ready (the detail says which check failed)"}},
)
def readyz(runtime: RuntimeDep) -> Any:
    """Readiness: the data directory is this server's, the store takes writes, workers start."""
    checks: dict[str, str] = {}
    problems = runtime.store.health(runtime.settings.min_free_bytes)  # writes, free space, refusals
    checks["store"] = "; ".join(problems) or "writable"
    if runtime.settings.embedded:
        checks["data_dir_lock"] = "held" if runtime.lock.held else "not held"
    why = runtime.pool.startable()
    checks["workers"] = "startable" if why is None else f"the last start failed: {why}"
    bad = [f"{k}: {v}" for k, v in checks.items() if v not in ("writable", "held", "startable")]
    if bad:
        return error_response(503, "not ready: " + "; ".join(bad), {"Retry-After": "5"})
    return {"status": "ready", "checks": checks}


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses=METRICS_ERRORS,
)
def get_metrics(request: Request, principal: AdminKey) -> Response:
    return PlainTextResponse(request.app.state.metrics.render())
