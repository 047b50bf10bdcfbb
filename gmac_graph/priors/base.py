"""What every prior provider returns, and the interface it implements."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from gmac_graph.solve import RigBatch

FloatArray = NDArray[np.float64]


class PriorError(Exception):
    """A prior that cannot be produced (names the field, file or install step at fault)."""


@dataclass
class PriorEstimate:
    """Initial poses for a batch: per camera ``T_ref_cam`` (the batch's reference at the
    identity), a 1-sigma rotation (deg) and translation (m) (``inf`` for a camera the provider
    could not place), whether translations are metric, and optionally a depth map per camera
    (metres, or the network's units when not metric)."""

    T_ref_cam: list[FloatArray]
    sigma_rot_deg: list[float]
    sigma_trans_m: list[float]
    metric: bool
    depth: list[FloatArray | None] | None = None
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def placed(self) -> list[bool]:
        return [bool(np.isfinite(s)) for s in self.sigma_trans_m]


class PriorProvider(Protocol):
    """Anything that turns a batch into initial poses."""

    name: str

    def estimate(self, batch: RigBatch) -> PriorEstimate: ...
