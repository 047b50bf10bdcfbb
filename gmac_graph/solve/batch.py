"""The batch solve: the measurement model of :mod:`gmac_graph.measure.association` iterated to convergence.

Each outer iteration associates at the current estimate (which points count, frozen as local depth
planes and linearized band-passed images), builds the factor graph on those rows, runs LM with
them fixed, and re-associates, as ICP does. The schedule narrows the depth gate and moves from no
photometric term to a coarse then a fine band. The stream engine uses the same association and
the same factors on one batch at a time (:mod:`gmac_graph.solve.engine`).

After the solve, each camera's status comes from the information the data alone gives it (priors
left out): ``unconstrained`` without data rows linking it to the reference, ``weak`` when its
least-constrained direction has a 1-sigma above the bounds, else ``ok``. A solve that did not move
while the data disagrees with its start is reported as a failure, never as a result.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.alignment import align_poses, apply_similarity
from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.cycle import CycleMeasurement, cycle_factor, cycle_residual
from gmac_graph.factors.depth_gain import (
    FieldBasis,
    correct_points,
    field_key,
    field_prior_factor,
    gain_key,
    gain_prior_factor,
    is_field_key,
    is_gain_key,
)
from gmac_graph.factors.keypoints import KeypointMeasurement, keypoint_factor, keypoint_residual
from gmac_graph.factors.prior import gauge_prior_factor, pose_prior_factor
from gmac_graph.geometry import (
    invert,
    matrix_from_pose,
    pose_from_matrix,
    project,
    relative,
    rotation_error_deg,
    translation_error_mm,
)
from gmac_graph.measure.association import (
    Association,
    FieldOf,
    Measured,
    associate,
    covisibility,
    prepare,
    row_factors,
    rows_of,
    select_pairs,
)
from gmac_graph.measure.features import KeypointPair, match_keypoints
from gmac_graph.measure.pair_graph import reachable
from gmac_graph.measure.photometric import PhotoPoints
from gmac_graph.measure.planes import PairCheck, clean_surface, fit_planes
from gmac_graph.options import KEYPOINT_ALIGN, SolveOptions, Stage
from gmac_graph.rig import RigBatch, pose_key
from gmac_graph.solve.status import (
    camera_evidence,
    direction_status,
    is_inconsistent,
    pair_evidence,
    published_status,
    verdict,
)
from gmac_graph.solve.threads import tune_process
from gmac_graph.solve.uncertainty import (
    Term,
    combine,
    linearize_terms,
    ordered_pairs,
    pair_code,
    pair_shifts,
    parts_stats,
    row_terms,
    smooth_depth_error,
    source_tiles,
    tile_of,
    variance_factor,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
TILES = 7  # the sandwich's clusters: tiles across an image's longer side (the error's correlation length)


@dataclass
class SolveResult:
    """Poses and covariances; with depth gains on, each camera's ``[gain, offset_m]`` and its 2x2
    covariance (None for a camera without depth, or with the gains off)."""

    T_ref_cam: list[FloatArray]
    cov: list[FloatArray]
    stats: dict[str, Any] = field(default_factory=dict)
    depth_gain: list[FloatArray | None] = field(default_factory=list)
    depth_gain_cov: list[FloatArray | None] = field(default_factory=list)


def _parts(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    return T[:3, :3], T[:3, 3]


REUSE_PROBE = 64  # source points that test whether a pair's relative pose moved noticeably ...
REUSE_PX = 0.05  # ... by moving one of them this many pixels in the target ...
REUSE_M = 5e-5  # ... or this many metres along its axis


def _unnoticed(X_i: FloatArray, T_j_i_then: FloatArray, T_j_i_now: FloatArray, K_j: FloatArray) -> bool:
    """Whether points ``X_i`` of camera i land in camera j at ``T_j_i_now`` within ``REUSE_PX``
    and ``REUSE_M`` of where they landed at ``T_j_i_then``: a move the association cannot notice
    (its landing pixels are rounded to whole pixels, its planes fitted over 7x7 windows)."""
    p0 = X_i @ T_j_i_then[:3, :3].T + T_j_i_then[:3, 3]
    p1 = X_i @ T_j_i_now[:3, :3].T + T_j_i_now[:3, 3]
    front = (p0[:, 2] > 0.05) & (p1[:, 2] > 0.05)
    if not front.any():
        return bool(np.max(np.abs(p1 - p0)) < REUSE_M)
    d_uv = project(K_j, p1[front]) - project(K_j, p0[front])
    return bool(np.max(np.abs(d_uv)) < REUSE_PX and np.max(np.abs(p1[:, 2] - p0[:, 2])) < REUSE_M)


class _Problem:
    """Everything bound to one batch: sampled points, band-passed images, keypoint matches."""

    def __init__(
        self,
        batch: RigBatch,
        options: SolveOptions,
        T_prior: list[FloatArray],
        prior_scale: list[float] | None,
        T_start: list[FloatArray] | None = None,
        moving: list[int] | None = None,
    ) -> None:
        self.batch = batch
        self.opt = options
        self.n = len(batch.camera_ids)
        # with ``moving``, only the pairs with a moving camera are associated and matched: the
        # others are held by their priors, and their rows among themselves would hold them there
        self.moving = None if moving is None else set(moving)
        self.T_prior = T_prior
        self.prior_scale = prior_scale or [1.0] * self.n
        self.assoc_opt = options.effective_association
        # each camera's [gain, offset] (factors/depth_gain.py): variables for the cameras with depth
        self.gained = [options.depth_gain and d is not None for d in batch.depths]
        self.gains = np.tile([1.0, 0.0], (self.n, 1))
        self.held: list[int] = []  # cameras whose gain the data did not show (held at 1)
        self.gains_active = False  # the gains are variables only in the last two levels
        # each camera's depth-scale field (factors/depth_gain.py FieldBasis), live with the gains
        self.bases: list[FieldBasis | None] = [
            FieldBasis(
                int(d.raw.shape[2]),
                int(d.raw.shape[1]),
                options.depth_field_grid,
                options.depth_field_interpolation,
            )
            if d is not None
            else None
            for d in batch.depths
        ]
        self.fielded = [
            options.depth_gain
            and options.depth_field
            and self.bases[c] is not None
            and (c != batch.reference or options.depth_field_reference)
            for c in range(self.n)
        ]
        k = options.depth_field_grid[0] * options.depth_field_grid[1]
        self.fields = np.zeros((self.n, k))
        self.field_chi2 = np.full(self.n, np.nan)  # per coefficient, at the test (hold_fields)
        self.fields_frozen = False
        self.measured: Measured = prepare(
            batch, self.assoc_opt, options.noise, np.random.default_rng(options.seed)
        )
        if any(self.fielded) and options.depth_field_centre == "points":
            for c, basis in enumerate(self.bases):
                src = self.measured.sources[c]
                if basis is not None and src is not None:
                    self.bases[c] = basis.centred_on(src.uv)
        # per ordered pair: the gate and band, the relative pose and the rows of its last association
        self._kept: dict[
            tuple[int, int], tuple[tuple[float, str], FloatArray, PairCheck, PhotoPoints | None]
        ] = {}
        self.keypoints: dict[tuple[int, int], KeypointPair] = {}
        if options.use_keypoints:
            self.keypoints = match_keypoints(
                batch,
                options.max_keypoints,
                options.min_keypoint_matches,
                options.noise,
                self._keypoint_pairs(T_start if T_start is not None else T_prior),
                workers=options.workers,
            )

    def _keypoint_pairs(self, T: list[FloatArray]) -> list[tuple[int, int]] | None:
        """Which camera pairs to match images for: all of them on small rigs; on larger ones the
        pairs that share some depth at the start (a loose overlap test, as a rough start may hide
        part of an overlap), as many per camera as the association takes, so that matching grows
        with the cameras and not with their pairs (twice as many: the same errors at 12 and 24
        cameras, 0.4 and 1.8 s more CPU)."""
        if self.n <= 8:
            if self.moving is None:
                return None
            return [(a, b) for a in range(self.n) for b in range(a + 1, self.n) if {a, b} & self.moving]
        loose = replace(self.assoc_opt, gate_m=0.5)
        cov = covisibility(self.batch, self.measured, T, loose)
        per_cam = self.assoc_opt.max_pairs_per_camera
        chosen: set[tuple[int, int]] = set()
        for i in range(self.n):
            ranked = sorted(((c, j) for (a, j), c in cov.items() if a == i and c > 0.01), reverse=True)
            for _c, j in ranked[:per_cam]:
                chosen.add((min(i, j), max(i, j)))
        return sorted(p for p in chosen if self.moving is None or set(p) & self.moving)

    def corrected(self, c: int, X: FloatArray) -> FloatArray:
        """Points measured by camera ``c`` (N, 3) under its current depth gain (the terms that
        carry no gain variable, keypoints and cycles, read depth at the estimate's gains)."""
        if not self.gained[c] and not self.fielded[c]:
            return X
        g, o = self.gains[c]
        return correct_points(X, np.full(len(X), g) + self.field_at(c, X), np.full(len(X), o))

    def field_at(self, c: int, X: FloatArray) -> FloatArray:
        """Camera ``c``'s depth-scale field (its gain's change) at the pixels of its points ``X``."""
        basis = self.bases[c]
        if not self.fielded[c] or basis is None or not len(X):
            return np.zeros(len(X))
        uv = project(self.batch.K[c], np.where(X[:, 2:] > 1e-6, X, 1.0))
        out: FloatArray = basis(uv) @ self.fields[c]
        return out

    def corrected_photo(self, rows: Any) -> Any:
        """Photometric rows with each source point at its camera's gain and field (no variables)."""
        if not (any(self.gained) or any(self.fielded)) or not len(rows):
            return rows
        X = np.asarray(rows.X, dtype=np.float64)
        src = rows.source.astype(np.int64)
        g = self.gains[src]
        gain = g[:, 0].copy()
        for c in np.unique(src):
            sel = src == c
            gain[sel] += self.field_at(int(c), X[sel])
        return replace(rows, X=correct_points(X, gain, g[:, 1]))

    def live_field(self, c: int) -> bool:
        """Whether camera ``c``'s depth-scale field is a variable of the graph now (after
        ``depth_field_passes`` passes at the last level it is held at its estimate)."""
        return self.gains_active and self.fielded[c] and not self.fields_frozen

    def hold_fields(self, limit: float | None = None, chi2: FloatArray | None = None) -> bool:
        """Hold at 0 every field the data do not show: its coefficients' chi-square against their
        marginal covariance (``chi2`` per camera) below ``depth_field_chi2`` per coefficient (NaN:
        not shown either); with ``limit``, instead every field with a coefficient beyond it (a
        runaway). Whether any was held."""
        held = False
        k = self.fields.shape[1]
        if chi2 is not None:
            self.field_chi2 = chi2 / k
        for c in range(self.n):
            if not self.fielded[c]:
                continue
            if (
                float(np.max(np.abs(self.fields[c]))) > limit
                if limit is not None
                else not (chi2 is not None and float(chi2[c]) >= self.opt.depth_field_chi2 * k)
            ):
                self.fielded[c] = False
                self.fields[c] = 0.0
                held = True
        return held

    def live(self, c: int) -> bool:
        """Whether camera ``c``'s gain is a variable of the graph now."""
        return self.gains_active and self.gained[c]

    def hold_gains(self, limit: float | None = None, sigma: FloatArray | None = None) -> bool:
        """Hold at 1 (and offset 0) every gain the data do not show: within ``depth_gain_hold`` of 1
        or of 3 sigmas (``sigma`` per camera, the gain's marginal at this level), or with a sigma
        above ``depth_gain_max_sigma`` (a free gain there only trades with the translations and
        the scene's planes); with ``limit``, instead every gain further than that from 1 (no sensor
        is off by so much: a runaway). Whether any was held."""
        held = False
        for c in range(self.n):
            if self.gained[c] and c != self.batch.reference:
                off = abs(self.gains[c, 0] - 1.0)
                s_c = float(sigma[c]) if sigma is not None else 0.0
                weak = not s_c <= self.opt.depth_gain_max_sigma  # NaN: not shown either
                if (
                    (off > limit)
                    if limit is not None
                    else (weak or off < max(self.opt.depth_gain_hold, 3 * s_c))
                ):
                    self.gained[c] = False
                    self.held.append(c)
                    self.gains[c] = [1.0, 0.0]
                    held = True
        return held

    def median_depth(self, c: int) -> float:
        """The median depth of camera ``c``'s sampled points (2 m without any)."""
        s = self.measured.sources[c]
        return float(np.median(s.X[:, 2])) if s is not None and len(s.X) else 2.0

    def associate(self, T: list[FloatArray], stage: Stage) -> Association:
        """The association at ``T`` for ``stage``'s gate and band. A pair whose relative pose moved
        less than the association can notice since the pair was last associated at this gate and
        band (:func:`_unnoticed`) keeps its rows: the outer iterations' last steps and the final
        state move most pairs by hundredths of a pixel."""
        photo = stage.photo if self.assoc_opt.photo else "off"
        a, noise = self.assoc_opt, self.opt.noise
        cov = covisibility(self.batch, self.measured, T, a)
        pairs = [p for p in select_pairs(cov, self.n, a) if self.moving is None or set(p) & self.moving]
        key = (stage.gate_m, photo)
        fresh: list[tuple[int, int]] = []
        kept: dict[tuple[int, int], tuple[PairCheck, PhotoPoints | None]] = {}
        for i, j in pairs:
            last = self._kept.get((i, j))
            src = self.measured.sources[i]
            if (
                last is not None
                and last[0] == key
                and src is not None
                and _unnoticed(src.X[:REUSE_PROBE], last[1], relative(T[i], T[j]), self.batch.K[j])
            ):
                kept[(i, j)] = (last[2], last[3])
            else:
                fresh.append((i, j))
        out = associate(self.batch, self.measured, T, a, noise, stage.gate_m, photo, pairs=fresh)
        for i, j in fresh:
            if (i, j) in out.depth:
                self._kept[(i, j)] = (key, relative(T[i], T[j]), out.depth[(i, j)], out.photo.get((i, j)))
        for p, (chk, pp) in kept.items():
            out.depth[p] = chk
            if pp is not None:
                out.photo[p] = pp
        out.pairs = pairs
        out.overlap = cov
        return out

    def keypoint_rows(
        self, T: list[FloatArray], gate_px: float
    ) -> dict[tuple[int, int], KeypointMeasurement]:
        out: dict[tuple[int, int], KeypointMeasurement] = {}
        half = self.opt.min_keypoint_matches // 2
        for (i, j), kp in self.keypoints.items():
            X_i = self.corrected(i, kp.X_i)
            probe = KeypointMeasurement(X_i=X_i, uv_j=kp.uv_j, K_j=self.batch.K[j], inv_sigma_px=1.0)
            err = np.linalg.norm(keypoint_residual(*_parts(T[i]), *_parts(T[j]), probe, False).raw_px, axis=1)
            cand = err < gate_px
            if cand.sum() < half:
                continue
            # robust per-axis spread at this estimate (1.1774: median of a 2-D Gaussian's radius)
            sigma_px = max(self.opt.noise.keypoint_sigma_px, float(np.median(err[cand])) / 1.1774)
            ok = cand & (err < 3.0 * sigma_px * 1.1774 + 1.0)
            if ok.sum() >= half:
                out[(i, j)] = KeypointMeasurement(
                    X_i=X_i[ok], uv_j=kp.uv_j[ok], K_j=self.batch.K[j], inv_sigma_px=1.0 / sigma_px
                )
        return out

    def cycles(
        self, T: list[FloatArray], assoc: Association, gate_px: float = 4.0
    ) -> dict[tuple[int, int, int], CycleMeasurement]:
        """Triplets (i, j, k) of associated pairs (i, j), (j, k), (k, i), at most
        ``max_triplets_per_camera`` per first camera; rows whose loop closes within ``gate_px``."""
        out: dict[tuple[int, int, int], CycleMeasurement] = {}
        have = {p for p, c in assoc.depth.items() if c.points is not None}
        per_cam: dict[int, int] = {}
        for i, j in sorted(have):
            for k in range(self.n):
                if k in (i, j) or (j, k) not in have or (k, i) not in have:
                    continue
                if per_cam.get(i, 0) >= self.opt.max_triplets_per_camera:
                    break
                m = self._cycle(T, assoc, i, j, k, gate_px)
                if m is not None:
                    out[(i, j, k)] = m
                    per_cam[i] = per_cam.get(i, 0) + 1
        return out

    def _cycle(
        self, T: list[FloatArray], assoc: Association, i: int, j: int, k: int, gate_px: float
    ) -> CycleMeasurement | None:
        pts = assoc.depth[(i, j)].points
        src = self.measured.sources[i]
        stack_k = self.batch.depths[k]
        if pts is None or src is None or stack_k is None:
            return None
        sel = np.arange(min(len(pts.X), self.opt.cycle_points_per_triplet))
        K_j, K_k, K_i = self.batch.K[j], self.batch.K[k], self.batch.K[i]
        ray_j = np.concatenate([pts.uv0[sel], np.ones((len(sel), 1))], axis=1) @ np.linalg.inv(K_j).T
        Xh_j = ray_j * pts.z0[sel, None]
        T_k_j = invert(T[k]) @ T[j]
        p_k = Xh_j @ T_k_j[:3, :3].T + T_k_j[:3, 3]
        front = p_k[:, 2] > 0.05
        u_k = project(K_k, np.where(front[:, None], p_k, 1.0))
        centre = np.round(u_k).astype(np.int64)
        frame = src.frame[pts.index[sel]]
        fit = fit_planes(stack_k.raw, frame, centre, self.assoc_opt.radius_px)
        ok = front & clean_surface(fit, float(K_k[0, 0]), self.opt.noise)
        z_k = fit.a + np.einsum("nk,nk->n", fit.slope, u_k - centre)
        Xh_k = np.concatenate([u_k, np.ones((len(sel), 1))], axis=1) @ np.linalg.inv(K_k).T * z_k[:, None]
        T_i_k = invert(T[i]) @ T[k]
        p_i = Xh_k @ T_i_k[:3, :3].T + T_i_k[:3, 3]
        u_i = project(K_i, np.where(p_i[:, 2:] > 0.05, p_i, 1.0))
        uv_i = src.uv[pts.index[sel]]
        ok &= (p_i[:, 2] > 0.05) & (np.linalg.norm(u_i - uv_i, axis=1) < gate_px)
        if ok.sum() < 10:
            return None
        err = np.linalg.norm(u_i - uv_i, axis=1)[ok]
        sigma_px = max(self.opt.noise.cycle_sigma_px, 1.4826 * float(np.median(err)) / 1.1774)
        s = sel[ok]
        return CycleMeasurement(
            uv_i=uv_i[ok],
            X_i=pts.X[s],
            K_i=K_i,
            K_j=K_j,
            K_k=K_k,
            plane_j=(pts.uv0[s], pts.z0[s], pts.grad[s]),
            plane_k=(u_k[ok], z_k[ok], fit.slope[ok]),
            weight=float(np.sqrt(self.opt.noise.lambda_cycle) / sigma_px),
        )

    def data_graph(
        self, T: list[FloatArray], stage: Stage, assoc: Association, with_cycle: bool
    ) -> tuple[gtsam.NonlinearFactorGraph, dict[str, Any]]:
        """The data factors (no priors) on the association ``assoc`` at ``T``."""
        g = gtsam.NonlinearFactorGraph()
        noise = self.opt.noise
        info: dict[str, Any] = {
            "depth": 0,
            "photo": 0,
            "cycle": 0,
            "keypoint": 0,
            "points": 0,
            "photo_points": 0,
        }
        links: set[tuple[int, int]] = set()
        if self.opt.use_reprojection and stage.use_depth:
            rows = rows_of(assoc, "depth", normalize=self.opt.variance_components)
            scales = [c.scale for c in assoc.depth.values() if c.points is not None]
            k = noise.huber_k * (
                1.0 if self.opt.variance_components or not scales else float(np.median(scales))
            )
            g.push_back(
                row_factors(
                    rows,
                    pose_key,
                    self.batch.K,
                    stage.kernel,
                    k,
                    gain_of=self._gains_of(),
                    field_of=self._fields_of(),
                )
            )
            info["depth"] = len(np.unique(rows.target))
            info["points"] = len(rows)
            links |= {p for p, c in assoc.depth.items() if c.points is not None}
        if stage.use_depth and stage.photo != "off" and assoc.photo:
            rows = self.corrected_photo(rows_of(assoc, "photo"))
            g.push_back(
                row_factors(
                    rows,
                    pose_key,
                    self.batch.K,
                    "huber",
                    noise.huber_k,
                    self.opt.photo_weight * stage.photo_scale,
                )
            )
            info["photo"] = len(np.unique(rows.target))
            info["photo_points"] = len(rows)
            links |= set(assoc.photo)
        if self.opt.use_keypoints:
            for (i, j), km in self.keypoint_rows(T, stage.keypoint_gate_px).items():
                g.add(
                    keypoint_factor(
                        pose_key(i),
                        pose_key(j),
                        km,
                        robust_unit(2 * len(km.X_i), stage.kernel, noise.huber_k),
                    )
                )
                info["keypoint"] += 1
                links.add((i, j))
        if with_cycle and self.opt.use_cycle and stage.use_depth and stage.use_cycle:
            for (i, j, k), cm in self.cycles(T, assoc).items():
                keys = (pose_key(i), pose_key(j), pose_key(k))
                g.add(cycle_factor(keys, cm, robust_unit(2 * len(cm.X_i), "huber", noise.huber_k)))
                info["cycle"] += 1
        info["links"] = sorted(links)
        return g, info

    def _gains_of(self) -> Callable[[int], int | None] | None:
        """Camera -> its gain variable (None: held at 1) while any gain is live, else None."""
        if not any(self.live(c) for c in range(self.n)):
            return None
        return lambda c: gain_key(c) if self.live(c) else None

    def _fields_of(self) -> FieldOf | None:
        """Camera -> its field's key (None: held at its coefficients), basis and coefficients
        (None: no field) while any field is applied (the gains active), else None."""
        if not self.gains_active or not any(self.fielded):
            return None

        def of(c: int) -> tuple[int | None, FieldBasis, FloatArray] | None:
            basis = self.bases[c]
            if not self.fielded[c] or basis is None:
                return None
            return (field_key(c) if self.live_field(c) else None), basis, self.fields[c].copy()

        return of

    def prior_graph(self) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        noise = self.opt.noise
        g.add(gauge_prior_factor(pose_key(self.batch.reference), noise))
        for c in range(self.n):
            if self.live(c):
                ref = c == self.batch.reference
                g.add(gain_prior_factor(gain_key(c), noise, not ref, self.opt.depth_offset and not ref))
            if self.live_field(c):
                g.add(field_prior_factor(field_key(c), self.fields.shape[1], noise.depth_field_sigma))
        for c in range(self.n):
            if c != self.batch.reference:
                g.add(
                    pose_prior_factor(
                        pose_key(c), pose_from_matrix(self.T_prior[c]), noise, self.prior_scale[c]
                    )
                )
        return g


def sandwich_covariances(
    problem: _Problem,
    T: list[FloatArray],
    stage: Stage,
    assoc: Association,
    priors: gtsam.NonlinearFactorGraph,
    tiles: int = TILES,
    pair_shift: dict[tuple[int, int], float] | None = None,
) -> tuple[list[FloatArray], list[FloatArray | None], dict[str, Any]]:
    """Per camera the covariance of :mod:`gmac_graph.solve.uncertainty`
    (:func:`~gmac_graph.solve.uncertainty.combine`) of the solve's own estimator at
    ``T``, and the 2x2 of each live depth gain: the data factors as solved (depth, photometric with
    its weight, keypoints; no cycle rows) and the priors, the rows clustered by image tiles
    (``tiles`` across the longer side, pooled over frames) of the source and of the target camera.
    Whatever the weights, a row counts as much as its residuals scatter, and rows that move
    together (the same pixels' fixed pattern, a keypoint match in both directions) count once.
    Live depth-scale fields count as known at their estimate (their columns are left out: the
    poses' covariance does not carry their error)."""
    batch, opt, n = problem.batch, problem.opt, problem.n
    noise = opt.noise
    size = {c: max(d.raw.shape[1:]) / tiles for c, d in enumerate(batch.depths) if d is not None}
    default = max(size.values()) if size else 640.0 / tiles

    def tile_px(c: int) -> float:
        return size.get(c, default)

    terms: list[Term] = []
    pattern: dict[int, float] = {}
    if opt.use_reprojection and stage.use_depth:
        rows = rows_of(assoc, "depth", normalize=opt.variance_components)
        pattern = depth_pattern(rows, T, problem.gains, batch.K, tile_px, n)
        scales = [c.scale for c in assoc.depth.values() if c.points is not None]
        k = noise.huber_k * (1.0 if opt.variance_components or not scales else float(np.median(scales)))
        terms += row_terms(
            rows, batch.K, tile_px, pose_key, stage.kernel, k, 1.0, problem._gains_of(), problem._fields_of()
        )
    if stage.use_depth and stage.photo != "off" and assoc.photo:
        photo = problem.corrected_photo(rows_of(assoc, "photo"))
        terms += row_terms(
            photo, batch.K, tile_px, pose_key, "huber", noise.huber_k, opt.photo_weight * stage.photo_scale
        )
    if opt.use_keypoints:
        for (i, j), km in problem.keypoint_rows(T, stage.keypoint_gate_px).items():
            lo = min(i, j)
            # both directions of a match in one cluster: by its pixel in the lower camera
            uv = project(batch.K[i], km.X_i) if lo == i else km.uv_j
            t = np.repeat(tile_of(uv, lo, tile_px(lo)), 2)
            unit = robust_unit(2 * len(km.X_i), stage.kernel, noise.huber_k)
            codes = np.full(len(t), pair_code(i, j), dtype=np.int64)
            terms.append(Term(keypoint_factor(pose_key(i), pose_key(j), km, unit), t, t, codes))
    values = _values_of(T, problem)
    pose_keys = [pose_key(c) for c in range(n)]
    gain_keys = [gain_key(c) if problem.live(c) else None for c in range(n)]
    known = {field_key(c): problem.fields.shape[1] for c in range(n)}
    res = combine(
        [linearize_terms(terms, values, pose_keys, gain_keys, known)],
        priors,
        values,
        pose_keys,
        gain_keys,
        batch.reference,
        noise,
        [float(K[0, 0]) for K in batch.K],
        [problem.median_depth(c) for c in range(n)],
        pair_shift,
        known,
    )
    stats = {
        "model": "cluster-robust sandwich",
        "tiles": tiles,
        "clusters": res.clusters,
        "rows": res.rows,
        "sandwich_scale": noise.sandwich_scale,
        "pair_bias_deg": noise.pair_bias_deg,
        # per camera the 1-sigma (largest axis) of each part: the data's own scatter (the sandwich
        # scaled, or the jackknife where larger) and the pairs' systematic error
        "parts": {
            batch.camera_ids[c]: parts_stats(S, B) for c, (S, B) in res.parts.items() if c != batch.reference
        },
        "pair_bias_deg_per_pair": {
            f"{batch.camera_ids[i]}-{batch.camera_ids[j]}": float(np.degrees(b))
            for (i, j), b in res.pair_bias_rad.items()
        },
        "design_effect_per_pair": {
            f"{batch.camera_ids[i]}-{batch.camera_ids[j]}": d for (i, j), d in res.design_effect.items()
        },
        # per camera the smooth relative depth error (a fixed pattern) its pairs' residuals show
        "depth_pattern_per_camera": {batch.camera_ids[c]: e for c, e in pattern.items()},
    }
    return res.cov, [res.gain_cov[c] if problem.gained[c] else None for c in range(n)], stats


def _values_of(T: list[FloatArray], problem: _Problem | None = None) -> gtsam.Values:
    """The poses (and, with ``problem``, the depth gains of its cameras with depth) as values."""
    values = gtsam.Values()
    for c, T_ref_cam in enumerate(T):
        values.insert(pose_key(c), pose_from_matrix(T_ref_cam))
    if problem is not None:
        for c in range(problem.n):
            if problem.live(c):
                values.insert(gain_key(c), problem.gains[c].copy())
            if problem.live_field(c):
                values.insert(field_key(c), problem.fields[c].copy())
    return values


def _lm(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, options: SolveOptions, iterations: int = 0
) -> Any:
    return gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params(options, iterations))


