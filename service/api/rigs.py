"""Rigs: create, list, read, delete (a tenant sees its own; an admin key every tenant's)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from service.deps import AuditDep, CallerRig, PoolDep, ReadKey, SettingsDep, StoreDep, WriteKey, rig_or_404
from service.errors import ApiError, errors
from service.models import Rig, RigCreate, RigList
from service.payload import check_rig

router = APIRouter(tags=["rigs"])


@router.post("/rigs", status_code=201, response_model=Rig, responses=errors(400, 401, 403, 413, 422))
def create_rig(
    body: RigCreate, store: StoreDep, cfg: SettingsDep, principal: WriteKey, audit: AuditDep
) -> dict[str, Any]:
    config = check_rig(body, cfg.max_cameras, cfg.max_pixels)
    rig_id = store.create_rig(config, config.get("name"), principal.tenant)
    store.audit(action="rig.create", rig_id=rig_id, **audit)
    return rig_or_404(store, rig_id, principal)


@router.get("/rigs", response_model=RigList, responses=errors(401))
def list_rigs(store: StoreDep, principal: ReadKey) -> dict[str, Any]:
    return {"rigs": store.rigs(principal.scope)}


@router.get("/rigs/{rig_id}", response_model=Rig, responses=errors(401, 404))
def get_rig(rig: CallerRig) -> dict[str, Any]:
    return rig


@router.delete("/rigs/{rig_id}", status_code=204, responses=errors(401, 403, 404))
def delete_rig(
    rig_id: str, rig: CallerRig, store: StoreDep, pool: PoolDep, principal: WriteKey, audit: AuditDep
) -> Response:
    pool.stop(rig_id)
    if not store.delete_rig(rig_id, audit=audit):
        raise ApiError(404, f"rig {rig_id!r}: unknown rig id")
    pool.stop(rig_id)  # one an upload racing the delete may have started
    return Response(status_code=204)
