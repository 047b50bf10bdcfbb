"""Pydantic models of the API (request bodies and responses), for validation and OpenAPI."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class CameraIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str = Field(description="1-64 characters of A-Z a-z 0-9 _ . -")
    width: int = Field(description="pixels")
    height: int = Field(description="pixels")
    K: list[list[float]] = Field(description="3x3 pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")


class RigCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cameras: list[CameraIn]
    reference: str = Field(description="the camera whose frame the calibration is expressed in")
    prior: Literal["features", "scene"] = Field(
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
    status: Literal["queued"]


class BatchStatus(BaseModel):
    batch_id: str
    rig_id: str
    index: int
    t: float
    status: Literal["queued", "applied", "failed"]
    error: str | None
    created: float
    applied_at: float | None
    stats: dict[str, Any] | None


class CameraCalibration(BaseModel):
    T_ref_cam: list[list[float]]
    sigma_rot_deg: float | None
    sigma_trans_m: float | None
    cov: list[list[float | None]]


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


class History(BaseModel):
    versions: list[HistoryEntry]


class Event(BaseModel):
    type: Literal["camera_moved"]
    camera: str
    batch: int
    created: float


class Events(BaseModel):
    events: list[Event]


class Health(BaseModel):
    status: Literal["ok"]


class ErrorBody(BaseModel):
    detail: str = Field(description="names the field and what was expected")