def lm_params(options: SolveOptions, iterations: int = 0) -> gtsam.LevenbergMarquardtParams:
    """The solve's LM settings (``iterations``: 0 for the options' ``lm_max_iterations``)."""
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(iterations or options.lm_max_iterations)
    p.setDiagonalDamping(True)
    p.setlambdaUpperBound(1e12)
    # each inner solve is on a fixed association: once LM stops gaining, re-associating does more
    p.setRelativeErrorTol(options.lm_relative_tol)
    p.setAbsoluteErrorTol(1e-9)
    return p


NO_ASSOCIATION = Association(depth={}, photo={}, pairs=[])
MAX_GAIN_ERROR = 0.05  # a depth gain estimated further than this from 1 is a runaway: held at 1
WIDE = Stage(gate_m=0.5, kernel="huber", photo="off", outer_iterations=1)  # probes, never solved on


def choose_stages(
    problem: _Problem, T: list[FloatArray], options: SolveOptions, wide: Association
) -> tuple[list[Stage], float | None]:
    """``auto``: from a good start the last two levels; from a rough one (median depth residual on
    ``wide``, the association at a wide gate, above ``rough_median_m``) every level; a keypoint
    pre-alignment first when every camera has matches."""
    levels = list(options.stages)
    if options.schedule == "fine":
        return [levels[-1]], None
    if options.schedule == "coarse":
        return levels, None
    rows = rows_of(wide, "depth")
    if len(rows) == 0:
        return levels, None
    med = float(np.median(np.abs(_depth_raw(rows, T))))
    # matched keypoints, whose association does not depend on the pose, go first: depth alone lets
    # a camera with little overlap slide along the planes it shares before texture can hold it
    enough = options.use_keypoints and len(problem.keypoints) >= problem.n - 1
    align = [KEYPOINT_ALIGN] if enough else []
    if med <= options.rough_median_m:
        return align + levels[1:], med
    return align + levels, med


