"""The stream of a moving rig: the extrinsics kept current as the rig's steps arrive, at a flat cost.

One step is one synchronized capture of every camera (a :class:`~gmac_graph.rig.RigBatch` of one
frame). The measurement model is the batch motion solve's (:mod:`gmac_graph.solve.motion`): views
``X_t E_c``, the association of :mod:`gmac_graph.measure.association`, view pairs chosen by
:func:`~gmac_graph.solve.motion.select_view_pairs`, rows bound by
:func:`~gmac_graph.solve.motion.rig_row_factor`. What the stream adds is the bookkeeping:

1. **Bootstrap.** The first ``bootstrap_steps`` steps are solved together by the batch motion solve
   (:func:`~gmac_graph.solve.motion.initialize_motion` where the prior places no camera, then
   :func:`~gmac_graph.solve.motion.solve_motion_checked`, whose coarse-to-fine schedule takes the
   priors into the basin); those steps are then associated at the solution (the last level) and
   seed the smoother. Until then the start is published, every camera ``unconstrained`` (waiting).
2. **Each later step:** its rig pose starts from the reference camera's keypoint odometry from the
   previous step (another camera's where that fails, the last step's motion where all do); its
   views are associated with the window's views (the batch's per-view bounds: the best
   ``same_camera_pairs`` views of the same camera and ``cross_camera_pairs`` of other cameras, each
   with its reverse) at the last level of the schedule, once: the rows are frozen as in the still
   rig's engine. The factors go to GTSAM's ``BatchFixedLagSmoother``: the rig poses of the last
   ``window_steps`` steps are variables, an older one is marginalised (its factors, and the earlier
   marginals it takes part in, linearised and eliminated: a ``LinearContainerFactor`` on what it
   touched, the extrinsics and the window's rig poses), and the extrinsics never leave. So the
   graph holds a bounded number of variables and factors whatever the history.
3. **Published per step:** the extrinsics, this step's rig pose and each camera's status, from the
   information of the whole graph (the marginals included) with every rig pose eliminated, judged
   as the batch's (:func:`~gmac_graph.solve.batch.camera_status`, the images' verdict of the
   window's cross-camera view pairs, :func:`~gmac_graph.solve.motion.motion_status`): which cameras
   are linked only by motion, which directions the motion so far leaves unobserved, and the motion
   that would observe them. The motion is named on a bounded set of key poses (a step joins when
   the rig has turned or moved enough since the last one).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np

from gmac_graph.factors.prior import gauge_prior_factor, pose_prior_factor
from gmac_graph.geometry import invert, matrix_from_pose, pose_from_matrix, rotation_angle_deg
from gmac_graph.measure.association import Measured, covisibility, prepare
from gmac_graph.measure.odometry import pnp_step
from gmac_graph.options import Stage
from gmac_graph.rig import RigBatch, pose_key
from gmac_graph.solve.batch import camera_status, lm_params
from gmac_graph.solve.motion import (
    FloatArray,
    MotionResult,
    MotionSolveOptions,
    Views,
    _Problem,
    camera_links,
    camera_pairs_evidence,
    extrinsic_information,
    initialize_motion,
    motion_kind,
    motion_status,
    rig_key,
    select_view_pairs,
    solve_motion_checked,
    view_batch,
    with_floor,
)
from gmac_graph.solve.status import PairEvidence, camera_evidence, pair_evidence, verdict


@dataclass(frozen=True)
class MotionStreamOptions:
    """The stream of a moving rig (see the module docstring)."""

    motion: MotionSolveOptions = field(default_factory=MotionSolveOptions)
    bootstrap_steps: int = 6  # steps solved together by the batch motion solve before streaming
    window_steps: int = 8  # rig poses kept as variables; older ones are marginalised
    lm_iterations: int = 6  # the smoother's LM iterations per step
    place_iterations: int = 4  # LM iterations placing a new rig pose alone on depth rows
    key_poses: int = 16  # rig poses kept to name the motion (the most recent)
    key_rot_deg: float = 5.0  # a step joins the key poses when the rig turned this much ...
    key_trans_m: float = 0.1  # ... or moved this far since the last key pose

    def __post_init__(self) -> None:
        if self.bootstrap_steps < 2:
            raise ValueError(f"bootstrap_steps: expected at least 2, got {self.bootstrap_steps}")
        if self.window_steps < 2:
            raise ValueError(f"window_steps: expected at least 2, got {self.window_steps}")


HOLD = 1e-3  # prior sigma scale of the keys held while a new rig pose is placed


@dataclass
class MotionStep:
    """What the stream publishes after a step: the extrinsics ``T_ref_cam``, the rig pose
    ``T_rig0_rigt`` of this step, each camera's status and the step's stats."""

    step: int
    version: int
    T_ref_cam: list[FloatArray]
    T_rig: FloatArray
    camera_status: dict[str, dict[str, Any]]
    stats: dict[str, Any]


@dataclass
class _StepViews(Views):
    """The views of the window: local view ``v`` is camera ``v % n`` at global step
    ``steps[v // n]`` (so the factors bind the global rig pose variables)."""

    steps: list[int] = field(default_factory=list)

    def step(self, v: int) -> int:
        return self.steps[v // self.n_cameras]


def _valid(graph: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    """``graph`` without its empty slots (the smoother leaves them where it marginalised)."""
    out = gtsam.NonlinearFactorGraph()
    for f in range(graph.size()):
        if graph.exists(f):
            out.add(graph.at(f))
    return out


class MotionStream:
    """A moving rig's extrinsics kept current one step at a time (see the module docstring).

    ``E_init``: the start ``T_ref_cam`` per camera; ``placed``: which of them the prior placed
    (the others start from the cameras' own motion at the bootstrap); default all;
    ``verify_placed``: the placements came from the first step's images, so the bootstrap checks
    them against each camera's own motion (``initialize_motion``'s ``verify_given``)."""

    def __init__(
        self,
        camera_ids: list[str],
        reference: int,
        E_init: list[FloatArray],
        options: MotionStreamOptions | None = None,
        placed: list[bool] | None = None,
        verify_placed: bool = False,
    ) -> None:
        self.opt = options or MotionStreamOptions()
        self.verify_placed = verify_placed
        self.ids = list(camera_ids)
        self.n = len(camera_ids)
        self.reference = reference
        if len(E_init) != self.n:
            raise ValueError(f"E_init: expected {self.n} extrinsics, got {len(E_init)}")
        self.E_init = [invert(E_init[reference]) @ E for E in E_init]
        self.placed = list(placed) if placed is not None else [True] * self.n
        mo = self.opt.motion
        so = mo.solve
        self._aopt = replace(
            so.effective_association, points_per_pair=mo.points_per_pair, source_points=mo.source_points
        )
        self._stage: Stage = so.stages[-1]  # every step is associated at the last level
        lag = float(self.opt.window_steps - 1)
        self.smoother = gtsam.BatchFixedLagSmoother(lag, lm_params(so, self.opt.lm_iterations))
        self.step_index = -1
        self.version = 0
        self.E = list(self.E_init)
        self.E_start = list(self.E_init)  # where unobserved directions are held
        self.X: dict[int, FloatArray] = {}  # the last estimate of every step's rig pose
        self._pending: list[RigBatch] = []  # the bootstrap's steps
        self._window: deque[tuple[int, RigBatch]] = deque()
        self._measured: dict[int, Measured] = {}  # per step in the window: its views prepared
        self._evidence: dict[tuple[int, int], PairEvidence] = {}  # global view pairs of the window
        self._overlap: set[tuple[int, int]] = set()  # camera pairs with rows, over the stream
        self._moving: set[int] = set()  # cameras with rows between their own views
        self._points: dict[int, int] = {}
        self._keys: deque[FloatArray] = deque(maxlen=self.opt.key_poses)
        self.status: dict[str, dict[str, Any]] = {}
        self._published = list(self.E_init)
        self.step_seconds: list[float] = []  # CPU seconds per step
        self.variables: list[int] = []  # variables in the smoother after each step
        self.stats: dict[str, Any] = {}

    # ----------------------------------------------------------------------------------------
    # the steps

    def add_step(self, batch: RigBatch) -> MotionStep:
        """Fold one step (one frame of every camera) in and publish the estimate."""
        c0 = time.process_time()
        if batch.camera_ids != self.ids or batch.n_frames != 1:
            raise ValueError(f"batch: expected one frame of cameras {self.ids}")
        self.step_index += 1
        t = self.step_index
        info: dict[str, Any] = {"step": t}
        if t < self.opt.bootstrap_steps - 1:
            self._pending.append(batch)
            info["phase"] = "waiting"
            self.status = self._waiting(t + 1)
        elif t == self.opt.bootstrap_steps - 1:
            self._pending.append(batch)
            info["phase"] = "bootstrap"
            info |= self._bootstrap()
            self._publish()
        else:
            info["phase"] = "stream"
            info |= self._advance(t, batch)
            self._publish()
        self.version += 1
        seconds = time.process_time() - c0
        self.step_seconds.append(seconds)
        n_vars = self.smoother.calculateEstimate().size() if self.X else 0
        n_factors = self._graph()[0].size() if self.X else 0
        self.variables.append(int(n_vars))
        info |= {"cpu_seconds": seconds, "variables": int(n_vars), "factors": int(n_factors)}
        E_pub = self.published()
        X_t = self.X.get(t, np.eye(4))
        return MotionStep(
            step=t, version=self.version, T_ref_cam=E_pub, T_rig=X_t, camera_status=self.status, stats=info
        )

    def _waiting(self, k: int) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for c, cid in enumerate(self.ids):
            if c == self.reference:
                out[cid] = {"status": "reference"}
                continue
            out[cid] = {
                "status": "unconstrained",
                "reason": f"waiting for the rig's motion: {k} of {self.opt.bootstrap_steps} steps so far",
                "help": "keep the rig moving",
            }
        return out

    def _bootstrap(self) -> dict[str, Any]:
        """The first steps by the batch motion solve; then the smoother seeded with their rows."""
        steps = self._pending
        mo = self.opt.motion
        so = mo.solve
        ref = self.reference
        given = [self.E_init[c] if self.placed[c] and c != ref else None for c in range(self.n)]
        E0, X0, init_stats = initialize_motion(steps, mo, given, verify_given=self.verify_placed)
        res = solve_motion_checked(steps, E0, X0, mo)
        self.E_start = [invert(E0[ref]) @ E for E in E0]
        self.E = list(res.T_ref_cam)
        for t, X in enumerate(res.T_world_rig):
            self.X[t] = X
            self._window.append((t, steps[t]))
            self._measured[t] = self._prepare(t, steps[t])
            self._key_pose(X)
        self._pending = []
        batch, views, measured = self._window_views()
        problem = _Problem(batch=batch, views=views, measured=measured, opt=mo)
        W = self._poses(views)
        assoc = problem.associate(W, self._stage)
        graph, info = problem.data_graph(self._stage, assoc)
        self._links(views, info["view_pairs"], assoc)
        self._harvest(views, measured)
        graph.add(gauge_prior_factor(rig_key(0), so.noise))
        graph.add(gauge_prior_factor(pose_key(ref), so.noise))
        for c in range(self.n):
            if c != ref:
                graph.add(pose_prior_factor(pose_key(c), pose_from_matrix(self.E_start[c]), so.noise))
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        for t, X in self.X.items():
            values.insert(rig_key(t), pose_from_matrix(X))
            stamps[rig_key(t)] = float(t)
        for c in range(self.n):
            values.insert(pose_key(c), pose_from_matrix(self.E[c]))
        t_last = len(steps) - 1
        self._update(graph, values, stamps, t_last)
        self._evidence_of(batch, views, W, info["view_pairs"])
        return {
            "bootstrap": {
                "initialization": init_stats,
                "solve": {
                    k: res.stats.get(k)
                    for k in ("cpu_seconds", "seconds", "outer_iterations", "view_pairs", "escape")
                },
            },
            "view_pairs": len(info["view_pairs"]),
        }

    def _advance(self, t: int, batch: RigBatch) -> dict[str, Any]:
        """One step after the bootstrap: its rig pose started by odometry, its views associated
        with the window's, the factors folded into the smoother."""
        mo = self.opt.motion
        prev_t, prev = self._window[-1]
        X_t, odometry = self._odometry(prev_t, prev, batch)
        self.X[t] = X_t
        self._window.append((t, batch))
        self._measured[t] = self._prepare(t, batch)
        batch_w, views, measured = self._window_views()
        problem = _Problem(batch=batch_w, views=views, measured=measured, opt=mo)
        W = self._poses(views)
        new = [views.view(len(views.steps) - 1, c) for c in range(self.n)]
        old = [v for v in range(len(W)) if v not in new]
        candidates = [(a, b) for a in new for b in old] + [(b, a) for a in new for b in old]
        candidates += [(a, b) for a in new for b in new if a != b]
        a_opt = replace(self._aopt, gate_m=max(self._stage.gate_m, self._aopt.gate_m))
        cov = covisibility(batch_w, measured, W, a_opt, candidates=candidates)
        # the new views' best partners, each with its reverse (the batch's bounds per view)
        chosen = select_view_pairs({k: v for k, v in cov.items() if k[0] in new}, views, mo)
        floor = mo.solve.association.min_overlap
        pairs = sorted(set(chosen) | {(b, a) for a, b in chosen if cov.get((b, a), 0.0) >= floor})
        X_t = self._place(t, problem, views, pairs)
        self.X[t] = X_t
        W = self._poses(views)
        assoc = problem.associate(W, self._stage, pairs)
        graph, info = problem.data_graph(self._stage, assoc)
        self._links(views, info["view_pairs"], assoc)
        self._harvest(views, measured)
        values = gtsam.Values()
        values.insert(rig_key(t), pose_from_matrix(X_t))
        self._update(graph, values, {rig_key(t): float(t)}, t)
        batch_w, views, _ = self._window_views()
        self._evidence_of(batch_w, views, self._poses(views), info["view_pairs"])
        self._key_pose(self.X[t])
        return {"odometry": odometry, "view_pairs": len(info["view_pairs"]), "points": info["points"]}

    def _place(
        self, t: int, problem: _Problem, views: _StepViews, pairs: list[tuple[int, int]]
    ) -> FloatArray:
        """The new rig pose refined alone (the window and the extrinsics held) on depth rows of
        its view pairs, so that the rows folded in (the photometric ones linearised on the images
        at association) are associated at a pose as good as the window's, not the odometry's."""
        so = self.opt.motion.solve
        stage = replace(self._stage, photo="off")
        assoc = problem.associate(self._poses(views), stage, pairs)
        graph, _ = problem.data_graph(stage, assoc)
        if graph.size() == 0:
            return self.X[t]
        values = gtsam.Values()
        for s in views.steps:
            values.insert(rig_key(s), pose_from_matrix(self.X[s]))
            if s != t:
                graph.add(pose_prior_factor(rig_key(s), pose_from_matrix(self.X[s]), so.noise, HOLD))
        for c in range(self.n):
            values.insert(pose_key(c), pose_from_matrix(self.E[c]))
            graph.add(pose_prior_factor(pose_key(c), pose_from_matrix(self.E[c]), so.noise, HOLD))
        try:
            result = gtsam.LevenbergMarquardtOptimizer(
                graph, values, lm_params(so, self.opt.place_iterations)
            ).optimize()
        except RuntimeError:
            return self.X[t]
        return matrix_from_pose(result.atPose3(rig_key(t)))

    def _odometry(self, prev_t: int, prev: RigBatch, batch: RigBatch) -> tuple[FloatArray, str]:
        """The new step's rig pose: the previous one moved by a camera's keypoint odometry
        (``X E D E^-1``, the reference first), else by the last step's motion."""
        X_prev = self.X[prev_t]
        order = [self.reference] + [c for c in range(self.n) if c != self.reference]
        for c in order:
            D = pnp_step(prev, batch, c, self.opt.motion.solve.noise)
            if D is not None:
                return X_prev @ self.E[c] @ D @ invert(self.E[c]), self.ids[c]
        if prev_t - 1 in self.X:
            return X_prev @ invert(self.X[prev_t - 1]) @ X_prev, "the last step's motion"
        return X_prev, "none (the last pose)"

    def _update(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, float], t: int
    ) -> None:
        """The smoother updated; the extrinsics stamped with this step so that they never leave."""
        stamps_all: dict[Any, Any] = dict(stamps)  # gtsam's stub wants SupportsInt keys
        for c in range(self.n):
            stamps_all[pose_key(c)] = float(t)
        self.smoother.update(graph, values, stamps_all)
        est = self.smoother.calculateEstimate()
        self.E = [matrix_from_pose(est.atPose3(pose_key(c))) for c in range(self.n)]
        for s, _ in self._window:
            if est.exists(rig_key(s)):
                self.X[s] = matrix_from_pose(est.atPose3(rig_key(s)))
        # the steps the smoother marginalised leave the window, with their evidence
        while self._window and not est.exists(rig_key(self._window[0][0])):
            gone, _ = self._window.popleft()
            self._measured.pop(gone, None)
        first = self._window[0][0] * self.n
        self._evidence = {k: e for k, e in self._evidence.items() if min(k) >= first}

    # ----------------------------------------------------------------------------------------
    # the window's views

    def _prepare(self, t: int, batch: RigBatch) -> Measured:
        rng = np.random.default_rng([self.opt.motion.solve.seed, t])
        return prepare(batch, self._aopt, self.opt.motion.solve.noise, rng)

    def _window_views(self) -> tuple[RigBatch, _StepViews, Measured]:
        """The window's steps as one batch of views, their prepared points and the band-passed
        images computed so far (each step's kept with the step)."""
        steps = [b for _, b in self._window]
        batch, _ = view_batch(steps)
        views = _StepViews(
            n_cameras=self.n, n_steps=len(steps), reference=self.reference, steps=[t for t, _ in self._window]
        )
        parts = [self._measured[t] for t, _ in self._window]
        measured = Measured(
            sources=[s for m in parts for s in m.sources],
            images=list(batch.images),
            opts=self._aopt,
            planes=[p for m in parts for p in m.planes],
        )
        for k, m in enumerate(parts):
            for (which, c), band in m._bands.items():
                measured._bands[(which, k * self.n + c)] = band
        return batch, views, measured

    def _harvest(self, views: _StepViews, measured: Measured) -> None:
        """Keep the band-passed images the association computed with their steps."""
        for (which, v), band in measured._bands.items():
            t = views.step(v)
            if t in self._measured:
                self._measured[t]._bands[(which, views.cam(v))] = band

    def _poses(self, views: _StepViews) -> list[FloatArray]:
        return [self.X[views.step(v)] @ self.E[views.cam(v)] for v in range(views.n_cameras * views.n_steps)]

    def _global(self, views: _StepViews, v: int) -> int:
        return views.step(v) * self.n + views.cam(v)

    def _links(self, views: _StepViews, view_pairs: set[tuple[int, int]], assoc: Any) -> None:
        for a, b in view_pairs:
            ca, cb = views.cam(a), views.cam(b)
            if ca != cb:
                self._overlap.add((ca, cb))
            else:
                self._moving.add(ca)
        for (i, j), chk in assoc.depth.items():
            if chk.points is not None:
                for v in (i, j):
                    c = views.cam(v)
                    self._points[c] = self._points.get(c, 0) + len(chk.points.X)

    def _evidence_of(
        self, batch: RigBatch, views: _StepViews, W: list[FloatArray], view_pairs: set[tuple[int, int]]
    ) -> None:
        """The images' evidence of this step's view pairs of different cameras, at the estimate."""
        if not self.opt.motion.solve.verdict:
            return
        only = {(min(a, b), max(a, b)) for a, b in view_pairs if views.cam(a) != views.cam(b)}
        if not only:
            return
        pe = pair_evidence(batch.K, batch.depths, batch.images, W, only=only)
        for (a, b), e in pe.items():
            self._evidence[(self._global(views, a), self._global(views, b))] = e

    def _key_pose(self, X: FloatArray) -> None:
        if self._keys:
            D = invert(self._keys[-1]) @ X
            if (
                rotation_angle_deg(D[:3, :3]) < self.opt.key_rot_deg
                and np.linalg.norm(D[:3, 3]) < self.opt.key_trans_m
            ):
                return
        self._keys.append(X)

    # ----------------------------------------------------------------------------------------
    # what is published

    def _graph(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        return _valid(self.smoother.getFactors()), self.smoother.calculateEstimate()

    def _publish(self) -> None:
        """Each camera's status from the data's information (the window's rows and the marginals
        of the steps that left it; not the extrinsics' weak priors) with every rig pose
        eliminated, the images' verdict and what the motion observes."""
        mo = self.opt.motion
        so = mo.solve
        graph, values = self._graph()
        cams = {pose_key(c) for c in range(self.n)}
        data = gtsam.NonlinearFactorGraph()
        for f in range(graph.size()):
            keys = list(graph.at(f).keys())
            if not (len(keys) == 1 and keys[0] in cams):  # a prior on one camera: not data
                data.add(graph.at(f))
        rigs = [rig_key(s) for s, _ in self._window if values.exists(rig_key(s))]
        H = extrinsic_information(data, values, Views(self.n, 1, self.reference), eliminate=rigs)
        links = camera_links(self._overlap, self._moving, self.reference)
        status = camera_status(H, self.E, links, self.reference, self.ids, so, self._points)
        if so.verdict and self._evidence:
            folded = camera_pairs_evidence(Views(self.n, 1, self.reference), self._evidence)
            evidence = camera_evidence(folded, self.n, self.ids, self.reference)
            status = verdict(status, evidence, self.ids, self.reference, links)
        kind = motion_kind(list(self._keys))
        self._published = motion_status(
            status, H, self.E, self.E_start, self._overlap, self._moving, kind, self.reference, self.ids, mo
        )
        self.status = status
        self.stats["motion"] = kind

    def published(self) -> list[FloatArray]:
        """The published extrinsics: the estimate with the directions the motion leaves
        unobserved held at the start."""
        return list(self._published)

    def covariances(self) -> list[FloatArray]:
        """Each camera's 6x6 marginal covariance from the smoother's graph, with the batch solve's
        systematic floor."""
        graph, values = self._graph()
        try:
            marg = gtsam.Marginals(graph, values)
            covs = [np.asarray(marg.marginalCovariance(pose_key(c))) for c in range(self.n)]
        except RuntimeError:
            return [np.full((6, 6), np.nan) for _ in range(self.n)]
        if not self._window:
            return covs
        sources = self._measured[self._window[-1][0]].sources
        relative = self.opt.motion.solve.noise.systematic_relative
        return with_floor(covs, [sources[c] for c in range(self.n)], self.reference, relative)

    def result(self) -> MotionResult:
        """The stream so far as a :class:`~gmac_graph.solve.motion.MotionResult`: the published
        extrinsics, the last estimate of every step's rig pose, the covariances and the stats."""
        path = [self.X[t] for t in sorted(self.X)]
        stats: dict[str, Any] = {
            "steps": self.step_index + 1,
            "frames": self.step_index + 1,
            "version": self.version,
            "window_steps": self.opt.window_steps,
            "bootstrap_steps": self.opt.bootstrap_steps,
            "step_seconds": list(self.step_seconds),
            "variables": list(self.variables),
            "camera_status": self.status,
            "unconstrained": [cid for cid, s in self.status.items() if s.get("status") == "unconstrained"],
            "weak": [cid for cid, s in self.status.items() if s.get("status") == "weak"],
            "inconsistent": [cid for cid, s in self.status.items() if s.get("status") == "inconsistent"],
            "motion": self.stats.get("motion", {"kind": "still"}),
            "pairs": sorted(f"{self.ids[a]}-{self.ids[b]}" for a, b in self._overlap),
            "cpu_seconds": float(sum(self.step_seconds)),
            "failures": [],
        }
        return MotionResult(T_ref_cam=self.published(), T_world_rig=path, cov=self.covariances(), stats=stats)
