"""What every prior provider returns, and the interface it implements."""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from gmac_graph.rig import PriorEstimate, RigBatch

__all__ = ["PriorError", "PriorEstimate", "PriorProvider"]

FloatArray = NDArray[np.float64]


class PriorError(Exception):
    """A prior that cannot be produced (names the field, file or install step at fault)."""


class PriorProvider(Protocol):
    """Anything that turns a batch into initial poses."""

    name: str

    def estimate(self, batch: RigBatch) -> PriorEstimate: ...