def _gain_sigmas(
    problem: _Problem,
    T: list[FloatArray],
    stage: Stage,
    priors: gtsam.NonlinearFactorGraph,
    assoc: Association | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Each live gain's marginal 1-sigma at ``T`` on the depth rows of ``stage`` (those of
    ``assoc``, the association at ``T``, when given) and each live field's chi-square
    ``a^T C^-1 a`` against its marginal covariance (NaN elsewhere)."""
    out = np.full(problem.n, np.nan)
    chi2 = np.full(problem.n, np.nan)
    if assoc is None:
        assoc = problem.associate(T, replace(stage, photo="off"))
    g, _ = problem.data_graph(T, replace(stage, photo="off"), assoc, with_cycle=False)
    g.push_back(priors)
    values = _values_of(T, problem)
    try:
        marg = gtsam.Marginals(g, values)
    except RuntimeError:
        return out, chi2
    for c in range(problem.n):
        if problem.live(c) and c != problem.batch.reference:
            with contextlib.suppress(RuntimeError):
                out[c] = float(np.sqrt(max(marg.marginalCovariance(gain_key(c))[0, 0], 0.0)))
        if problem.live_field(c):
            with contextlib.suppress(RuntimeError, np.linalg.LinAlgError):
                a = problem.fields[c]
                chi2[c] = float(a @ np.linalg.solve(marg.marginalCovariance(field_key(c)), a))
    return out, chi2


def _limit_step(T_old: FloatArray, T_new: FloatArray, max_deg: float, max_m: float) -> FloatArray:
    """``T_new`` pulled back along the geodesic from ``T_old`` so that the step stays within
    ``max_deg`` and ``max_m``: on a wide gate one association's step can carry a camera with
    little overlap into another basin before re-association could correct it."""
    xi = np.asarray(gtsam.Pose3.Logmap(pose_from_matrix(T_old).inverse().compose(pose_from_matrix(T_new))))
    rot, trans = max(float(np.linalg.norm(xi[:3])), 1e-12), max(float(np.linalg.norm(xi[3:])), 1e-12)
    scale = min(1.0, float(np.radians(max_deg)) / rot, max_m / trans)
    if scale >= 1.0:
        return T_new
    return matrix_from_pose(pose_from_matrix(T_old).compose(gtsam.Pose3.Expmap(xi * scale)))


def _agreeing_points(
    problem: _Problem, T: list[FloatArray], tol_m: float = 0.02, wide: Association | None = None
) -> int:
    """How many sampled points land on another camera's depth within ``tol_m`` at ``T`` (on an
    association at a wide gate, so a pose that is off is not hidden by its own association)."""
    rows = rows_of(wide if wide is not None else problem.associate(T, WIDE), "depth")
    return int(np.sum(np.abs(_depth_raw(rows, T)) < tol_m)) if len(rows) else 0


def _depth_raw(rows: Any, T: list[FloatArray], gains: FloatArray | None = None) -> FloatArray:
    """Depth residuals (metres) of plane rows at ``T`` (unwhitened), under ``gains`` ((n, 2) per
    camera [gain, offset], default none) at the plane's association point."""
    out = np.zeros(len(rows))
    # each ordered pair's rows at once (two masks over every row per pair were O(pairs x rows))
    for sel in ordered_pairs(rows.source, rows.target):
        n_src, n_tgt = int(rows.source[sel[0]]), int(rows.target[sel[0]])
        T_j_i = invert(T[n_tgt]) @ T[n_src]
        X = np.asarray(rows.X[sel], dtype=np.float64)
        level = np.asarray(rows.level[sel], dtype=np.float64)
        if gains is not None:
            g_i, o_i = gains[n_src]
            g_j, o_j = gains[n_tgt]
            X = correct_points(X, np.full(len(X), g_i), np.full(len(X), o_i))
            level = (level - o_j) / g_j
        p = X @ T_j_i[:3, :3].T + T_j_i[:3, 3]
        out[sel] = p[:, 2] - level
    return out


