"""The batch solve: sample, associate, solve, repeat; coarse-to-fine when the start is rough.

Association (which points and matches take part, and their gates) is decided at the current
estimate *outside* LM, as ICP does: a mask inside the cost rewards the optimizer for pushing
points out of it and stalls LM (design.md). Each outer iteration builds a fresh factor graph at
the current estimate, runs LM with that set fixed, and re-associates.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.depth import DepthLevel, DepthStack
from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.cycle import CycleMeasurement, cycle_factor, cycle_residual
from gmac_graph.factors.keypoints import KeypointMeasurement, keypoint_factor, keypoint_residual
from gmac_graph.factors.prior import gauge_prior_factor, pose_prior_factor
from gmac_graph.factors.reprojection import (
    DepthPairMeasurement,
    DepthTargetMeasurement,
    depth_residual,
    depth_target_factor,
)
from gmac_graph.features import Features, detect, match, pnp_inliers
from gmac_graph.geometry import (
    backproject,
    matrix_from_pose,
    pose_from_matrix,
    rotation_error_deg,
    translation_error_mm,
)
from gmac_graph.options import KEYPOINT_ALIGN, SolveOptions, Stage
from gmac_graph.sampling import interior_pixels, sample_pixels, select_triplets
from gmac_graph.scene import Scene

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def pose_key(index: int) -> int:
    return int(gtsam.symbol("x", index))


@dataclass
class RigBatch:
    """A batch of synchronized frames: per camera its intrinsics, depth stack (None without
    depth) and BGR images per frame (None without images)."""

    camera_ids: list[str]
    K: list[FloatArray]
    reference: int
    depths: list[DepthStack | None]
    images: list[list[NDArray[np.uint8]] | None]
    n_frames: int


def batch_from_scene(scene: Scene, options: SolveOptions, frames: list[int] | None = None) -> RigBatch:
    """Stack a scene's frames (all, or the listed ones) per camera."""
    idx = list(range(len(scene.frames))) if frames is None else frames
    depths: list[DepthStack | None] = []
    images: list[list[NDArray[np.uint8]] | None] = []
    for cam in scene.cameras:
        maps = [scene.frames[f].depths[cam.id] for f in idx if cam.id in scene.frames[f].depths]
        if len(maps) == len(idx):
            depths.append(DepthStack(raw=np.stack(maps), grad_sigma_px=options.grad_sigma_px))
        else:
            depths.append(None)
        imgs = [scene.frames[f].images[cam.id] for f in idx if cam.id in scene.frames[f].images]
        images.append(imgs if len(imgs) == len(idx) else None)
    return RigBatch(
        camera_ids=scene.camera_ids,
        K=[c.K for c in scene.cameras],
        reference=scene.camera_ids.index(scene.reference),
        depths=depths,
        images=images,
        n_frames=len(idx),
    )


def rig_batch(
    camera_ids: list[str],
    K: list[FloatArray],
    reference: int,
    depths: list[FloatArray | None],
    images: list[NDArray[np.uint8] | None] | None = None,
) -> RigBatch:
    """One synchronized capture as a batch: per camera a (H, W) depth map in metres (0 invalid;
    None without depth) and optionally a BGR image."""
    imgs = images if images is not None else [None] * len(camera_ids)
    return RigBatch(
        camera_ids=list(camera_ids),
        K=list(K),
        reference=reference,
        depths=[None if d is None else DepthStack(raw=np.asarray(d, dtype=np.float64)[None]) for d in depths],
        images=[None if im is None else [im] for im in imgs],
        n_frames=1,
    )


@dataclass
class CameraSamples:
    frame: IntArray  # (N,)
    uv: FloatArray  # (N, 2)
    X: FloatArray  # (N, 3)
    sigma: FloatArray  # (N,) depth noise of the sample


@dataclass
class KeypointPair:
    X_i: FloatArray
    uv_j: FloatArray


