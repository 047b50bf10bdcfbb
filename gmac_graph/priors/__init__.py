"""Prior providers: where a batch's initial poses come from.

* ``features`` (default, no weights): :class:`gmac_graph.priors.features.FeaturesPrior`;
* ``scene``: poses sent with the frames (:class:`gmac_graph.priors.scene_prior.ScenePrior`);
* ``vggt`` and ``mapanything``: multi-view networks loaded from a local checkpoint
  (:mod:`gmac_graph.priors.vggt`, :mod:`gmac_graph.priors.mapanything`), imported lazily.

:func:`make_prior` builds one by name; :func:`to_metric` brings a non-metric estimate to metric
scale against sensor depth.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from gmac_graph.options import NoiseOptions
from gmac_graph.priors.align import metric_scale, rescale
from gmac_graph.priors.base import PriorError, PriorEstimate, PriorProvider
from gmac_graph.rig import RigBatch

WeightlessKind = Literal["features", "scene"]  # priors that need no network weights (the service's)
PriorKind = Literal[WeightlessKind, "vggt", "mapanything"]
PRIOR_KINDS: tuple[str, ...] = get_args(PriorKind)  # every kind, the one spelling of the names
WEIGHTLESS_KINDS: tuple[str, ...] = get_args(WeightlessKind)

__all__ = [
    "PRIOR_KINDS",
    "WEIGHTLESS_KINDS",
    "PriorError",
    "PriorEstimate",
    "PriorKind",
    "PriorProvider",
    "WeightlessKind",
    "make_prior",
    "to_metric",
]


def make_prior(
    kind: str,
    scene_priors: dict[str, NDArray[np.float64]] | None = None,
    checkpoint: Path | None = None,
    device: str = "cpu",
) -> PriorProvider:
    """The provider called ``kind`` (one of :data:`PRIOR_KINDS`)."""
    if kind == "features":
        from gmac_graph.priors.features import FeaturesPrior

        return FeaturesPrior()
    if kind == "scene":
        from gmac_graph.priors.scene_prior import ScenePrior

        return ScenePrior(scene_priors)
    if kind in ("vggt", "mapanything"):
        if checkpoint is None:
            raise PriorError(f"--backbone-checkpoint: required for --prior {kind} (a local checkpoint file)")
        if device not in ("cpu", "cuda"):
            raise PriorError(f"--device: expected 'cpu' or 'cuda', got {device!r}")
        if kind == "vggt":
            from gmac_graph.priors.vggt import VggtPrior

            return VggtPrior(Path(checkpoint), device)
        from gmac_graph.priors.mapanything import MapAnythingPrior

        return MapAnythingPrior(Path(checkpoint), device)
    raise PriorError(f"--prior: expected one of {', '.join(PRIOR_KINDS)}, got {kind!r}")


def to_metric(est: PriorEstimate, batch: RigBatch, noise: NoiseOptions | None = None) -> PriorEstimate:
    """A non-metric estimate rescaled so that its poses agree best with the sensor depth
    (:func:`gmac_graph.priors.align.metric_scale`); unchanged when already metric or when fewer
    than two cameras have depth (then it stays marked non-metric)."""
    if est.metric:
        return est
    scale, share = metric_scale(batch, est.T_ref_cam, noise or NoiseOptions())
    if not np.isfinite(scale):
        return est
    stats = dict(est.stats, metric_scale=scale, metric_scale_share=share)
    return PriorEstimate(
        T_ref_cam=rescale(est.T_ref_cam, scale, batch.reference),
        sigma_rot_deg=est.sigma_rot_deg,
        sigma_trans_m=[s * scale for s in est.sigma_trans_m],
        metric=True,
        depth=None if est.depth is None else [None if d is None else d * scale for d in est.depth],
        stats=stats,
    )