def depth_pattern(
    rows: Any,
    T: list[FloatArray],
    gains: FloatArray | None,
    K: list[FloatArray],
    tile_px: Callable[[int], float],
    n: int,
) -> dict[int, float]:
    """Per camera the smooth relative depth error its depth rows' residuals at ``T`` show
    (:func:`gmac_graph.solve.uncertainty.smooth_depth_error`, by the source camera's tiles)."""
    if not len(rows):
        return {c: 0.0 for c in range(n)}
    rel = _depth_raw(rows, T, gains) / np.maximum(np.asarray(rows.level, dtype=np.float64), 1e-3)
    src = rows.source.astype(np.int64)
    cell = source_tiles(src, np.asarray(rows.X, dtype=np.float64), K, tile_px)
    return smooth_depth_error(src, rows.target.astype(np.int64), cell, rel, n)


def term_medians(problem: _Problem, T: list[FloatArray], assoc: Association) -> dict[str, float | None]:
    """Median |residual| of each term at ``T`` on the association ``assoc`` (for stats)."""
    out: dict[str, float | None] = {"depth_m": None, "photo": None, "cycle_px": None, "keypoint_px": None}
    rows = rows_of(assoc, "depth")
    if len(rows):
        out["depth_m"] = float(np.median(np.abs(_depth_raw(rows, T, problem.gains))))
    if assoc.photo:
        out["photo"] = float(np.median(np.abs(np.concatenate([p.d0 for p in assoc.photo.values()]))))
    cyc = problem.cycles(T, assoc, gate_px=20.0)
    vals = [
        np.linalg.norm(cycle_residual((_parts(T[i]), _parts(T[j]), _parts(T[k])), m, False).raw_px, axis=1)
        for (i, j, k), m in cyc.items()
    ]
    if vals:
        out["cycle_px"] = float(np.median(np.concatenate(vals)))
    kvals = [
        np.linalg.norm(keypoint_residual(*_parts(T[i]), *_parts(T[j]), m, False).raw_px, axis=1)
        for (i, j), m in problem.keypoint_rows(T, 50.0).items()
    ]
    if kvals:
        out["keypoint_px"] = float(np.median(np.concatenate(kvals)))
    return out


