"""Batches: upload (202 once the payload is fsynced and its row committed), list, read."""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from service.deps import (
    CURSOR_MAX,
    PAGE_MAX,
    AuditDep,
    CallerRig,
    Limit,
    PoolDep,
    SettingsDep,
    StoreDep,
    WriteKey,
    page_next,
)
from service.errors import ApiError, BodyTimeoutError, BodyTooLargeError, caused_by, errors
from service.middleware import drain
from service.models import BatchAck, BatchList, BatchStatus
from service.multipart import read_multipart
from service.payload import InputError, check_files, parse_meta
from service.settings import Settings
from service.store import IdempotencyConflictError, QueueFullError, RigGoneError, Store

router = APIRouter(tags=["batches"])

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


def retry_after(store: Store, rig_id: str) -> str:
    """Seconds until the rig's queue frees a slot, from its measured drain rate (the mean time
    between its recent completions), 2 s before any batch has finished."""
    drain_s = store.drain_seconds(rig_id)
    return str(max(1, min(300, math.ceil(drain_s if drain_s is not None else 2.0))))


def queue_full(store: Store, rig_id: str, cfg: Settings) -> ApiError:
    return ApiError(
        429,
        f"rig {rig_id!r}: {cfg.queue_length} batches are already waiting; retry later",
        headers={"Retry-After": retry_after(store, rig_id)},
    )


@router.post(
    "/rigs/{rig_id}/batches",
    status_code=202,
    response_model=BatchAck,
    responses=errors(400, 401, 403, 404, 408, 409, 413, 415, 422, 429, 503, 507),
    openapi_extra=BATCH_BODY,
)
async def submit_batch(
    rig_id: str,
    request: Request,
    rig: CallerRig,
    store: StoreDep,
    pool: PoolDep,
    cfg: SettingsDep,
    principal: WriteKey,
    audit: AuditDep,
) -> Any:
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        raise ApiError(415, f"body: expected multipart/form-data, got {ctype or 'no content type'}")
    if rig["queued"] >= cfg.queue_length:  # refused before the upload is read, let alone written
        await drain(request.receive, cfg.request_timeout_s, cfg.body_deadline_s)
        raise await run_in_threadpool(queue_full, store, rig_id, cfg)
    try:
        parts = await read_multipart(ctype, request.stream(), max_parts=2 * cfg.max_cameras + 4)
    except Exception as exc:
        if caused_by(exc, BodyTooLargeError):
            raise BodyTooLargeError() from exc
        timeout = caused_by(exc, BodyTimeoutError)
        if isinstance(timeout, BodyTimeoutError):
            raise timeout from exc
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
    ack, is_new = await run_in_threadpool(_accept, store, cfg, rig, meta_text, files, audit)
    if is_new:
        request.app.state.metrics.acknowledged.inc()
    pool.ensure(rig_id, force=True)
    return JSONResponse(status_code=202, content=ack)


def _accept(
    store: Store,
    cfg: Settings,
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
        raise queue_full(store, rig["id"], cfg) from exc
    except RigGoneError as exc:
        raise ApiError(404, f"rig {rig['id']!r}: unknown rig id (deleted while the batch arrived)") from exc
    except IdempotencyConflictError as exc:
        raise ApiError(
            409,
            f"meta.idempotency_key: {key!r} was used for batch {exc.batch_id!r} with different content "
            "(a retry must resend the same batch; use a new key for a new batch)",
        ) from exc


BatchAfter = Annotated[
    int, Query(ge=-1, le=CURSOR_MAX, description="the previous page's `next` (-1: from the start)")
]
StatusFilter = Annotated[str | None, Query(pattern="^(queued|applied|failed)$")]


@router.get("/rigs/{rig_id}/batches", response_model=BatchList, responses=errors(401, 404, 422))
def list_batches(
    rig_id: str,
    rig: CallerRig,
    store: StoreDep,
    status: StatusFilter = None,
    after: BatchAfter = -1,
    limit: Limit = PAGE_MAX,
) -> dict[str, Any]:
    rows = [r.public() for r in store.batches(rig_id, status, after, limit)]
    return {"batches": rows, "next": page_next(rows, limit, "index")}


@router.get("/rigs/{rig_id}/batches/{batch_id}", response_model=BatchStatus, responses=errors(401, 404))
def get_batch(rig_id: str, batch_id: str, rig: CallerRig, store: StoreDep) -> dict[str, Any]:
    row = store.batch(rig_id, batch_id)
    if row is None:
        raise ApiError(404, f"batch {batch_id!r}: no such batch in rig {rig_id!r}")
    return row.public()