@dataclass
class SolveResult:
    T_ref_cam: list[FloatArray]
    cov: list[FloatArray]
    stats: dict[str, Any] = field(default_factory=dict)


def draw_samples(batch: RigBatch, options: SolveOptions) -> list[CameraSamples | None]:
    rng = np.random.default_rng(options.seed)
    out: list[CameraSamples | None] = []
    for c, stack in enumerate(batch.depths):
        if stack is None:
            out.append(None)
            continue
        frames, uvs, ranks = [], [], []
        for f in range(stack.raw.shape[0]):
            px = sample_pixels(
                stack.raw[f],
                options.sample_pool_per_frame,
                rng,
                options.structure_weight,
                jump_rel=stack.jump_rel,
                jump_abs=stack.jump_abs,
                cells=stack.cells[f],
            )
            frames.append(np.full(len(px), f, dtype=np.int64))
            uvs.append(px)
            ranks.append(np.arange(len(px)))
        # interleave the frames by draw rank, so that a prefix of the pool spans every frame
        order = np.argsort(np.concatenate(ranks), kind="stable")
        frame = np.concatenate(frames)[order]
        px = np.concatenate(uvs)[order]
        z = stack.level(options.lift_smooth_px).values[frame, px[:, 1], px[:, 0]]
        uv = px.astype(np.float64)
        out.append(
            CameraSamples(
                frame=frame, uv=uv, X=backproject(batch.K[c], uv, z), sigma=options.noise.depth_sigma(z)
            )
        )
    return out


ImageMatches = dict[tuple[int, int, int], tuple[Features, Features, NDArray[np.int64]]]


def match_images(
    batch: RigBatch, options: SolveOptions, pairs: list[tuple[int, int]] | None = None
) -> ImageMatches:
    """ORB features of every image and their matches, once per unordered camera pair (``pairs``,
    default all) and frame: ``{(a, b, frame): (features a, features b, index pairs)}``. Images
    only (OpenCV releases the GIL here), so it can run beside the depth work."""
    n = len(batch.camera_ids)
    feats: list[list[Features] | None] = []
    for imgs in batch.images:
        feats.append([detect(im, options.max_keypoints) for im in imgs] if imgs is not None else None)
    todo = pairs if pairs is not None else [(i, j) for i in range(n) for j in range(i + 1, n)]
    out: ImageMatches = {}
    for a, b in todo:
        fa, fb = feats[a], feats[b]
        if fa is None or fb is None:
            continue
        for f in range(batch.n_frames):
            idx = match(fa[f], fb[f])
            if len(idx) >= 6:
                out[(a, b, f)] = (fa[f], fb[f], idx)
    return out