def data_information(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int) -> FloatArray:
    """The (6n, 6n) information of the data factors at ``values`` (cameras in index order; a
    camera no factor touches has zero rows)."""
    H = np.zeros((6 * n, 6 * n))
    if graph.size() == 0:
        return H
    lin = graph.linearize(values)
    every = sorted({int(k) for f in range(graph.size()) for k in graph.at(f).keys()})  # noqa: SIM118
    present = [k for k in every if not (is_gain_key(k) or is_field_key(k))]
    gains = [k for k in every if is_gain_key(k) or is_field_key(k)]
    ordering = gtsam.Ordering()
    for key in present + gains:
        ordering.push_back(key)
    Hp, _eta = lin.hessian(ordering)
    if gains:  # the depth gains (and fields) are free: the poses' information is their Schur complement
        m = 6 * len(present)
        Hgg = Hp[m:, m:] + 1e-12 * max(float(np.max(np.abs(np.diag(Hp[m:, m:])))), 1e-300) * np.eye(
            len(Hp) - m
        )
        Hp = Hp[:m, :m] - Hp[:m, m:] @ np.linalg.solve(Hgg, Hp[m:, :m])
    index = {pose_key(c): c for c in range(n)}
    cams = [index[k] for k in present]
    for a, ca in enumerate(cams):
        for b, cb in enumerate(cams):
            H[6 * ca : 6 * ca + 6, 6 * cb : 6 * cb + 6] = Hp[6 * a : 6 * a + 6, 6 * b : 6 * b + 6]
    return H


def camera_status(
    H: FloatArray,
    T: list[FloatArray],
    links: list[tuple[int, int]],
    reference: int,
    ids: list[str],
    options: SolveOptions,
    points: dict[int, int],
) -> dict[str, dict[str, Any]]:
    """Per camera what the data alone says (see the module docstring): its status, its weakest
    rotation axis and translation direction in the rig frame with their 1-sigma and information
    eigenvalue, the points and the cameras that constrain it."""
    n = len(ids)
    reach = reachable(links, reference, n)
    free = [c for c in range(n) if c != reference and c in reach]
    cov = np.full((6 * n, 6 * n), np.nan)
    if free:
        idx = np.concatenate([np.arange(6 * c, 6 * c + 6) for c in free])
        Hf = H[np.ix_(idx, idx)]
        scale = max(float(np.max(np.abs(np.diag(Hf)))), 1e-300)
        try:
            Cf = np.linalg.inv(Hf + 1e-12 * scale * np.eye(len(idx)))
            cov[np.ix_(idx, idx)] = Cf
        except np.linalg.LinAlgError:
            pass
    out: dict[str, dict[str, Any]] = {}
    for c, cid in enumerate(ids):
        partners = sorted({ids[b] for a, b in links if a == c} | {ids[a] for a, b in links if b == c})
        entry: dict[str, Any] = {"points": int(points.get(c, 0)), "pairs": partners}
        if c == reference:
            entry["status"] = "reference"
            out[cid] = entry
            continue
        C = cov[6 * c : 6 * c + 6, 6 * c : 6 * c + 6]
        if c not in reach or not np.all(np.isfinite(C)):
            entry["status"] = "unconstrained"
            entry["reason"] = (
                "no data links it to the reference" if c not in reach else "singular information"
            )
            out[cid] = entry
            continue
        entry.update(direction_status(C, T[c][:3, :3], options.weak_rot_deg, options.weak_trans_m))
        out[cid] = entry
    return out


def marginal_covariances(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int, gained: list[bool] | None = None
) -> tuple[list[FloatArray], list[FloatArray | None]]:
    """Each camera's 6x6 pose marginal and, for the cameras in ``gained``, its gain's 2x2."""
    gained = gained or [False] * n
    try:
        marg = gtsam.Marginals(graph, values)
        poses = [np.asarray(marg.marginalCovariance(pose_key(c))) for c in range(n)]
        gains = [np.asarray(marg.marginalCovariance(gain_key(c))) if gained[c] else None for c in range(n)]
        return poses, gains
    except RuntimeError:
        nan2 = [np.full((2, 2), np.nan) if gained[c] else None for c in range(n)]
        return [np.full((6, 6), np.nan) for _ in range(n)], nan2


