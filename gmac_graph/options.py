"""Frozen option dataclasses: noise models, robust kernels and the solve schedule."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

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
    systematic_relative: float = 0.001  # covariance floor: unmodelled depth error, share of the range
    depth_gain_sigma: float = 0.01  # weak prior on each camera's depth gain (at 1) ...
    depth_offset_sigma_m: float = 0.01  # ... and offset (at 0); the reference's gain is the gauge
    depth_field_sigma: float = 0.005  # weak prior on each depth-scale field coefficient (at 0)
    # the batch solve's covariance (gmac_graph.solve.uncertainty), for what no residual shows: every
    # pair's registration is off by a systematic relative pose of this angle (and this angle times
    # the scene depth) where its rows are independent, plus the second angle for each unit of the
    # pair's design effect above 1 (a fixed depth pattern), in quadrature, independently from pair
    # to pair; plus the pair's own measured image misregistration beyond what the measurement's
    # noise gives (px) ...
    pair_bias_floor_deg: float = 0.012
    pair_bias_deg: float = 0.032
    shift_noise_px: float = 0.5
    # ... and the cluster-robust sandwich scaled by this factor in sigma (measured: the sandwich
    # alone is 2-3x too small in sigma on the sweep's rigs, its tiles fewer than the error's own
    # degrees of freedom and the fit absorbing part of each tile's error)
    sandwich_scale: float = 1.8

    def depth_sigma(self, z: FloatArray) -> FloatArray:
        """Per-pixel depth noise (metres) at depth ``z`` (metres)."""
        s = self.depth_sigma_a_m + self.depth_sigma_b_m * (np.asarray(z) - self.depth_sigma_z0_m) ** 2
        out: FloatArray = np.maximum(s, self.depth_sigma_floor_m)
        return out


@dataclass(frozen=True)
class AssociationOptions:
    """How points are sampled and associated (shared by the batch solve and the engine)."""

    source_points: int = 500  # clean points sampled per camera and frame
    points_per_pair: int = 200  # at most this many per ordered pair and frame
    radius_px: int = 3  # local planes over (2r+1)^2 windows
    gate_m: float = 0.10  # loose association gate on |depth residual|
    gate_sigmas: float = 4.0  # ... then this many sigmas (or 3x the pair's robust spread)
    inlier_sigmas: float = 3.0  # what "agrees" means (move tests, overlap shares)
    min_pair_points: int = 30
    max_pairs_per_camera: int = 4  # covisibility bound: targets per source camera
    min_overlap: float = 0.04  # share of a probe of i's points that must land on j's depth
    photo: bool = True  # photometric rows where both cameras have images
    photo_band: tuple[float, float] = (1.5, 6.0)  # fine band-pass (DoG sigmas, px)
    photo_band_coarse: tuple[float, float] = (3.0, 12.0)
    photo_sigma_floor: float = 0.05  # band-passed units (images are normalized to unit spread)


@dataclass(frozen=True)
class Stage:
    """One level of the schedule: a depth gate, a kernel and which photometric band."""

    gate_m: float
    kernel: str  # "huber" or "cauchy"
    photo: str  # "off" | "coarse" | "fine"
    outer_iterations: int
    keypoint_gate_px: float = 30.0
    use_cycle: bool = False  # the cycle term at this stage (when the solve uses it at all)
    use_depth: bool = True  # False: a keypoint-only pre-alignment
    max_step_deg: float = 0.0  # > 0: each camera's step per association is held within this ...
    max_step_m: float = 0.0  # ... and this (a trust region over re-associations)
    photo_scale: float = 1.0  # the photometric weight at this stage, as a share of the solve's
    lm_iterations: int = 0  # LM iterations per association (0: the solve's lm_max_iterations); wide
    # gates take one or two, as ICP does: a wrong association is not worth converging on
    tolerance_scale: float = 1.0  # the stage ends once every step is under the solve's convergence
    # bounds times this: a coarse stage only has to bring the poses into the next stage's basin


# From a rough start the matched keypoints (whose association does not depend on the pose) pull
# every camera into the depth term's basin before any depth is used.
KEYPOINT_ALIGN = Stage(
    gate_m=0.0, kernel="cauchy", photo="off", outer_iterations=2, keypoint_gate_px=300.0, use_depth=False
)

# The two coarse levels end once every step is under 30x the solve's convergence bounds (0.06 deg,
# 3 mm): what they leave is refined by the next level, and their own optimum at a wide gate is
# biased anyway (measured on 20 rigs of the accuracy benchmark and 8 from rough priors: the same
# errors, 30 % fewer outer iterations; 100x lost accuracy on one rig with artefacts). The last
# level ends under 5x (0.01 deg, 0.5 mm): its steps shrink about tenfold per association, so the
# pass that only confirmed a step under the bounds moved the poses by hundredths of a degree and
# of a millimetre (measured on the accuracy benchmark's 8 synthetic scenes, seeds 100-102: every
# mean within 0.001 deg / 0.03 mm, one outer iteration fewer on most rigs).
COARSE_TO_FINE: tuple[Stage, ...] = (
    Stage(gate_m=0.30, kernel="cauchy", photo="off", outer_iterations=10, keypoint_gate_px=80.0,
          lm_iterations=1, max_step_deg=0.5, max_step_m=0.025, tolerance_scale=30.0),
    Stage(gate_m=0.10, kernel="huber", photo="coarse", outer_iterations=6, keypoint_gate_px=40.0,
          lm_iterations=2, max_step_deg=0.3, max_step_m=0.015, photo_scale=0.25, tolerance_scale=30.0),
    Stage(gate_m=0.05, kernel="huber", photo="fine", outer_iterations=6, use_cycle=True, tolerance_scale=5.0),
)  # fmt: skip


@dataclass(frozen=True)
class SolveOptions:
    """The batch solve: which factors, how points are associated, the schedule and LM's limits."""

    noise: NoiseOptions = field(default_factory=NoiseOptions)
    association: AssociationOptions = field(default_factory=AssociationOptions)
    use_reprojection: bool = True  # the depth (plane-frozen reprojection-depth) factor
    use_cycle: bool = True
    use_keypoints: bool = True
    use_photo: bool = True
    depth_gain: bool = True  # each camera's depth gain estimated (factors/depth_gain.py) ...
    depth_offset: bool = False  # ... and its offset (off: on rigs whose cameras look the same way it
    # trades with the translation along the axis; measured in docs/benchmarks.md, issue 20)
    depth_gain_hold: float = 0.002  # a gain within this of 1 after the second-to-last level is held
    # at 1 for the rest (the data do not show it): free gains on clean rigs cost 0.2-0.8 mm
    depth_gain_max_sigma: float = 0.001  # ... as is one whose marginal sigma there exceeds this
    depth_field: bool = False  # with depth_gain: each camera's smooth relative depth-scale field too
    # (factors/depth_gain.py FieldBasis; off by default: measured in docs/benchmarks.md, issue 20)
    depth_field_grid: tuple[int, int] = (5, 7)  # its control grid (rows, cols) over the image ...
    depth_field_interpolation: str = "cubic"  # ... interpolated "cubic" or "bilinear"
    depth_field_centre: str = "points"  # each field's mean 0 over "points" (its sampled pixels) or "image"
    depth_field_reference: bool = True  # the reference camera's field estimated too (not a gauge)
    depth_field_passes: int = 3  # passes (associations) at the last level with the fields as
    # variables; after them each field is held at its estimate (the cost is in their elimination)
    depth_field_chi2: float = 1.0  # a field whose chi-square per coefficient (against its marginal
    # covariance) after the first pass at the last level is below this is held at 0 (not shown)
    photo_weight: float = 2.0  # photometric rows count this much of a depth row
    variance_components: bool = False  # depth rows whitened by each pair's measured spread too
    cycle_points_per_triplet: int = 200
    max_triplets_per_camera: int = 2
    max_keypoints: int = 600
    min_keypoint_matches: int = 12
    # threads for a solve's work that runs mostly outside the GIL (OpenCV's keypoints, matching
    # and PnP; the images' evidence, per source camera): less wall time, the same result as one
    # thread (docs/method.md; the stream's per-batch steps stay on one, where threads cost more)
    workers: int = 2
    schedule: str = "auto"  # "auto" (coarse to fine, with a keypoint pre-alignment from a rough
    # start) | "fine" (the last stage only) | "coarse" (every stage, no pre-alignment)
    stages: tuple[Stage, ...] = COARSE_TO_FINE  # the schedule's levels, coarse to fine
    rough_median_m: float = 0.05  # "auto": start with the widest gate above this initial median |r|
    lm_max_iterations: int = 6
    lm_relative_tol: float = 1e-4
    convergence_rot_deg: float = 0.002
    convergence_trans_m: float = 0.0001
    weak_rot_deg: float = 0.5  # a camera whose data-only 1-sigma exceeds either bound is "weak"
    weak_trans_m: float = 0.02
    # ... and so is one whose *published* covariance (what the data cannot show included) puts this
    # many sigmas beyond either bound: its error may well be that large (2.5: chosen on the sweep's
    # seeds 3000-3099 and 4000-4099, the fewest sigmas that left no wrong camera ok on either)
    weak_published_sigmas: float = 2.5
    # the images' verdict per camera (gmac_graph.solve.status): "inconsistent" where they disagree
    # at its pose, then a re-solve from alternative starts
    verdict: bool = True
    # where the images say the whole rig is misregistered after the coarse-to-fine schedule and
    # some camera moved more than fine_restart_m from its start (three times a usual prior's error:
    # the wide gate carried the rig off; TUM's segments, misregistered by their depth-to-colour
    # registration, move 51-72 mm, the carried-off rigs 184-288 mm), the scene is solved again
    # from its start with the last level only, kept where it registers better
    fine_restart: bool = True
    fine_restart_m: float = 0.15
    # where a camera's depth shows a smooth relative error of at least pattern_check_relative (a
    # fixed pattern, gmac_graph.solve.uncertainty.smooth_depth_error), the scene is solved again
    # with each camera's depth-scale field (depth_field) from the solution, and an ok camera that
    # this moves by more than either bound (half of what makes a camera wrong, 0.5 deg / 20 mm) is
    # "weak": its pose depends on an error no residual shows
    pattern_check: bool = True
    pattern_check_relative: float = 0.001
    pattern_check_deg: float = 0.25
    pattern_check_m: float = 0.010
    # where the images say the whole rig is misregistered (an error the cameras share, which the
    # covariance model cannot see: TUM's real frames, misregistered by 1.4-2 px), the scene of a
    # still rig of at most this many cameras is solved again without each non-reference camera in
    # turn and every covariance raised to that jackknife's (gmac_graph.pipeline.calibrate_scene;
    # 0: never unless asked)
    jackknife_max_cameras: int = 12
    seed: int = 0

    @property
    def effective_association(self) -> AssociationOptions:
        """``association`` with its photometric rows off when ``use_photo`` is."""
        a = self.association
        return a if self.use_photo or not a.photo else replace(a, photo=False)
