"""Frozen option dataclasses: noise models, robust kernels and the solve schedule."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class NoiseOptions:
    """How much each measurement is trusted.

    The depth residual of a point is whitened by ``sqrt(s(z_i)^2 + s(z_j)^2)`` with the
    structured-light model ``s(z) = a + b (z - z0)^2`` (metres), floored; the cycle residual by
    ``cycle_sigma_px`` and weighted by ``lambda_cycle`` (eq. 12 of the paper); keypoints by
    ``keypoint_sigma_px``. Robust kernels act on whitened residuals, per element (Scalar
    reweighting), with thresholds in sigmas.
    """

    depth_sigma_a_m: float = 0.0012
    depth_sigma_b_m: float = 0.0019
    depth_sigma_z0_m: float = 0.4
    depth_sigma_floor_m: float = 0.001
    cycle_sigma_px: float = 1.0
    lambda_cycle: float = 0.05
    keypoint_sigma_px: float = 6.0
    huber_k: float = 1.5
    prior_rot_sigma_deg: float = 5.0
    prior_trans_sigma_m: float = 0.25
    gauge_sigma: float = 1e-6

    def depth_sigma(self, z: FloatArray) -> FloatArray:
        """Per-pixel depth noise (metres) at depth ``z`` (metres)."""
        s = self.depth_sigma_a_m + self.depth_sigma_b_m * (np.asarray(z) - self.depth_sigma_z0_m) ** 2
        out: FloatArray = np.maximum(s, self.depth_sigma_floor_m)
        return out


@dataclass(frozen=True)
class Stage:
    """One level of the coarse-to-fine schedule."""

    smooth_px: float  # depth smoothing for residuals (0 = raw depth)
    gate_m: float  # association gate on |depth residual|
    gate_sigmas: float  # ... or this many sigmas, whichever is larger
    kernel: str  # "huber" or "cauchy"
    keypoint_gate_px: float
    outer_iterations: int
    sigma_floor_m: float = 0.0  # coarse stages whiten by their own scale, not the sensor's
    cycle_gate_px: float = 8.0
    edge_margin_px: float = 12.0  # first association keeps this clear of the target's depth edges
    use_depth: bool = True  # False: a keypoint-only pre-alignment (matches do not depend on the pose)
    point_stride: int = 1  # coarse stages use every n-th sampled point: they only find the basin
    use_cycle: bool = True  # the cycle term at this stage (when the solve uses it at all)


# From a rough start the matched keypoints (whose association does not depend on the pose) pull
# every camera into the depth term's basin before any depth is used.
KEYPOINT_ALIGN = Stage(
    smooth_px=0.0,
    gate_m=0.0,
    gate_sigmas=0.0,
    kernel="cauchy",
    keypoint_gate_px=300.0,
    outer_iterations=2,
    use_depth=False,
)

COARSE_TO_FINE: tuple[Stage, ...] = (
    Stage(
        smooth_px=8.0,
        gate_m=0.40,
        gate_sigmas=0.0,
        kernel="cauchy",
        keypoint_gate_px=80.0,
        outer_iterations=3,
        sigma_floor_m=0.05,
        cycle_gate_px=60.0,
        edge_margin_px=24.0,
    ),
    Stage(
        smooth_px=4.0,
        gate_m=0.30,
        gate_sigmas=0.0,
        kernel="cauchy",
        keypoint_gate_px=40.0,
        outer_iterations=3,
        sigma_floor_m=0.02,
        cycle_gate_px=25.0,
        edge_margin_px=16.0,
    ),
    Stage(
        smooth_px=2.0,
        gate_m=0.30,
        gate_sigmas=4.0,
        kernel="cauchy",
        keypoint_gate_px=30.0,
        outer_iterations=6,
        cycle_gate_px=12.0,
        edge_margin_px=12.0,
    ),
)


@dataclass(frozen=True)
class SolveOptions:
    """The batch solve: which factors, how many points, the schedule and LM's limits."""

    noise: NoiseOptions = field(default_factory=NoiseOptions)
    use_reprojection: bool = True
    use_cycle: bool = True
    use_keypoints: bool = True
    points_per_frame: int = 400  # depth points per camera pair and frame (taken from the pool)
    sample_pool_per_frame: int = 3000  # pixels drawn per camera and frame, in draw order
    cycle_points_per_triplet: int = 250
    max_triplets_per_camera: int = 3
    min_overlap: float = 0.05  # share of a camera's samples that must land on valid depth in the other
    structure_weight: float = 0.5  # share of the sampling mass given to depth structure
    max_keypoints: int = 1000
    lift_smooth_px: float = 2.0  # sampled pixels are lifted with depth smoothed this much (edge-aware)
    min_keypoint_matches: int = 12
    schedule: str = "auto"  # "auto" (coarse to fine, with a keypoint pre-alignment from a rough
    # start) | "fine" (the last stage only) | "coarse" (every stage, no pre-alignment)
    stages: tuple[Stage, ...] = COARSE_TO_FINE  # the schedule's levels, coarse to fine
    rough_median_m: float = 0.05  # "auto": start coarse when the initial median |r| exceeds this
    optimizer: str = "lm"  # "lm" (Levenberg-Marquardt) or "gn" (Gauss-Newton)
    min_edge_margin_px: float = 6.0
    lm_max_iterations: int = 8
    lm_relative_tol: float = 1e-5
    convergence_rot_deg: float = 0.004
    convergence_trans_m: float = 0.0002
    grad_sigma_px: float = 0.0  # Jacobians read depth smoothed at least this much (edge-aware)
    seed: int = 0