def _step_px(T_a: FloatArray, T_b: FloatArray) -> tuple[float, float]:
    return rotation_error_deg(T_a, T_b), translation_error_mm(T_a, T_b) / 1000.0


@dataclass
class _Final:
    """What the solve publishes at its final poses (see :func:`_final_state`)."""

    assoc: Association
    data: gtsam.NonlinearFactorGraph
    info: dict[str, Any]
    values: gtsam.Values
    status: dict[str, dict[str, Any]]
    covs: list[FloatArray]
    cov_stats: dict[str, Any]
    evidence: dict[int, dict[str, Any]] | None
    seconds_verdict: float
    gain_covs: list[FloatArray | None]


def _final_state(
    problem: _Problem, T: list[FloatArray], last: Stage, priors: gtsam.NonlinearFactorGraph, cycles_used: int
) -> _Final:
    """The association, the data graph, each camera's status (information and, with
    ``options.verdict``, the images' evidence) and the covariances at ``T``."""
    batch, opt, n = problem.batch, problem.opt, problem.n
    assoc = problem.associate(T, last)
    # the last association made: its photometric rows are sampled, and the verdict correlates a
    # band of its own, so the fine band's images are let go (passed again if an escape re-solves)
    problem.measured.release("fine")
    data, info = problem.data_graph(T, last, assoc, with_cycle=False)
    info["cycle"] = cycles_used  # in the last solve; left out of the covariance and the status
    values = _values_of(T, problem)
    H = data_information(data, values, n)
    points: dict[int, int] = {}
    for (i, j), chk in assoc.depth.items():
        if chk.points is not None:
            points[i] = points.get(i, 0) + len(chk.points.X)
            points[j] = points.get(j, 0) + len(chk.points.X)
    status = camera_status(H, T, info["links"], batch.reference, batch.camera_ids, opt, points)
    t_v = time.perf_counter()
    evidence = None
    pair_shift: dict[tuple[int, int], float] = {}
    if opt.verdict:
        # the pairs the solve measured (associated or matched), a bounded number per camera: the
        # verdict's cost grows with the cameras, not with their pairs (552 ordered at 24 cameras)
        measured = {(min(i, j), max(i, j)) for i, j in [*info["links"], *assoc.pairs]}
        pairs_ev = pair_evidence(batch.K, batch.depths, batch.images, T, only=measured, workers=opt.workers)
        evidence = camera_evidence(pairs_ev, n, batch.camera_ids, batch.reference)
        pair_shift = pair_shifts(pairs_ev)
    status = verdict(status, evidence, batch.camera_ids, batch.reference, info["links"])
    seconds_verdict = time.perf_counter() - t_v
    # the covariance (gmac_graph.solve.uncertainty): the cluster-robust sandwich of the rows as
    # solved (the cycle rows left out), scaled, plus the pairs' systematic errors
    covs, gain_covs, cov_stats = sandwich_covariances(problem, T, last, assoc, priors, pair_shift=pair_shift)
    status = published_status(
        status, covs, T, batch.camera_ids, opt.weak_rot_deg, opt.weak_trans_m, opt.weak_published_sigmas
    )
    r = [chk.points.raw_m * chk.points.inv_sigma for chk in assoc.depth.values() if chk.points is not None]
    cov_stats["variance_factor_depth"] = variance_factor(np.concatenate(r)) if r else 1.0
    return _Final(assoc, data, info, values, status, covs, cov_stats, evidence, seconds_verdict, gain_covs)


HELD_PRIOR_SCALE = 0.01  # prior sigma scale of the cameras held at their solution in an escape


def _images_evidence(batch: RigBatch, T: list[FloatArray]) -> dict[int, dict[str, Any]]:
    """Each camera's image evidence (:func:`camera_evidence`) over every pair at ``T``: how an
    alternative solve's result is judged."""
    pairs = pair_evidence(batch.K, batch.depths, batch.images, T)
    return camera_evidence(pairs, len(T), batch.camera_ids, batch.reference)


def _confounded(evidence: dict[int, dict[str, Any]] | None) -> bool:
    """The images say the whole rig is misregistered (no camera alone explains it)."""
    return bool(evidence) and any(bool(e.get("confounded")) for e in (evidence or {}).values())


def _fine_restart(
    batch: RigBatch,
    T_start: list[FloatArray],
    opt: SolveOptions,
    prior: list[FloatArray],
    prior_scale: list[float] | None,
    evidence: dict[int, dict[str, Any]] | None,
) -> tuple[list[FloatArray] | None, dict[str, Any]]:
    """Where the coarse-to-fine solve left the whole rig misregistered (a wide gate's associations
    on a rig with little overlap can carry every camera off together, where no camera alone is
    to blame): the scene solved again from its start with the last level only. Its poses are
    returned where its images register the rig better (a smaller rig offset, not confounded),
    else None; and what the try gave."""
    fine = replace(opt, verdict=False, schedule="fine")
    res = solve_batch(batch, T_start, fine, T_prior=prior, prior_scale=prior_scale)
    ev = _images_evidence(batch, res.T_ref_cam)
    before = float(next(iter((evidence or {}).values()), {}).get("rig_offset_px", float("nan")))
    after = float(next(iter(ev.values()), {}).get("rig_offset_px", float("nan")))
    better = not _confounded(ev) and np.isfinite(after) and (not np.isfinite(before) or after < before)
    info = {"rig_offset_px_before": before, "rig_offset_px_after": after, "taken": better}
    return (list(res.T_ref_cam) if better else None), info


def _escape(
    batch: RigBatch,
    T: list[FloatArray],
    bad: list[int],
    opt: SolveOptions,
    prior: list[FloatArray],
    prior_scale: list[float] | None,
    evidence: dict[int, dict[str, Any]] | None,
    alternatives: Callable[[], list[list[FloatArray]]] | None,
) -> tuple[list[FloatArray], list[dict[str, Any]]]:
    """Re-solve the ``bad`` (inconsistent) cameras with the others held at ``T``, from each
    alternative start in turn (the prior's placement, then ``alternatives()``' pose lists aligned
    to ``T`` on the held cameras); the first result the images agree with everywhere is returned,
    else ``T`` itself (the same object). Also returns what each try gave."""
    n, ids = len(T), batch.camera_ids
    held = [c for c in range(n) if c not in bad]
    starts: list[tuple[str, list[FloatArray]]] = [("prior", prior)]
    if alternatives is not None:
        try:
            alts = alternatives()
        except Exception as exc:  # a failed alternative leaves the others standing
            alts = []
            starts.append((f"alternatives failed: {type(exc).__name__}: {exc}", []))
        for k, A in enumerate(alts):
            if len(A) == n:
                scale_a, S_a = align_poses([A[c] for c in held], [T[c] for c in held], False)
                starts.append((f"alternative {k + 1}", apply_similarity(scale_a, S_a, A)))
    inner = replace(opt, verdict=False)
    T_hold = [prior[c] if c in bad else T[c] for c in range(n)]
    scale = [(prior_scale[c] if prior_scale else 1.0) if c in bad else HELD_PRIOR_SCALE for c in range(n)]
    tries: list[dict[str, Any]] = []
    for name, T_alt in starts:
        if not T_alt:
            tries.append({"start": name})
            continue
        T0 = [T_alt[c] if c in bad else T[c] for c in range(n)]
        if all(max(_step_px(T0[c], T[c])) < 1e-3 for c in bad):
            tries.append({"start": name, "skipped": "the same as the solution"})
            continue
        res = solve_batch(batch, T0, inner, T_prior=T_hold, prior_scale=scale)
        ev = _images_evidence(batch, res.T_ref_cam)
        ok = not any(is_inconsistent(ev[c]) for c in range(n) if c != batch.reference)
        tries.append(
            {
                "start": name,
                "consistent": ok,
                "agreement": {ids[c]: ev[c]["agreement"] for c in bad},
                "agreement_before": {ids[c]: (evidence or {}).get(c, {}).get("agreement") for c in bad},
                "shift_deg": {ids[c]: rotation_error_deg(T[c], res.T_ref_cam[c]) for c in bad},
                "shift_mm": {ids[c]: translation_error_mm(T[c], res.T_ref_cam[c]) for c in bad},
            }
        )
        if ok:
            return list(res.T_ref_cam), tries
    return T, tries


