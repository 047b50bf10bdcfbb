"""A rig's calibration, its versions and its events."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.deps import PAGE_MAX, After, CallerRig, Limit, StoreDep, page_next
from service.errors import ApiError, errors
from service.models import Calibration, Events, History

router = APIRouter(tags=["calibration"])


@router.get("/rigs/{rig_id}/calibration", response_model=Calibration, responses=errors(401, 404))
def get_calibration(rig_id: str, rig: CallerRig, store: StoreDep) -> Any:
    doc = store.calibration(rig_id)
    if doc is None:
        raise ApiError(404, f"rig {rig_id!r}: no calibration yet (no batch has been folded in)")
    return JSONResponse(content=doc)


@router.get("/rigs/{rig_id}/calibration/history", response_model=History, responses=errors(401, 404, 422))
def get_history(
    rig_id: str, rig: CallerRig, store: StoreDep, after: After = 0, limit: Limit = PAGE_MAX
) -> Any:
    rows = store.history(rig_id, after, limit)
    return JSONResponse(content={"versions": rows, "next": page_next(rows, limit, "version")})


@router.get("/rigs/{rig_id}/events", response_model=Events, responses=errors(401, 404, 422))
def get_events(
    rig_id: str, rig: CallerRig, store: StoreDep, after: After = 0, limit: Limit = PAGE_MAX
) -> dict[str, Any]:
    rows = store.events(rig_id, after, limit)
    return {"events": rows, "next": page_next(rows, limit, "id")}
