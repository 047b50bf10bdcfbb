"""``scene``: poses sent with the frames (the client's own prior, e.g. a network run elsewhere)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import check_pose_matrix, invert
from gmac_graph.options import NoiseOptions
from gmac_graph.priors.base import PriorError, PriorEstimate
from gmac_graph.rig import RigBatch

FloatArray = NDArray[np.float64]


class ScenePrior:
    """Client-sent ``T_ref_cam`` per camera, validated (rigid 4x4, one per camera; the reference
    may be omitted and is the identity). Their confidence is unknown: the weak default sigmas."""

    name = "scene"

    def __init__(self, priors: dict[str, FloatArray] | None, noise: NoiseOptions | None = None) -> None:
        self.priors = priors
        self.noise = noise or NoiseOptions()

    def estimate(self, batch: RigBatch) -> PriorEstimate:
        if not self.priors:
            raise PriorError(
                "priors: the scene has no 'priors' (expected {cam_id: T_ref_cam} for --prior scene)"
            )
        ids = batch.camera_ids
        ref = ids[batch.reference]
        unknown = sorted(set(self.priors) - set(ids))
        if unknown:
            raise PriorError(f"priors: unknown camera id(s) {', '.join(unknown)}")
        missing = [c for c in ids if c not in self.priors and c != ref]
        if missing:
            raise PriorError(f"priors: no prior for camera(s) {', '.join(missing)} (expected one per camera)")
        T = [check_pose_matrix(self.priors.get(c, np.eye(4)), f"priors[{c}]") for c in ids]
        T_ref = invert(T[batch.reference])
        n = len(ids)
        return PriorEstimate(
            T_ref_cam=[T_ref @ Tc for Tc in T],
            sigma_rot_deg=[0.0 if c == batch.reference else self.noise.prior_rot_sigma_deg for c in range(n)],
            sigma_trans_m=[0.0 if c == batch.reference else self.noise.prior_trans_sigma_m for c in range(n)],
            metric=True,
        )