def match_keypoints(
    batch: RigBatch, options: SolveOptions, matches: ImageMatches | None = None
) -> dict[tuple[int, int], KeypointPair]:
    """Per ordered pair (i, j): keypoints of i lifted with i's depth and their matches in j, over
    all frames, kept only when PnP-RANSAC agrees (at least ``min_keypoint_matches``). Images are
    matched once per unordered pair and frame (:func:`match_images`); both directions reuse it."""
    if matches is None:
        matches = match_images(batch, options)
    interior = [
        None
        if st is None
        else [
            interior_pixels(st.raw[f], st.jump_rel, st.jump_abs, margin=4, cells=st.cells[f])
            for f in range(st.raw.shape[0])
        ]
        for st in batch.depths
    ]
    lifted: dict[tuple[int, int], tuple[list[FloatArray], list[FloatArray]]] = {}
    for (a, b, f), (feat_a, feat_b, idx) in matches.items():
        feat = {a: feat_a, b: feat_b}
        col = {a: 0, b: 1}
        # lift each side with its own depth where it has a clean surface there
        lifted_f: dict[int, tuple[NDArray[np.bool_], FloatArray]] = {}
        for cam in (a, b):
            stack, interior_c = batch.depths[cam], interior[cam]
            if stack is None or interior_c is None:
                continue
            uv_c = feat[cam].uv[idx[:, col[cam]]]
            smp = stack.sample(np.full(len(uv_c), f, dtype=np.int64), uv_c, options.lift_smooth_px)
            # a corner on a silhouette has no single depth: only keypoints on smooth surfaces
            c = np.clip(np.round(uv_c).astype(np.int64), 0, [stack.shape[1] - 1, stack.shape[0] - 1])
            good = smp.valid & interior_c[f][c[:, 1], c[:, 0]]
            lifted_f[cam] = (good, backproject(batch.K[cam], uv_c, smp.value))
        if not lifted_f:
            continue
        # one geometric check per image pair (PnP-RANSAC from whichever side has depth),
        # shared by both directions
        src = a if a in lifted_f else b
        dst = b if src == a else a
        good_src, X_src = lifted_f[src]
        uv_dst = feat[dst].uv[idx[:, col[dst]]]
        inl = np.zeros(len(idx), dtype=bool)
        inl[good_src] = pnp_inliers(X_src[good_src], uv_dst[good_src], batch.K[dst])
        for i, j in ((a, b), (b, a)):
            if i not in lifted_f:
                continue
            good_i, X_i = lifted_f[i]
            keep = inl & good_i
            Xs, uvs = lifted.setdefault((i, j), ([], []))
            Xs.append(X_i[keep])
            uvs.append(feat[j].uv[idx[keep, col[j]]])
    out: dict[tuple[int, int], KeypointPair] = {}
    for key, (Xs, uvs) in lifted.items():
        if sum(len(x) for x in Xs) >= options.min_keypoint_matches:
            out[key] = KeypointPair(X_i=np.concatenate(Xs), uv_j=np.concatenate(uvs))
    return out


@dataclass
class PairAssociation:
    """Which sampled points take part in each ordered pair (i, j) at one estimate."""

    pairs: dict[tuple[int, int], DepthPairMeasurement]  # the gated points and their 1/sigma
    overlap: dict[tuple[int, int], float]  # share of i's samples that j sees consistently
    residuals_m: list[FloatArray]  # the kept points' depth residuals (metres), per pair
    scales: dict[tuple[int, int], float]  # robust residual spread per pair, in sensor sigmas


