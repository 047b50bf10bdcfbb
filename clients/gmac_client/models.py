"""Pydantic models of the objects the GMAC service answers with (see ``service/API.md``).

Every model keeps fields the service adds beyond the documented ones (``extra="allow"``), so that
``model_dump()`` returns what the service sent.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field


class _Model(BaseModel):
    model_config = ConfigDict(extra="allow")


class RigCamera(_Model):
    """A camera of a rig, as sent when the rig was created: ``K`` is the 3x3 intrinsic matrix."""

    id: str
    width: int
    height: int
    K: list[list[float]]


class Rig(_Model):
    """A rig: its cameras and how many batches were acknowledged, folded in and failed."""

    id: str
    name: str | None = None
    cameras: list[RigCamera]
    reference: str
    prior: str = "features"
    created: float = 0.0
    batches: int = 0
    applied: int = 0
    failed: int = 0
    queued: int = 0
    version: int = 0

    @property
    def camera_ids(self) -> list[str]:
        """The rig's camera ids, in the order they were declared."""
        return [c.id for c in self.cameras]

    @property
    def settled(self) -> bool:
        """True when every acknowledged batch is folded in (or failed) and a calibration exists."""
        return self.applied + self.failed == self.batches and self.version >= 1


class BatchAck(_Model):
    """The acknowledgement of an uploaded batch (``status`` is ``"queued"``; a retry the service had
    already stored answers the batch's current status)."""

    batch_id: str
    rig_id: str
    index: int
    status: str = "queued"


class BatchStatus(_Model):
    """Where a batch stands: ``status`` is ``"queued"``, ``"applied"`` or ``"failed"``."""

    batch_id: str
    rig_id: str
    index: int
    t: float
    status: str
    error: str | None = None
    attempts: int = 0
    created: float
    applied_at: float | None = None
    stats: dict[str, Any] | None = None


class CameraCalibration(_Model):
    """One camera of a calibration: its pose in the reference frame and its uncertainty.

    Sigmas are ``None`` where the document holds ``null`` (how non-finite values are written).
    ``cov`` is the 6x6 covariance, [rotation, translation].
    """

    T_ref_cam: list[list[float]]
    sigma_rot_deg: float | None = None
    sigma_trans_m: float | None = None
    cov: list[list[float | None]] | None = None


class Calibration(_Model):
    """The ``gmac-calibration/1`` document of a rig plus ``version`` and ``rig_id``.

    ``model_dump()`` returns the whole document as the service sent it (unknown fields included).
    """

    format: str
    reference: str
    cameras: dict[str, CameraCalibration]
    prior_source: str = ""
    stats: dict[str, Any] = Field(default_factory=dict)
    version: int
    rig_id: str

    def T_ref_cam(self, camera_id: str) -> NDArray[np.float64]:
        """The 4x4 pose of ``camera_id`` in the reference camera's frame (float64)."""
        if camera_id not in self.cameras:
            raise KeyError(f"camera_id: unknown camera {camera_id!r} (cameras are {sorted(self.cameras)})")
        return np.asarray(self.cameras[camera_id].T_ref_cam, dtype=np.float64).reshape(4, 4)

    def poses(self) -> dict[str, NDArray[np.float64]]:
        """Every camera's 4x4 ``T_ref_cam``."""
        return {cid: self.T_ref_cam(cid) for cid in self.cameras}

    def document(self) -> dict[str, Any]:
        """The bare ``gmac-calibration/1`` document (without ``version`` and ``rig_id``)."""
        doc = self.model_dump()
        doc.pop("version", None)
        doc.pop("rig_id", None)
        return doc


class HistoryCamera(_Model):
    """One camera of a calibration version in the history."""

    T_ref_cam: list[list[float]]
    sigma_rot_deg: float | None = None
    sigma_trans_m: float | None = None


class HistoryEntry(_Model):
    """One calibration version: the batch that produced it and every camera's pose then."""

    version: int
    batch_index: int
    created: float
    cameras: dict[str, HistoryCamera]

    def T_ref_cam(self, camera_id: str) -> NDArray[np.float64]:
        """The 4x4 pose of ``camera_id`` at this version (float64)."""
        if camera_id not in self.cameras:
            raise KeyError(f"camera_id: unknown camera {camera_id!r} (cameras are {sorted(self.cameras)})")
        return np.asarray(self.cameras[camera_id].T_ref_cam, dtype=np.float64).reshape(4, 4)


class Event(_Model):
    """Something the service noticed, e.g. ``{"type": "camera_moved", "camera": "cam1", "batch": 7}``."""

    type: str
    camera: str | None = None
    batch: int | None = None
    created: float
    id: int | None = None
