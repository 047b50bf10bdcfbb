"""Prior factors: a weak pose prior on every non-reference camera, a tight gauge on the reference."""

from __future__ import annotations

import gtsam
import numpy as np

from gmac_graph.options import NoiseOptions


def pose_prior_factor(
    key: int, T_ref_cam: gtsam.Pose3, noise: NoiseOptions, scale: float = 1.0
) -> gtsam.PriorFactorPose3:
    """Weak enough that the data wins: sigmas from ``NoiseOptions`` ([rot rad x3, trans m x3]),
    times ``scale`` (below 1 holds a camera whose pose is already known)."""
    sig = scale * np.array([np.radians(noise.prior_rot_sigma_deg)] * 3 + [noise.prior_trans_sigma_m] * 3)
    return gtsam.PriorFactorPose3(key, T_ref_cam, gtsam.noiseModel.Diagonal.Sigmas(sig))


def gauge_prior_factor(
    key: int, noise: NoiseOptions, at: gtsam.Pose3 | None = None
) -> gtsam.PriorFactorPose3:
    """Pins the reference camera at the identity, or at ``at`` (without it the problem has no
    gauge)."""
    return gtsam.PriorFactorPose3(
        key, gtsam.Pose3() if at is None else at, gtsam.noiseModel.Isotropic.Sigma(6, noise.gauge_sigma)
    )