def _pattern_check(
    batch: RigBatch,
    T: list[FloatArray],
    opt: SolveOptions,
    prior: list[FloatArray],
    prior_scale: list[float] | None,
    status: dict[str, dict[str, Any]],
    cov_stats: dict[str, Any],
) -> tuple[dict[str, dict[str, Any]], dict[str, Any] | None]:
    """Where a camera's depth shows a smooth relative error of ``opt.pattern_check_relative`` or
    more (``cov_stats["depth_pattern_per_camera"]``): the scene solved again from ``T`` with every
    camera's depth-scale field (``depth_field``), the same priors; each ``ok`` camera that this
    moves by more than ``opt.pattern_check_deg`` or ``opt.pattern_check_m`` becomes ``weak``. A
    fixed pattern's rigid part is registered alike by every pair a camera is in (no pair disagrees,
    no residual shows it, the images register), so neither the verdict nor the covariance sees it;
    how far modelling the pattern moves the pose does. Returns the statuses and what was measured
    (None where no camera's depth shows such an error)."""
    pattern = cov_stats.get("depth_pattern_per_camera") or {}
    if not pattern or max(pattern.values()) < opt.pattern_check_relative:
        return status, None
    c0 = time.process_time()
    fields = replace(opt, verdict=False, depth_field=True, schedule="fine")
    alt = solve_batch(batch, T, fields, T_prior=prior, prior_scale=prior_scale)
    out = {cid: dict(st) for cid, st in status.items()}
    moved: dict[str, dict[str, float]] = {}
    for c, cid in enumerate(batch.camera_ids):
        if c == batch.reference:
            continue
        d_deg = rotation_error_deg(T[c], alt.T_ref_cam[c])
        d_mm = translation_error_mm(T[c], alt.T_ref_cam[c])
        moved[cid] = {"rot_deg": d_deg, "trans_mm": d_mm}
    found = {"depth_pattern_max": max(pattern.values()), "moved": moved}
    for cid, weak in pattern_weak(found, opt).items():
        entry = out.get(cid)
        if entry is not None and entry.get("status") == "ok":
            entry.update(weak)
    return out, {**found, "cpu_seconds": time.process_time() - c0}


def pattern_weak(found: dict[str, Any], opt: SolveOptions) -> dict[str, dict[str, str]]:
    """Per camera that the pattern check (``found``: its ``depth_pattern_max`` and per camera
    ``moved``) moved beyond ``opt.pattern_check_deg`` or ``opt.pattern_check_m``: the ``weak``
    status, its reason and what would help (the batch solve's and the stream's alike)."""
    out: dict[str, dict[str, str]] = {}
    for cid, m in (found.get("moved") or {}).items():
        d_deg, d_mm = float(m["rot_deg"]), float(m["trans_mm"])
        if d_deg > opt.pattern_check_deg or d_mm > 1000.0 * opt.pattern_check_m:
            out[cid] = {
                "status": "weak",
                "reason": (
                    f"the depth shows a smooth relative error of up to "
                    f"{100 * float(found['depth_pattern_max']):.2f} % (a fixed pattern); solved with "
                    f"each camera's depth-scale field the camera moves by {d_deg:.2f} deg / {d_mm:.1f} mm, "
                    f"beyond {opt.pattern_check_deg:g} deg / {1000 * opt.pattern_check_m:g} mm: its pose "
                    f"depends on an error no residual shows"
                ),
                "help": "calibrate the depth sensors' fixed pattern, or more overlap at nearer range",
            }
    return out