def _parts(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    return T[:3, :3], T[:3, 3]


class _Problem:
    """Everything bound to one batch: samples, matches, the depth levels, and the graph builder."""

    def __init__(
        self,
        batch: RigBatch,
        options: SolveOptions,
        T_prior: list[FloatArray],
        prior_scale: list[float] | None = None,
    ) -> None:
        self.batch = batch
        self.opt = options
        self.n = len(batch.camera_ids)
        self.T_prior = T_prior
        self.prior_scale = prior_scale or [1.0] * self.n
        self.edge_margin_px = options.stages[-1].edge_margin_px
        # ORB detection and matching (images only) run beside the depth sampling
        with ThreadPoolExecutor(max_workers=1) as pool:
            image_matches = pool.submit(match_images, batch, options) if options.use_keypoints else None
            self.samples = (
                draw_samples(batch, options)
                if (options.use_reprojection or options.use_cycle)
                else [None] * self.n
            )
            matches = image_matches.result() if image_matches is not None else None
        self.focal = float(np.mean([K[0, 0] for K in batch.K]))
        zs = [np.median(s.X[:, 2]) for s in self.samples if s is not None and len(s.X)]
        self.depth_median = float(np.median(zs)) if zs else 2.0
        self.keypoints: dict[tuple[int, int], KeypointPair] = {}
        if options.use_keypoints:
            # every pair is tried: a rough prior can hide an overlap, and PnP-RANSAC rejects the
            # pairs that share nothing
            self.keypoints = match_keypoints(batch, options, matches)

    def level(self, c: int, stage: Stage) -> DepthLevel | None:
        stack = self.batch.depths[c]
        return None if stack is None else stack.level(stage.smooth_px)

    def depth_pairs(self, T: list[FloatArray], stage: Stage) -> PairAssociation:
        """Associate every ordered pair at estimate ``T``."""
        meas: dict[tuple[int, int], DepthPairMeasurement] = {}
        overlap: dict[tuple[int, int], float] = {}
        kept: list[FloatArray] = []
        scales: dict[tuple[int, int], float] = {}
        noise = self.opt.noise
        for i in range(self.n):
            s_all = self.samples[i]
            if s_all is None or len(s_all.X) == 0:
                continue
            st = stage.point_stride
            s = (
                s_all
                if st <= 1
                else CameraSamples(
                    frame=s_all.frame[::st], uv=s_all.uv[::st], X=s_all.X[::st], sigma=s_all.sigma[::st]
                )
            )
            for j in range(self.n):
                lvl = self.level(j, stage)
                if i == j or lvl is None:
                    continue
                probe = DepthPairMeasurement(
                    X_i=s.X, frame=s.frame, inv_sigma=np.ones(len(s.X)), K_j=self.batch.K[j], depth_j=lvl
                )
                res = depth_residual(*_parts(T[i]), *_parts(T[j]), probe, False)
                z_j = s.X[:, 2] + res.raw_m  # approx. predicted depth in j (only for the noise model)
                sigma = np.sqrt(s.sigma**2 + noise.depth_sigma(np.abs(z_j)) ** 2)
                sigma = np.maximum(sigma, stage.sigma_floor_m)
                r_w = np.abs(res.raw_m) / sigma
                cand = res.valid & (np.abs(res.raw_m) < stage.gate_m)
                if self.edge_margin_px > 0:
                    stack_j = self.batch.depths[j]
                    assert stack_j is not None
                    cand &= stack_j.distance_to_edge(s.frame, res.uv_j) > self.edge_margin_px
                if cand.sum() < 10:
                    overlap[(i, j)] = float(cand.sum()) / len(s.X)
                    continue
                # adaptive scale (in sensor sigmas): wide while the pose is off, ~1 once it fits,
                # so the gate and the kernel follow the residuals instead of a fixed threshold
                scale = max(1.0, 1.4826 * float(np.median(r_w[cand])))
                ok = cand & (r_w < max(stage.gate_sigmas, 3.0 * scale))
                n_ok = int(ok.sum())
                # every pair takes the same number of points from the front of the pool: a pair
                # with little overlap digs deeper into it instead of getting fewer points
                cap = self.opt.points_per_frame * self.batch.n_frames // max(st, 1)
                ok[np.flatnonzero(ok)[cap:]] = False
                overlap[(i, j)] = float(n_ok) / len(s.X)
                if overlap[(i, j)] < self.opt.min_overlap or ok.sum() < 10:
                    continue
                meas[(i, j)] = DepthPairMeasurement(
                    X_i=s.X[ok],
                    frame=s.frame[ok],
                    inv_sigma=1.0 / sigma[ok],
                    K_j=self.batch.K[j],
                    depth_j=lvl,
                )
                scales[(i, j)] = scale
                kept.append(res.raw_m[ok])
        return PairAssociation(pairs=meas, overlap=overlap, residuals_m=kept, scales=scales)

    def cycles(
        self,
        T: list[FloatArray],
        stage: Stage,
        overlap: dict[tuple[int, int], float],
        rng: np.random.Generator,
    ) -> dict[tuple[int, int, int], CycleMeasurement]:
        out: dict[tuple[int, int, int], CycleMeasurement] = {}
        triplets = select_triplets(
            overlap, self.n, max(self.opt.min_overlap, 0.05), self.opt.max_triplets_per_camera
        )
        gate_px = stage.cycle_gate_px
        for i, j, k in triplets:
            s = self.samples[i]
            lj, lk = self.level(j, stage), self.level(k, stage)
            if s is None or lj is None or lk is None:
                continue
            probe = CycleMeasurement(
                uv_i=s.uv,
                X_i=s.X,
                frame=s.frame,
                K_i=self.batch.K[i],
                K_j=self.batch.K[j],
                K_k=self.batch.K[k],
                depth_j=lj,
                depth_k=lk,
                weight=1.0,
            )
            res = cycle_residual((_parts(T[i]), _parts(T[j]), _parts(T[k])), probe, False)
            err = np.linalg.norm(res.raw_px, axis=1)
            cand = res.valid & (err < gate_px)
            # like the pair points, the chain must stay clear of j's and k's depth edges, where a
            # small pose error switches it to another surface
            sj, sk = self.batch.depths[j], self.batch.depths[k]
            if self.edge_margin_px > 0 and sj is not None and sk is not None:
                cand &= sj.distance_to_edge(s.frame, res.uv_j) > self.edge_margin_px
                cand &= sk.distance_to_edge(s.frame, res.uv_k) > self.edge_margin_px
            if cand.sum() < 10:
                continue
            # the cycle's pixel noise grows with depth noise and baseline: whiten by the larger of
            # the nominal sigma and the robust spread seen at the current estimate
            sigma_px = max(self.opt.noise.cycle_sigma_px, 1.4826 * float(np.median(err[cand])) / 1.1774)
            ok = np.flatnonzero(cand & (err < 3.0 * sigma_px * 1.1774 + 1.0))
            if len(ok) < 10:
                continue
            if len(ok) > self.opt.cycle_points_per_triplet:
                ok = np.sort(rng.choice(ok, self.opt.cycle_points_per_triplet, replace=False))
            out[(i, j, k)] = CycleMeasurement(
                uv_i=s.uv[ok],
                X_i=s.X[ok],
                frame=s.frame[ok],
                K_i=self.batch.K[i],
                K_j=self.batch.K[j],
                K_k=self.batch.K[k],
                depth_j=lj,
                depth_k=lk,
                weight=np.sqrt(self.opt.noise.lambda_cycle) / sigma_px,
            )
        return out

    def keypoint_pairs(self, T: list[FloatArray], stage: Stage) -> dict[tuple[int, int], KeypointMeasurement]:
        out: dict[tuple[int, int], KeypointMeasurement] = {}
        for (i, j), kp in self.keypoints.items():
            probe = KeypointMeasurement(X_i=kp.X_i, uv_j=kp.uv_j, K_j=self.batch.K[j], inv_sigma_px=1.0)
            res = keypoint_residual(*_parts(T[i]), *_parts(T[j]), probe, False)
            err = np.linalg.norm(res.raw_px, axis=1)
            cand = err < stage.keypoint_gate_px
            if cand.sum() < self.opt.min_keypoint_matches // 2:
                continue
            # robust per-axis spread of the matches at this estimate (1.1774: median of a 2-D
            # Gaussian's radius in sigmas)
            sigma_px = max(self.opt.noise.keypoint_sigma_px, float(np.median(err[cand])) / 1.1774)
            ok = cand & (err < 3.0 * sigma_px * 1.1774 + 1.0)
            if ok.sum() < self.opt.min_keypoint_matches // 2:
                continue
            out[(i, j)] = KeypointMeasurement(
                X_i=kp.X_i[ok], uv_j=kp.uv_j[ok], K_j=self.batch.K[j], inv_sigma_px=1.0 / sigma_px
            )
        return out

    def graph(
        self, T: list[FloatArray], stage: Stage, rng: np.random.Generator
    ) -> tuple[gtsam.NonlinearFactorGraph, dict[str, Any]]:
        g = gtsam.NonlinearFactorGraph()
        noise = self.opt.noise
        info: dict[str, Any] = {"depth": 0, "cycle": 0, "keypoint": 0, "points": 0}
        g.add(gauge_prior_factor(pose_key(self.batch.reference), noise))
        for c in range(self.n):
            if c != self.batch.reference:
                g.add(
                    pose_prior_factor(
                        pose_key(c), pose_from_matrix(self.T_prior[c]), noise, self.prior_scale[c]
                    )
                )
        constrained = np.zeros(self.n, dtype=bool)
        assoc = self.depth_pairs(T, stage) if stage.use_depth else PairAssociation({}, {}, [], {})
        pairs, overlap = assoc.pairs, assoc.overlap
        info["overlap"] = overlap
        depth_scale = float(np.median(list(assoc.scales.values()))) if assoc.scales else 1.0
        if self.opt.use_reprojection:
            # one factor per target camera carries all its pairs (same residuals, fewer lookups);
            # each pair keeps its own adaptive kernel width via a per-point residual scaling
            for j in range(self.n):
                src = [i for i in range(self.n) if (i, j) in pairs]
                if not src:
                    continue
                for i in src:
                    info["depth"] += 1
                    info["points"] += len(pairs[(i, j)].X_i)
                    constrained[[i, j]] = True
                tm = DepthTargetMeasurement.concat([pairs[(i, j)] for i in src])
                # the kernel widens with the residual spread while the pose is off (one scale for
                # all pairs: a per-pair one would trust most the pairs that agree with the estimate)
                g.add(
                    depth_target_factor(
                        pose_key(j),
                        [pose_key(i) for i in src],
                        tm,
                        robust_unit(len(tm.X), stage.kernel, noise.huber_k * depth_scale),
                    )
                )
        if self.opt.use_cycle and stage.use_depth and stage.use_cycle:
            for (i, j, k), cm in self.cycles(T, stage, overlap, rng).items():
                keys = (pose_key(i), pose_key(j), pose_key(k))
                g.add(cycle_factor(keys, cm, robust_unit(2 * len(cm.X_i), stage.kernel, noise.huber_k)))
                info["cycle"] += 1
                constrained[[i, j, k]] = True
        if self.opt.use_keypoints:
            for (i, j), km in self.keypoint_pairs(T, stage).items():
                g.add(
                    keypoint_factor(
                        pose_key(i),
                        pose_key(j),
                        km,
                        robust_unit(2 * len(km.X_i), stage.kernel, noise.huber_k),
                    )
                )
                info["keypoint"] += 1
                constrained[[i, j]] = True
        info["unconstrained"] = [
            self.batch.camera_ids[c]
            for c in range(self.n)
            if not constrained[c] and c != self.batch.reference
        ]
        return g, info

    def term_medians(self, T: list[FloatArray]) -> dict[str, float | None]:
        """Median |residual| of each term at ``T`` on raw depth with a loose gate (for stats)."""
        loose = Stage(
            smooth_px=0.0,
            gate_m=0.10,
            gate_sigmas=0.0,
            kernel="huber",
            keypoint_gate_px=50.0,
            outer_iterations=1,
        )
        out: dict[str, float | None] = {"depth_m": None, "cycle_px": None, "keypoint_px": None}
        if any(s is not None for s in self.samples):
            assoc = self.depth_pairs(T, loose)
            overlap = assoc.overlap
            if assoc.residuals_m:
                out["depth_m"] = float(np.median(np.abs(np.concatenate(assoc.residuals_m))))
            cyc = self.cycles(T, loose, overlap, np.random.default_rng(0))
            vals = [
                np.linalg.norm(
                    cycle_residual((_parts(T[i]), _parts(T[j]), _parts(T[k])), m, False).raw_px, axis=1
                )
                for (i, j, k), m in cyc.items()
            ]
            if vals:
                out["cycle_px"] = float(np.median(np.concatenate(vals)))
        kvals = [
            np.linalg.norm(keypoint_residual(*_parts(T[i]), *_parts(T[j]), m, False).raw_px, axis=1)
            for (i, j), m in self.keypoint_pairs(T, loose).items()
        ]
        if kvals:
            out["keypoint_px"] = float(np.median(np.concatenate(kvals)))
        return out


def wide_stage(options: SolveOptions) -> Stage:
    """A probe at the fine stage's smoothing (its depth level is needed anyway) with a 0.5 m gate."""
    return Stage(
        smooth_px=options.stages[-1].smooth_px,
        gate_m=0.5,
        gate_sigmas=0.0,
        kernel="huber",
        keypoint_gate_px=0,
        outer_iterations=1,
    )


def choose_stages(
    problem: _Problem, T: list[FloatArray], options: SolveOptions
) -> tuple[list[Stage], float | None]:
    """``auto``: coarse to fine from the second level; when the initial median depth disagreement
    (measured with a wide 0.5 m gate) says the start is rough, every level, preceded by a
    keypoint-only pre-alignment."""
    levels = options.stages
    if options.schedule == "fine":
        return [levels[-1]], None
    if options.schedule == "coarse":
        return list(levels), None
    kept = problem.depth_pairs(T, wide_stage(options)).residuals_m
    if not kept:
        return list(levels), None
    med = float(np.median(np.abs(np.concatenate(kept))))
    # coarse to fine always (a smoothed stage finds the basin along directions the fine one
    # barely sees); from a rough start the matched keypoints pre-align first and the coarsest
    # level runs too
    if med <= options.rough_median_m:
        return list(levels[1:]), med
    enough_matches = options.use_keypoints and len(problem.keypoints) >= problem.n - 1
    return ([KEYPOINT_ALIGN] if enough_matches else []) + list(levels), med


def _step_pixels(T_a: FloatArray, T_b: FloatArray, focal: float, depth: float) -> float:
    """How far (px) a change of a camera's pose moves the image of a point ``depth`` away."""
    return focal * (
        np.radians(rotation_error_deg(T_a, T_b)) + translation_error_mm(T_a, T_b) / 1000.0 / depth
    )


def _lm_params(options: SolveOptions) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(options.lm_max_iterations)
    p.setDiagonalDamping(True)
    p.setlambdaUpperBound(1e12)
    # each inner solve is on a fixed association: once LM stops gaining 0.1%, re-associating
    # does more good than more iterations
    p.setRelativeErrorTol(options.lm_relative_tol)
    p.setAbsoluteErrorTol(1e-9)
    return p


def _optimizer(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, options: SolveOptions) -> Any:
    if options.optimizer == "gn":
        p = gtsam.GaussNewtonParams()
        p.setMaxIterations(options.lm_max_iterations)
        p.setRelativeErrorTol(1e-4)
        return gtsam.GaussNewtonOptimizer(graph, values, p)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params(options))


