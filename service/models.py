"""Pydantic models of the API (request bodies and responses), for validation and OpenAPI."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from gmac_graph.priors import WeightlessKind


class CameraIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str = Field(description="1-64 characters of A-Z a-z 0-9 _ . -")
    width: int = Field(description="pixels")
    height: int = Field(description="pixels")
    K: list[list[float]] = Field(description="3x3 pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    dist: list[float] | None = Field(
        default=None,
        description="lens distortion of dist_model: radtan [k1, k2, p1, p2, k3, ...] (4, 5, 8, 12 or 14) "
        "or fisheye [k1, k2, k3, k4]; 422 when not finite or not one to one over the image",
    )
    dist_model: Literal["radtan", "fisheye"] | None = Field(default=None, description="default radtan")
    depth: dict[str, Any] | None = Field(
        default=None,
        description="a depth sensor not registered to colour: {width, height, K, dist?, dist_model?, "
        "T_color_depth (4x4, depth to colour)}; depth images are then of its size",
    )


class RigCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cameras: list[CameraIn]
    reference: str = Field(description="the camera whose frame the calibration is expressed in")
    prior: WeightlessKind = Field(
        default="features", description="features: no weights needed; scene: poses sent with the batches"
    )
    name: str | None = None


class Rig(BaseModel):
    id: str
    name: str | None
    cameras: list[CameraIn]
    reference: str
    prior: str
    created: float
    batches: int = Field(description="acknowledged batches")
    applied: int = Field(description="batches folded into the calibration")
    failed: int
    queued: int
    version: int = Field(description="calibration version (0 before the first batch is folded in)")


class RigList(BaseModel):
    rigs: list[Rig]


class BatchAck(BaseModel):
    batch_id: str
    rig_id: str
    index: int
    status: Literal["queued", "applied", "failed"] = Field(
        description="queued for a new batch; a replayed idempotency key answers the batch's current status"
    )


class BatchStatus(BaseModel):
    batch_id: str
    rig_id: str
    index: int
    t: float
    status: Literal["queued", "applied", "failed"]
    error: str | None = Field(
        description="why it failed, or (still queued) why the last attempt did not finish"
    )
    attempts: int = Field(description="attempts started at applying it (a crash counts)")
    created: float
    applied_at: float | None
    stats: dict[str, Any] | None


class CameraCalibration(BaseModel):
    T_ref_cam: list[list[float]]
    sigma_rot_deg: float | None
    sigma_trans_m: float | None
    cov: list[list[float | None]]
    depth_gain: float | None = Field(default=None, description="measured depth = gain x true + offset")
    depth_offset_m: float | None = None
    sigma_depth_gain: float | None = None
    sigma_depth_offset_m: float | None = None


class Calibration(BaseModel):
    """The ``gmac-calibration/1`` document plus ``version`` and ``rig_id``."""

    model_config = ConfigDict(extra="allow")
    format: Literal["gmac-calibration/1"]
    reference: str
    cameras: dict[str, CameraCalibration]
    prior_source: str
    stats: dict[str, Any]
    version: int
    rig_id: str


class HistoryCamera(BaseModel):
    T_ref_cam: list[list[float]]
    sigma_rot_deg: float | None
    sigma_trans_m: float | None


class HistoryEntry(BaseModel):
    version: int
    batch_index: int
    created: float
    cameras: dict[str, HistoryCamera]


class BatchList(BaseModel):
    batches: list[BatchStatus]
    next: int | None = Field(description="pass as `after` for the next page; null on the last page")


class History(BaseModel):
    versions: list[HistoryEntry]
    next: int | None = Field(description="pass as `after` for the next page; null on the last page")


class Event(BaseModel):
    id: int = Field(description="the cursor: pass the last one as `after`")
    type: Literal["camera_moved", "batch_failed"]
    camera: str | None = Field(description="the camera that moved (null for batch_failed)")
    batch: int
    created: float


class Events(BaseModel):
    events: list[Event]
    next: int | None = Field(description="pass as `after` for the next page; null on the last page")


class AuditEntry(BaseModel):
    id: int
    created: float
    key_id: str = Field(description="the key's id (env: the bootstrap key; open: no keys configured)")
    tenant: str
    action: Literal["rig.create", "rig.delete", "batch.submit", "key.create", "key.revoke"]
    rig_id: str | None
    batch_id: str | None
    request_id: str | None
    detail: str | None


class AuditLog(BaseModel):
    entries: list[AuditEntry]
    next: int | None


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready"]
    checks: dict[str, str]


class ErrorBody(BaseModel):
    detail: str = Field(description="names the field and what was expected")