def solve_batch(
    batch: RigBatch,
    T_init: list[FloatArray],
    options: SolveOptions | None = None,
    T_prior: list[FloatArray] | None = None,
    on_iteration: Callable[[int, Stage, list[FloatArray]], None] | None = None,
    prior_scale: list[float] | None = None,
    moving: list[int] | None = None,
    alternatives: Callable[[], list[list[FloatArray]]] | None = None,
) -> SolveResult:
    """Refine every camera's ``T_ref_cam`` (4x4, camera-to-reference) from ``T_init``.

    ``T_prior`` (default ``T_init``) anchors the weak prior factors; the reference camera is held
    at the identity; ``prior_scale`` (per camera, default 1) scales their sigmas: the stream engine
    re-solves a moved camera with the others held, and with ``moving`` (those cameras) associates
    and matches only the pairs with one of them. ``on_iteration(outer, stage, T)`` is called
    after every outer iteration. Returns poses, 6x6 marginal covariances ([rot, trans]) and stats,
    among them ``camera_status`` per camera and ``failures`` (empty when the solve succeeded).

    With ``options.verdict`` each camera's status also weighs the images' evidence
    (:mod:`gmac_graph.solve.status`); a camera found ``inconsistent`` is re-solved, the others
    held, from alternative starts: its prior's placement and each pose list ``alternatives()``
    returns (e.g. the features prior's, called only when needed), and the first start whose
    result the images agree with wins (``stats["escape"]`` lists the tries).
    """
    opt = options or SolveOptions()
    tune_process()
    t0, c0 = time.perf_counter(), time.process_time()
    n = len(batch.camera_ids)
    if len(T_init) != n:
        raise ValueError(f"T_init: expected {n} poses, got {len(T_init)}")
    if prior_scale is not None and len(prior_scale) != n:
        raise ValueError(f"prior_scale: expected {n} values, got {len(prior_scale)}")
    T_ref = invert(T_init[batch.reference])
    T = [T_ref @ Ti for Ti in T_init]  # in the reference camera's frame
    T_start = list(T)
    prior = [T_ref @ Tp for Tp in (T_prior or T_init)]
    timing = {"setup": 0.0, "associate": 0.0, "optimize": 0.0, "marginals": 0.0}
    cpu = dict(timing)  # the same phases in CPU seconds (time.process_time: the machine may be shared)
    problem = _Problem(batch, opt, prior, prior_scale, T, moving)
    wide = problem.associate(T, WIDE)
    stages, start_median = choose_stages(problem, T, opt, wide)
    last = stages[-1]
    before = term_medians(problem, T, wide)
    timing["setup"], cpu["setup"] = time.perf_counter() - t0, time.process_time() - c0
    iterations = outer = 0
    failures: list[str] = []
    notes: list[str] = []
    cycles_used = 0
    priors = problem.prior_graph()
    depth_stages = [s for s in stages if s.use_depth]
    gains_tested = False
    for stage in stages:
        T_before = list(T)
        if stage.photo != "coarse":
            problem.measured.release("coarse")  # (none yet, or the coarse stages are over)
        active = stage.use_depth and stage is depth_stages[-1]
        if active != problem.gains_active:  # the gains join once the poses are near (last 2 levels)
            problem.gains_active = active
            priors = problem.prior_graph()
        for it in range(stage.outer_iterations):
            t_a, c_a = time.perf_counter(), time.process_time()
            # a keypoint-only stage uses no association (its matches do not depend on the pose);
            # the association depends on the poses alone (not on the gains), so the gains' test
            # below reads its depth rows
            assoc = problem.associate(T, stage) if stage.use_depth else NO_ASSOCIATION
            timing["associate"] += time.perf_counter() - t_a
            cpu["associate"] += time.process_time() - c_a
            if it == 1 and problem.gains_active and not gains_tested:
                # after one pass at the last level, each gain's marginal says whether the data show it
                gains_tested = True
                sigma, chi2 = _gain_sigmas(problem, T, stage, priors, assoc)
                if problem.hold_gains(sigma=sigma) | problem.hold_fields(chi2=chi2):
                    priors = problem.prior_graph()  # the held cameras' gains leave the graph
            if problem.gains_active and it == opt.depth_field_passes and any(problem.fielded):
                problem.fields_frozen = True  # the fields held at their estimate from here on
                priors = problem.prior_graph()
            outer += 1
            t_a, c_a = time.perf_counter(), time.process_time()
            graph, loop_info = problem.data_graph(T, stage, assoc, with_cycle=True)
            cycles_used = loop_info["cycle"]
            graph.push_back(priors)
            timing["associate"] += time.perf_counter() - t_a
            cpu["associate"] += time.process_time() - c_a
            t_o, c_o = time.perf_counter(), time.process_time()
            optimizer = _lm(graph, _values_of(T, problem), opt, stage.lm_iterations)
            try:
                result = optimizer.optimize()
            except RuntimeError as exc:  # an indeterminate system: keep the estimate we had
                failures.append(f"stage gate {stage.gate_m} m: {str(exc).splitlines()[0]}")
                break
            timing["optimize"] += time.perf_counter() - t_o
            cpu["optimize"] += time.process_time() - c_o
            iterations += optimizer.iterations()
            T_new = [matrix_from_pose(result.atPose3(pose_key(c))) for c in range(n)]
            for c in range(n):
                if problem.live(c):
                    problem.gains[c] = np.asarray(result.atVector(gain_key(c)))
                if problem.live_field(c):
                    problem.fields[c] = np.asarray(result.atVector(field_key(c)))
            if problem.gains_active and problem.hold_gains(limit=MAX_GAIN_ERROR):
                priors = problem.prior_graph()
                notes.append("a depth gain ran beyond 5 %: held at 1")
            if problem.gains_active and problem.hold_fields(limit=MAX_GAIN_ERROR):
                priors = problem.prior_graph()
                notes.append("a depth-scale field ran beyond 5 %: held at 0")
            if stage.max_step_deg > 0:
                T_new = [
                    _limit_step(a, b, stage.max_step_deg, stage.max_step_m)
                    for a, b in zip(T, T_new, strict=True)
                ]
            steps = [_step_px(a, b) for a, b in zip(T, T_new, strict=True)]
            T = T_new
            if on_iteration is not None:
                on_iteration(outer, stage, T)
            tol = stage.tolerance_scale
            if (
                max(s[0] for s in steps) < tol * opt.convergence_rot_deg
                and max(s[1] for s in steps) < tol * opt.convergence_trans_m
                and (gains_tested or not problem.gains_active or stage.outer_iterations < 2)
            ):
                break
        start = wide if all(a is b for a, b in zip(T_before, T_start, strict=True)) else None
        if not stage.use_depth and _agreeing_points(problem, T) < _agreeing_points(
            problem, T_before, wide=start
        ):
            # the keypoint pre-alignment trusts matches alone: where the depth agrees less after it
            # (wrong matches on repetitive texture, little overlap), the start is kept
            T = T_before
            notes.append("keypoint pre-alignment reverted: the depth agreed less after it")
    t_m, c_m = time.perf_counter(), time.process_time()
    if not problem.gains_active and (any(problem.gained) or any(problem.fielded)):
        problem.gains_active = True
        priors = problem.prior_graph()
    if problem.gains_active and not gains_tested:
        sigma, chi2 = _gain_sigmas(problem, T, last, priors)
        if problem.hold_gains(sigma=sigma) | problem.hold_fields(chi2=chi2):
            priors = problem.prior_graph()  # converged in one pass: the test still decides what is held
    final = _final_state(problem, T, last, priors, cycles_used)
    escape: list[dict[str, Any]] = []
    if opt.verdict:
        bad = [c for c, cid in enumerate(batch.camera_ids) if final.status[cid]["status"] == "inconsistent"]
        if bad:
            T_esc, escape = _escape(batch, T, bad, opt, prior, prior_scale, final.evidence, alternatives)
            if T_esc is not T:
                T = T_esc
                final = _final_state(problem, T, last, priors, cycles_used)
    restart: dict[str, Any] | None = None
    moved_mm = max(translation_error_mm(a, b) for a, b in zip(T_start, T, strict=True))
    carried = moved_mm > 1000.0 * opt.fine_restart_m  # from its start, by the coarse-to-fine solve
    if opt.verdict and opt.fine_restart and carried and len(stages) > 1 and _confounded(final.evidence):
        T_fine, restart = _fine_restart(batch, T_start, opt, prior, prior_scale, final.evidence)
        if T_fine is not None:
            T = T_fine
            final = _final_state(problem, T, last, priors, cycles_used)
    assoc, data, info, values, status = final.assoc, final.data, final.info, final.values, final.status
    covs, cov_stats = final.covs, final.cov_stats
    pattern_check = None
    if opt.verdict and opt.pattern_check and opt.depth_gain and not opt.depth_field:
        status, pattern_check = _pattern_check(batch, T, opt, prior, prior_scale, status, cov_stats)
    timing["verdict"] = final.seconds_verdict
    gain_covs = final.gain_covs
    vf_depth = cov_stats["variance_factor_depth"]
    rows = rows_of(assoc, "depth")
    after = term_medians(problem, T, assoc)
    timing["marginals"], cpu["marginals"] = time.perf_counter() - t_m, time.process_time() - c_m
    moved = max(max(_step_px(a, b)) for a, b in zip(T_start, T, strict=True))
    d0 = before.get("depth_m")
    if moved == 0.0 and d0 is not None and d0 > 3.0 * float(opt.noise.depth_sigma(np.array(1.5))):
        failures.append("the solve did not move from its start although the depth disagrees there")
    if not len(rows) and opt.use_reprojection:
        failures.append("no depth point was associated between any two cameras")
    unconstrained = [cid for cid, s in status.items() if s["status"] == "unconstrained"]
    stats: dict[str, Any] = {
        "batches": 1,
        "frames": batch.n_frames,
        "factors": {
            k: info.get(k, 0) for k in ("depth", "photo", "cycle", "keypoint", "points", "photo_points")
        },
        "pairs": [f"{batch.camera_ids[i]}-{batch.camera_ids[j]}" for i, j in assoc.pairs],
        "iterations": iterations,
        "outer_iterations": outer,
        "stages": [f"{s.gate_m:g} m/{s.photo}" for s in stages],
        "start_median_depth_m": start_median,
        "final_error": float(data.error(values)),
        "variance_factor": vf_depth,
        "uncertainty": cov_stats,
        "seconds": time.perf_counter() - t0,
        "seconds_by_phase": timing,
        "cpu_seconds": time.process_time() - c0,
        "cpu_seconds_by_phase": cpu,
        "residual_medians_before": before,
        "residual_medians_after": after,
        "camera_status": status,
        "unconstrained": unconstrained,
        "weak": [cid for cid, s in status.items() if s["status"] == "weak"],
        "failures": failures,
        "notes": notes,
    }
    if escape:
        stats["escape"] = escape
    if restart is not None:
        stats["fine_restart"] = restart
    if pattern_check is not None:
        stats["pattern_check"] = pattern_check
    if any(problem.gained) or problem.held:
        stats["depth_gain"] = {
            batch.camera_ids[c]: {
                "gain": float(problem.gains[c, 0]),
                "offset_m": float(problem.gains[c, 1]),
                "estimated": bool(problem.gained[c] and c != batch.reference),
            }
            for c in range(n)
            if problem.gained[c] or c in problem.held
        }
    basis = next((b for b in problem.bases if b is not None), None)
    if opt.depth_gain and opt.depth_field and basis is not None:
        stats["depth_field"] = {
            "grid": list(basis.grid),
            "chi2_per_coefficient": {
                batch.camera_ids[c]: float(x) if np.isfinite(x := problem.field_chi2[c]) else None
                for c in range(n)
                if problem.bases[c] is not None
            },
            "cameras": {
                batch.camera_ids[c]: [float(a) for a in problem.fields[c]]
                for c in range(n)
                if problem.fielded[c]
            },
        }
    return SolveResult(
        T_ref_cam=T,
        cov=covs,
        stats=stats,
        depth_gain=[
            problem.gains[c].copy() if problem.gained[c] or c in problem.held else None for c in range(n)
        ],
        depth_gain_cov=[cv if problem.gained[c] else None for c, cv in enumerate(gain_covs)],
    )