def solve_batch(
    batch: RigBatch,
    T_init: list[FloatArray],
    options: SolveOptions | None = None,
    T_prior: list[FloatArray] | None = None,
    on_iteration: Callable[[int, Stage, list[FloatArray]], None] | None = None,
    prior_scale: list[float] | None = None,
) -> SolveResult:
    """Refine every camera's ``T_ref_cam`` (4x4, camera-to-reference) from ``T_init``.

    ``T_prior`` (default ``T_init``) anchors the weak prior factors; the reference camera is held
    at the identity; ``prior_scale`` (per camera, default 1) scales their sigmas: the stream engine
    re-solves a moved camera with the others held. ``on_iteration(outer, stage, T)`` is called
    after every outer iteration.
    Returns poses, 6x6 marginal covariances ([rot, trans]) and stats.
    """
    opt = options or SolveOptions()
    t0 = time.perf_counter()
    n = len(batch.camera_ids)
    if len(T_init) != n:
        raise ValueError(f"T_init: expected {n} poses, got {len(T_init)}")
    T_ref = np.linalg.inv(T_init[batch.reference])
    T = [T_ref @ Ti for Ti in T_init]  # express in the reference camera's frame
    prior = [T_ref @ Tp for Tp in (T_prior or T_init)]
    timing = {"setup": 0.0, "associate": 0.0, "optimize": 0.0, "marginals": 0.0}
    if prior_scale is not None and len(prior_scale) != n:
        raise ValueError(f"prior_scale: expected {n} values, got {len(prior_scale)}")
    problem = _Problem(batch, opt, prior, prior_scale)
    rng = np.random.default_rng(opt.seed + 1)
    before = problem.term_medians(T)
    stages, start_median = choose_stages(problem, T, opt)
    timing["setup"] = time.perf_counter() - t0
    iterations = 0
    outer = 0
    final_error = float("nan")
    failures: list[str] = []
    for stage in stages:
        # a stage's first association stays well clear of depth edges: the pose may be off by
        # several pixels; later ones follow the size of the last step
        problem.edge_margin_px = stage.edge_margin_px
        for _ in range(stage.outer_iterations):
            outer += 1
            t_a = time.perf_counter()
            graph, info = problem.graph(T, stage, rng)
            timing["associate"] += time.perf_counter() - t_a
            optimizer = _optimizer(graph, _values_of(T), opt)
            t_o = time.perf_counter()
            try:
                result = optimizer.optimize()
            except RuntimeError as exc:  # an indeterminate system: keep the estimate we had
                failures.append(str(exc).splitlines()[0])
                break
            timing["optimize"] += time.perf_counter() - t_o
            iterations += optimizer.iterations()
            final_error = float(graph.error(result))
            T_new = [matrix_from_pose(result.atPose3(pose_key(c))) for c in range(n)]
            d_rot = max(rotation_error_deg(a, b) for a, b in zip(T, T_new, strict=True))
            d_trans = max(translation_error_mm(a, b) for a, b in zip(T, T_new, strict=True)) / 1000.0
            # the next association keeps points clear of j's edges by about the last step
            step_px = max(
                _step_pixels(a, b, problem.focal, problem.depth_median) for a, b in zip(T, T_new, strict=True)
            )
            problem.edge_margin_px = float(
                np.clip(2.0 * step_px, opt.min_edge_margin_px, stage.edge_margin_px)
            )
            T = T_new
            if on_iteration is not None:
                on_iteration(outer, stage, T)
            if d_rot < opt.convergence_rot_deg and d_trans < opt.convergence_trans_m:
                break
    # marginals on the last stage's graph, re-associated at the final estimate
    graph, info = problem.graph(T, stages[-1], rng)
    t_m = time.perf_counter()
    covs = marginal_covariances(graph, _values_of(T), n)
    after = problem.term_medians(T)
    timing["marginals"] = time.perf_counter() - t_m
    stats: dict[str, Any] = {
        "batches": 1,
        "frames": batch.n_frames,
        "factors": {
            "depth": info.get("depth", 0),
            "cycle": info.get("cycle", 0),
            "keypoint": info.get("keypoint", 0),
            "points": info.get("points", 0),
        },
        "iterations": iterations,
        "outer_iterations": outer,
        "stages": [s.smooth_px for s in stages],
        "start_median_depth_m": start_median,
        "final_error": final_error,
        "seconds": time.perf_counter() - t0,
        "seconds_by_phase": timing,
        "residual_medians_before": before,
        "residual_medians_after": after,
        "unconstrained": info.get("unconstrained", []),
        "failures": failures,
    }
    return SolveResult(T_ref_cam=T, cov=covs, stats=stats)


def _values_of(T: list[FloatArray]) -> gtsam.Values:
    values = gtsam.Values()
    for c, T_ref_cam in enumerate(T):
        values.insert(pose_key(c), pose_from_matrix(T_ref_cam))
    return values


def marginal_covariances(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n: int) -> list[FloatArray]:
    try:
        marg = gtsam.Marginals(graph, values)
        return [np.asarray(marg.marginalCovariance(pose_key(c))) for c in range(n)]
    except RuntimeError:
        return [np.full((6, 6), np.nan) for _ in range(n)]


def sigmas_from_cov(cov: FloatArray) -> tuple[float, float]:
    """1-sigma (largest axis) rotation in degrees and translation in metres of a 6x6 [rot, trans]
    covariance."""
    if not np.all(np.isfinite(cov)):
        return float("nan"), float("nan")
    rot = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0))))
    trans = float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:]).max(), 0.0)))
    return rot, trans
