"""The incremental engine: a rig's calibration kept current with iSAM2 as batches arrive.

One batch is one synchronized capture (one or more frames per camera). For each batch the engine

1. samples points on clean surfaces of every camera's depth and associates them, at the current
   estimate, with every other camera's depth (:mod:`gmac_graph.planes`); the target depth around
   each landing pixel is frozen as a local plane (:mod:`gmac_graph.factors.plane`), so a batch's
   measurements are a few numbers per point: a :class:`BatchRecord`, which serializes to a compact
   file and replays into an identical engine;
2. tests the batch against the estimate before folding it in: per camera, one robust Gauss-Newton
   step over its pairs with the others held (:meth:`Engine.move_test`) says where this batch alone
   wants it, and the step's chi-square how strongly. A camera far above its usual value (a knock,
   a loose mount) is re-solved with the core's batch solve, the others held; when that moves it
   and the batch agrees with the new pose, the camera is *moved*: it gets a new variable (an
   epoch; the old one keeps its history apart) and a ``camera_moved`` event. Otherwise its pairs
   are left out of this batch and it is listed as ``suspect``. Objects that move in the scene
   are seen consistently by synchronized cameras and do not pull any camera away;
3. updates iSAM2 and summarizes old batches: the batch that leaves the window of recent
   (nonlinear) batches is linearized at the current estimate and merged with the running summary
   into one ``LinearContainerFactor(HessianFactor)``. The graph therefore holds a bounded number
   of factors whatever the history, and an update's cost stays flat (design.md);
4. publishes the estimate with a version number and per-camera marginal covariances.

The first batch bootstraps: the core's coarse-to-fine batch solve (:func:`solve_batch`) takes the
prior into the basin, then its measurements are associated at that solution.
"""

from __future__ import annotations

import io
import json
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.depth import DepthStack
from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.plane import PlaneMeasurement, plane_factor
from gmac_graph.factors.prior import gauge_prior_factor, pose_prior_factor
from gmac_graph.geometry import (
    check_intrinsics,
    check_pose_matrix,
    invert,
    matrix_from_pose,
    pose_from_matrix,
    rotation_error_deg,
    translation_error_mm,
)
from gmac_graph.options import SolveOptions
from gmac_graph.planes import (
    NormalEquations,
    PairCheck,
    SourcePoints,
    StepTerm,
    associate_pair,
    pair_normal_equations,
    sample_sources,
    solve_step,
)
from gmac_graph.priors.align import align_poses, apply_similarity
from gmac_graph.priors.base import PriorEstimate
from gmac_graph.solve import RigBatch, sigmas_from_cov, solve_batch

FloatArray = NDArray[np.float64]

RECORD_FORMAT = "gmac-batch/1"


class EngineError(Exception):
    """A batch or record that does not fit the engine (names the field)."""


def camera_key(camera: int, epoch: int) -> int:
    """The variable of camera ``camera`` in epoch ``epoch`` (a new one after each move)."""
    return int(gtsam.symbol("x", epoch * 10000 + camera))


@dataclass(frozen=True)
class EngineOptions:
    """The stream engine's sampling, iSAM2, summarization and change-detection settings."""

    solve: SolveOptions = field(default_factory=SolveOptions)  # the bootstrap and re-solves
    source_points: int = 500  # clean points sampled per camera and frame
    points_per_pair: int = 150  # at most this many per ordered pair and frame
    plane_radius_px: int = 3  # local planes over (2r+1)^2 windows
    gate_m: float = 0.10  # loose association gate on |depth residual|
    gate_sigmas: float = 4.0  # ... then this many sigmas (or 3x the robust spread)
    inlier_sigmas: float = 3.0  # what "agrees" means for change detection
    min_pair_points: int = 30
    window: int = 2  # batches kept as nonlinear factors; older ones are summarized
    summarize: bool = True  # False: every batch stays nonlinear (a baseline for benchmarks)
    relinearize_threshold: float = 1e-3
    isam_iterations: int = 2  # iSAM2 updates per batch (the first adds the factors)
    detect: bool = True
    move_chi2: float = 40.0  # flag a camera whose move test (chi-square, 6 dof) exceeds this ...
    move_factor: float = 8.0  # ... and this many times its median over recent batches
    moved_min_rot_deg: float = 0.3  # ... and have moved at least this much (or the next)
    moved_min_trans_m: float = 0.01
    baseline_batches: int = 10  # a camera's usual move test: the median over this many batches
    held_prior_scale: float = 0.01  # prior sigma scale of the cameras held during a re-solve
    max_suspect_batches: int = 2  # recent batches kept for a re-solve "from the batches since"
    seed: int = 0


@dataclass
class BatchRecord:
    """Everything one batch added to the engine, in replayable form.

    Point arrays are float32 (the engine builds its factors from the stored values, so a replay is
    exact): for point n, camera ``source[n]``'s point ``X[n]`` lands in camera ``target[n]`` at
    ``uv0[n]`` on the plane ``z0 + grad . (uv - uv0)``.
    """

    index: int
    t: float
    epochs: list[int]  # each camera's epoch after this batch (its factors bind these)
    kernel_scale: float  # the Huber threshold's scale for this batch (robust residual spread)
    new_values: list[tuple[int, int, FloatArray]]  # (camera, epoch, T_ref_cam) inserted
    # ("gauge"|"prior", camera, epoch, T_ref_cam, sigma scale of the weak prior)
    priors: list[tuple[str, int, int, FloatArray, float]]
    source: NDArray[np.int16]
    target: NDArray[np.int16]
    X: NDArray[np.float32]
    uv0: NDArray[np.float32]
    z0: NDArray[np.float32]
    grad: NDArray[np.float32]
    inv_sigma: NDArray[np.float32]
    stats: dict[str, Any] = field(default_factory=dict)

    def to_bytes(self) -> bytes:
        meta = {
            "format": RECORD_FORMAT,
            "index": self.index,
            "t": self.t,
            "epochs": self.epochs,
            "kernel_scale": self.kernel_scale,
            "new_values": [[c, e, T.tolist()] for c, e, T in self.new_values],
            "priors": [[k, c, e, T.tolist(), sc] for k, c, e, T, sc in self.priors],
            "stats": self.stats,
        }
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            meta=np.array(json.dumps(meta)),
            source=self.source,
            target=self.target,
            X=self.X,
            uv0=self.uv0,
            z0=self.z0,
            grad=self.grad,
            inv_sigma=self.inv_sigma,
        )
        return buf.getvalue()

    @staticmethod
    def from_bytes(data: bytes, where: str = "record") -> BatchRecord:
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in ("source", "target", "X", "uv0", "z0", "grad", "inv_sigma")}
        except (OSError, ValueError, KeyError) as exc:
            raise EngineError(f"{where}: not a {RECORD_FORMAT} file ({exc})") from exc
        if meta.get("format") != RECORD_FORMAT:
            raise EngineError(f"{where}: format: expected '{RECORD_FORMAT}'")
        return BatchRecord(
            index=int(meta["index"]),
            t=float(meta["t"]),
            epochs=[int(e) for e in meta["epochs"]],
            kernel_scale=float(meta["kernel_scale"]),
            new_values=[(int(c), int(e), np.asarray(T, dtype=np.float64)) for c, e, T in meta["new_values"]],
            priors=[
                (str(k), int(c), int(e), np.asarray(T, dtype=np.float64), float(sc))
                for k, c, e, T, sc in meta["priors"]
            ],
            stats=meta["stats"],
            source=arrays["source"].astype(np.int16),
            target=arrays["target"].astype(np.int16),
            X=arrays["X"].astype(np.float32),
            uv0=arrays["uv0"].astype(np.float32),
            z0=arrays["z0"].astype(np.float32),
            grad=arrays["grad"].astype(np.float32),
            inv_sigma=arrays["inv_sigma"].astype(np.float32),
        )


@dataclass(frozen=True)
class Estimate:
    """The published calibration: ``T_ref_cam`` per camera (the reference at the identity), 6x6
    marginal covariances ([rot, trans]) and each camera's epoch."""

    version: int
    T_ref_cam: list[FloatArray]
    cov: list[FloatArray]
    epochs: list[int]

    def sigmas(self, c: int) -> tuple[float, float]:
        return sigmas_from_cov(self.cov[c])


def _pair_name(i: int, j: int) -> str:
    return f"{i}-{j}"


class Engine:
    """One rig's incremental calibration. Feed it with :meth:`add_batch` (live) or :meth:`apply`
    (replaying stored :class:`BatchRecord`s, which rebuilds the same state)."""

    def __init__(
        self,
        camera_ids: list[str],
        K: list[FloatArray],
        reference: int,
        T_prior: list[FloatArray],
        options: EngineOptions | None = None,
    ) -> None:
        self.n = len(camera_ids)
        if self.n < 2:
            raise EngineError(f"cameras: expected at least 2, got {self.n}")
        if len(K) != self.n or len(T_prior) != self.n:
            raise EngineError(f"K, T_prior: expected one per camera ({self.n})")
        if not 0 <= reference < self.n:
            raise EngineError(f"reference: expected an index below {self.n}, got {reference}")
        self.camera_ids = list(camera_ids)
        self.K = [check_intrinsics(k, f"K[{camera_ids[c]}]") for c, k in enumerate(K)]
        self.reference = reference
        T_prior = [check_pose_matrix(T, f"T_prior[{camera_ids[c]}]") for c, T in enumerate(T_prior)]
        T_ref = invert(T_prior[reference])
        self.T_prior = [T_ref @ T for T in T_prior]
        self.opt = options or EngineOptions()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.opt.relinearize_threshold)
        params.relinearizeSkip = 1
        params.findUnusedFactorSlots = True
        self.isam = gtsam.ISAM2(params)
        self.epochs = [0] * self.n
        self.version = 0
        self.events: list[dict[str, Any]] = []
        self.batch_seconds: list[float] = []
        self._window: deque[tuple[gtsam.NonlinearFactorGraph, list[int]]] = deque()
        self._summary: gtsam.LinearContainerFactor | None = None
        self._summary_index: int | None = None
        self._baselines: dict[int, deque[float]] = {}
        self._recent: deque[RigBatch] = deque(maxlen=self.opt.max_suspect_batches)
        self._suspect_streak = [0] * self.n
        self._batch_prior_count = 0
        self._theta: list[FloatArray] = list(self.T_prior)
        self.estimate: Estimate | None = None

    # ----- live path -----------------------------------------------------------------------------

    def add_batch(
        self, batch: RigBatch, t: float | None = None, prior: PriorEstimate | None = None
    ) -> BatchRecord:
        """Sample, test, fold in and publish one batch; returns its record (store it to rebuild).

        ``prior`` (optional) is this batch's own prior: on the first batch it replaces the
        engine's ``T_prior``; later it is aligned to the current estimate (a similarity where its
        scale is not metric, a rigid motion otherwise) and added as weak prior factors whose
        sigmas grow with the number of batch priors so far (the k-th counts 1/(k+1) of a weak
        prior, so their total information grows only like log k and the data wins)."""
        t0 = time.perf_counter()
        self._check_batch(batch)
        if prior is not None and len(prior.T_ref_cam) != self.n:
            raise EngineError(f"prior.T_ref_cam: expected {self.n} poses, got {len(prior.T_ref_cam)}")
        if prior is not None and self.version == 0:
            T_ref = invert(prior.T_ref_cam[self.reference])
            self.T_prior = [T_ref @ check_pose_matrix(T, "prior.T_ref_cam") for T in prior.T_ref_cam]
        stats: dict[str, Any] = {}
        new_values: list[tuple[int, int, FloatArray]] = []
        priors: list[tuple[str, int, int, FloatArray, float]] = []
        epochs = list(self.epochs)
        if self.version == 0:
            boot = solve_batch(batch, self.T_prior, self.opt.solve)
            T = [np.asarray(x) for x in boot.T_ref_cam]
            new_values = [(c, 0, T[c]) for c in range(self.n)]
            priors = [("gauge", self.reference, 0, np.eye(4), 1.0)]
            priors += [("prior", c, 0, self.T_prior[c], 1.0) for c in range(self.n) if c != self.reference]
            stats["bootstrap"] = {
                "seconds": boot.stats["seconds"],
                "iterations": boot.stats["iterations"],
                "unconstrained": boot.stats["unconstrained"],
            }
        else:
            T = list(self._theta)
        rng = np.random.default_rng([self.opt.seed, self.version])
        sources = self._sources(batch, rng)
        checks = self._associate(batch, sources, T)
        events: list[dict[str, Any]] = []
        suspect: list[int] = []
        if self.version > 0 and self.opt.detect:
            flagged, tests = self._flag(checks, T)
            stats["move_test"] = {self.camera_ids[c]: tests[c] for c in range(self.n) if c not in flagged}
            for c in flagged:
                T_moved = self._resolve(batch, T, c)
                if self._confirm(batch, sources, T, T_moved, c, flagged):
                    T = T_moved
                    epochs[c] += 1
                    new_values.append((c, epochs[c], T[c]))
                    priors.append(("prior", c, epochs[c], T[c], 1.0))
                    events.append(
                        {"type": "camera_moved", "camera": self.camera_ids[c], "batch": self.version}
                    )
                    self._suspect_streak[c] = 0
                else:
                    suspect.append(c)
                    self._suspect_streak[c] += 1
            if events:
                checks = self._associate(batch, sources, T)
        for c in range(self.n):
            if c not in suspect:
                self._suspect_streak[c] = 0
        if suspect:
            self._recent.append(batch)
        else:
            self._recent.clear()
        if prior is not None and self.version > 0:
            batch_priors = self._batch_priors(prior, T, epochs)
            priors += batch_priors
            stats["batch_prior"] = len(batch_priors)
        record = self._record(batch, t, checks, epochs, new_values, priors, suspect, events, stats)
        t_apply = time.perf_counter()
        self.apply(record)
        seconds = time.perf_counter() - t0
        record.stats["seconds"] = seconds
        record.stats["seconds_update"] = time.perf_counter() - t_apply  # iSAM2, summary, marginals
        self.batch_seconds[-1] = seconds
        return record

    def _batch_priors(
        self, prior: PriorEstimate, T: list[FloatArray], epochs: list[int]
    ) -> list[tuple[str, int, int, FloatArray, float]]:
        placed = [c for c in range(self.n) if prior.placed[c]]
        if len(placed) < 2:
            return []
        s, S = align_poses([prior.T_ref_cam[c] for c in placed], [T[c] for c in placed], not prior.metric)
        aligned = apply_similarity(s, S, prior.T_ref_cam)
        scale = float(np.sqrt(2.0 + self._batch_prior_count))
        return [("prior", c, epochs[c], aligned[c], scale) for c in placed if c != self.reference]

    def _check_batch(self, batch: RigBatch) -> None:
        if batch.camera_ids != self.camera_ids:
            raise EngineError(f"batch.camera_ids: expected {self.camera_ids}, got {batch.camera_ids}")
        for c, (K_b, K_e) in enumerate(zip(batch.K, self.K, strict=True)):
            if not np.allclose(K_b, K_e):
                raise EngineError(f"batch.K[{self.camera_ids[c]}]: differs from the rig's intrinsics")

    def _sources(self, batch: RigBatch, rng: np.random.Generator) -> list[SourcePoints | None]:
        out: list[SourcePoints | None] = []
        for c, stack in enumerate(batch.depths):
            if stack is None:
                out.append(None)
                continue
            s = sample_sources(
                stack.raw,
                self.K[c],
                self.opt.source_points,
                self.opt.plane_radius_px,
                self.opt.solve.noise,
                rng,
            )
            out.append(s if len(s.X) >= self.opt.min_pair_points else None)
        return out

    def _associate(
        self,
        batch: RigBatch,
        sources: list[SourcePoints | None],
        T: list[FloatArray],
        only: int | None = None,
    ) -> dict[tuple[int, int], PairCheck]:
        """Every ordered pair (i, j) at ``T`` (only those with camera ``only`` when given)."""
        out: dict[tuple[int, int], PairCheck] = {}
        o = self.opt
        for i, src in enumerate(sources):
            if src is None:
                continue
            for j, stack in enumerate(batch.depths):
                if i == j or stack is None or (only is not None and only not in (i, j)):
                    continue
                out[(i, j)] = associate_pair(
                    src,
                    invert(T[j]) @ T[i],
                    stack.raw,
                    self.K[j],
                    o.plane_radius_px,
                    o.solve.noise,
                    o.gate_m,
                    o.gate_sigmas,
                    o.inlier_sigmas,
                    o.points_per_pair * batch.n_frames,
                    o.min_pair_points,
                )
        return out

    def _pair_ratios(self, checks: dict[tuple[int, int], PairCheck]) -> dict[tuple[int, int], float]:
        """Inlier share per unordered pair (both directions pooled), where there is enough."""
        out: dict[tuple[int, int], float] = {}
        for i in range(self.n):
            for j in range(i + 1, self.n):
                a, b = checks.get((i, j)), checks.get((j, i))
                cand = (a.candidates if a else 0) + (b.candidates if b else 0)
                inl = (a.inliers if a else 0) + (b.inliers if b else 0)
                if cand >= 2 * self.opt.min_pair_points:
                    out[(i, j)] = inl / cand
        return out

    def _normal_equations(
        self, checks: dict[tuple[int, int], PairCheck], T: list[FloatArray]
    ) -> dict[tuple[int, int], NormalEquations]:
        k = self.opt.solve.noise.huber_k
        return {
            (i, j): pair_normal_equations(StepTerm(chk.points, self.K[j], T[i], T[j], True, chk.scale), k)
            for (i, j), chk in checks.items()
            if chk.points is not None
        }

    @staticmethod
    def _step_of(
        normal: dict[tuple[int, int], NormalEquations], c: int, exclude: set[int]
    ) -> tuple[float, FloatArray]:
        H = np.zeros((6, 6))
        g = np.zeros(6)
        for (i, j), (H_s, g_s, H_t, g_t) in normal.items():
            if c not in (i, j) or i in exclude or j in exclude:
                continue
            H += H_s if i == c else H_t
            g += g_s if i == c else g_t
        delta, chi2 = solve_step(H, g)
        return chi2, delta

    def move_test(
        self, checks: dict[tuple[int, int], PairCheck], T: list[FloatArray], c: int, exclude: set[int]
    ) -> tuple[float, FloatArray]:
        """What this batch alone says about camera ``c`` with the others held at ``T``: one robust
        Gauss-Newton step ``delta`` (6, [rot, trans]) over c's pairs and its chi-square
        ``delta^T H delta`` (large when the batch wants c somewhere else)."""
        mine = {p: chk for p, chk in checks.items() if c in p}
        return self._step_of(self._normal_equations(mine, T), c, exclude)

    def _threshold(self, c: int) -> float:
        """The move test's limit for camera ``c``: well above what its recent batches gave."""
        hist = self._baselines.get(c)
        usual = float(np.median(hist)) if hist else 0.0
        return max(self.opt.move_chi2, self.opt.move_factor * usual)

    def _flag(
        self, checks: dict[tuple[int, int], PairCheck], T: list[FloatArray]
    ) -> tuple[list[int], list[float]]:
        """Cameras this batch wants elsewhere, and every camera's move test. A moved camera spoils
        all its pairs, a neighbour only the one it shares with it: the worst camera (relative to
        its limit) is taken first and its pairs set aside before the rest are judged again."""
        flagged: list[int] = []
        normal = self._normal_equations(checks, T)
        while True:
            tests = [self._step_of(normal, c, set(flagged))[0] for c in range(self.n)]
            free = [c for c in range(self.n) if c not in flagged]
            worst = max(free, key=lambda c: tests[c] / self._threshold(c))
            if tests[worst] <= self._threshold(worst):
                return flagged, tests
            flagged.append(worst)

    def _resolve(self, batch: RigBatch, T: list[FloatArray], c: int) -> list[FloatArray]:
        """Re-solve camera ``c`` from the batches since it first looked moved, the others held."""
        frames = [*self._recent, batch] if self._suspect_streak[c] > 0 else [batch]
        rb = _concat_batches(frames)
        opt = replace(self.opt.solve, schedule="coarse")
        if c != self.reference:
            scale = [self.opt.held_prior_scale] * self.n
            scale[c] = 1.0
            res = solve_batch(rb, T, opt, T_prior=T, prior_scale=scale)
            T_new = list(T)
            T_new[c] = T[self.reference] @ res.T_ref_cam[c]
            return T_new
        # the reference moved: the others kept their poses, so the new reference pose follows
        # from where they now sit relative to it
        res = solve_batch(rb, T, opt)
        others = [d for d in range(self.n) if d != c]
        T_new = list(T)
        # their chordal mean: the rigid alignment of identities onto those estimates
        estimates = [T[d] @ invert(res.T_ref_cam[d]) for d in others]
        _scale, T_new[c] = align_poses([np.eye(4)] * len(others), estimates, with_scale=False)
        return T_new

    def _confirm(
        self,
        batch: RigBatch,
        sources: list[SourcePoints | None],
        T_old: list[FloatArray],
        T_new: list[FloatArray],
        c: int,
        flagged: list[int],
    ) -> bool:
        """A move is real when the re-solve shifted the camera and the batch agrees with it there."""
        moved = (
            rotation_error_deg(T_old[c], T_new[c]) >= self.opt.moved_min_rot_deg
            or translation_error_mm(T_old[c], T_new[c]) / 1000.0 >= self.opt.moved_min_trans_m
        )
        if not moved:
            return False
        checks = self._associate(batch, sources, T_new, only=c)
        stat, _delta = self.move_test(checks, T_new, c, {f for f in flagged if f != c})
        return stat <= self._threshold(c)

    def _record(
        self,
        batch: RigBatch,
        t: float | None,
        checks: dict[tuple[int, int], PairCheck],
        epochs: list[int],
        new_values: list[tuple[int, int, FloatArray]],
        priors: list[tuple[str, int, int, FloatArray, float]],
        suspect: list[int],
        events: list[dict[str, Any]],
        stats: dict[str, Any],
    ) -> BatchRecord:
        parts = []
        scales = []
        for (i, j), chk in sorted(checks.items()):
            if chk.points is None or i in suspect or j in suspect:
                continue
            parts.append((i, j, chk.points))
            scales.append(chk.scale)
        constrained = {c for i, j, _ in parts for c in (i, j)}

        def cat(get: Any, dtype: Any, width: int | None) -> Any:
            if not parts:
                return np.zeros((0,) if width is None else (0, width), dtype=dtype)
            return np.concatenate([get(i, j, p) for i, j, p in parts]).astype(dtype)

        ratios = self._pair_ratios(checks)
        stats.update(
            {
                "pairs": {
                    _pair_name(i, j): [chk.candidates, chk.inliers] for (i, j), chk in sorted(checks.items())
                },
                "ratios": {
                    _pair_name(i, j): r
                    for (i, j), r in ratios.items()
                    if i not in suspect and j not in suspect
                },
                "points": int(sum(len(p.X) for _, _, p in parts)),
                "unconstrained": [self.camera_ids[c] for c in range(self.n) if c not in constrained],
                "suspect": [self.camera_ids[c] for c in suspect],
                "events": events,
                "median_depth_residual_m": float(
                    np.median(np.abs(np.concatenate([p.raw_m for _, _, p in parts])))
                )
                if parts
                else None,
            }
        )
        return BatchRecord(
            index=self.version,
            t=float(self.version if t is None else t),
            epochs=epochs,
            kernel_scale=float(np.median(scales)) if scales else 1.0,
            new_values=new_values,
            priors=priors,
            source=cat(lambda i, j, p: np.full(len(p.X), i), np.int16, None),
            target=cat(lambda i, j, p: np.full(len(p.X), j), np.int16, None),
            X=cat(lambda i, j, p: p.X, np.float32, 3),
            uv0=cat(lambda i, j, p: p.uv0, np.float32, 2),
            z0=cat(lambda i, j, p: p.z0, np.float32, None),
            grad=cat(lambda i, j, p: p.grad, np.float32, 2),
            inv_sigma=cat(lambda i, j, p: p.inv_sigma, np.float32, None),
            stats=stats,
        )

    # ----- shared by live and replay ---------------------------------------------------------

    def factors_of(self, rec: BatchRecord) -> gtsam.NonlinearFactorGraph:
        """The batch's plane factors: one per target camera, bound to the record's epochs."""
        g = gtsam.NonlinearFactorGraph()
        k = self.opt.solve.noise.huber_k * rec.kernel_scale
        for j in np.unique(rec.target):
            sel = rec.target == j
            src_cams = np.unique(rec.source[sel])
            m = PlaneMeasurement(
                X=rec.X[sel].astype(np.float64),
                source=np.searchsorted(src_cams, rec.source[sel]).astype(np.int64),
                uv0=rec.uv0[sel].astype(np.float64),
                z0=rec.z0[sel].astype(np.float64),
                grad=rec.grad[sel].astype(np.float64),
                inv_sigma=rec.inv_sigma[sel].astype(np.float64),
                K_j=self.K[int(j)],
            )
            keys = [camera_key(int(i), rec.epochs[int(i)]) for i in src_cams]
            g.add(
                plane_factor(
                    camera_key(int(j), rec.epochs[int(j)]), keys, m, robust_unit(int(sel.sum()), "huber", k)
                )
            )
        return g

    def priors_of(self, rec: BatchRecord) -> gtsam.NonlinearFactorGraph:
        """The record's prior factors (the gauge, and a weak prior on each new variable)."""
        noise = self.opt.solve.noise
        g = gtsam.NonlinearFactorGraph()
        for kind, c, e, T, scale in rec.priors:
            key = camera_key(c, e)
            g.add(
                gauge_prior_factor(key, noise)
                if kind == "gauge"
                else pose_prior_factor(key, pose_from_matrix(T), noise, scale)
            )
        return g

    def apply(self, rec: BatchRecord) -> None:
        """Fold one record into iSAM2 (live, or replaying stored records in order)."""
        if rec.index != self.version:
            raise EngineError(f"record.index: expected {self.version}, got {rec.index}")
        if len(rec.epochs) != self.n:
            raise EngineError(f"record.epochs: expected {self.n} entries, got {len(rec.epochs)}")
        t0 = time.perf_counter()
        new = self.priors_of(rec)
        batch_graph = self.factors_of(rec)
        values = gtsam.Values()
        for c, e, T in rec.new_values:
            values.insert(camera_key(c, e), pose_from_matrix(T))
        remove: list[int] = []
        summary: gtsam.LinearContainerFactor | None = None
        if self.opt.summarize and len(self._window) >= self.opt.window:
            summary, remove = self._summarize()
        n_new = new.size()
        for f in range(batch_graph.size()):
            new.add(batch_graph.at(f))
        if summary is not None:
            new.add(summary)
        result = self.isam.update(new, values, remove)
        indices = list(result.getNewFactorsIndices())
        self._window.append((batch_graph, indices[n_new : n_new + batch_graph.size()]))
        if summary is not None:
            self._summary, self._summary_index = summary, indices[-1]
        for _ in range(self.opt.isam_iterations - 1):
            self.isam.update()
        self.epochs = list(rec.epochs)
        self.version += 1
        for cid, stat in rec.stats.get("move_test", {}).items():
            c = self.camera_ids.index(cid)
            self._baselines.setdefault(c, deque(maxlen=self.opt.baseline_batches)).append(float(stat))
        self.events.extend(rec.stats.get("events", []))
        if rec.stats.get("batch_prior"):
            self._batch_prior_count += 1
        self._publish()
        self.batch_seconds.append(float(rec.stats.get("seconds", time.perf_counter() - t0)))

    def _summarize(self) -> tuple[gtsam.LinearContainerFactor, list[int]]:
        """Merge the oldest windowed batch into the running summary at the current estimate."""
        graph, idx = self._window.popleft()
        theta = self.isam.calculateEstimate()
        lin = graph.linearize(theta)
        remove = list(idx)
        if self._summary is not None:
            lin.push_back(self._summary.linearize(theta))
            assert self._summary_index is not None
            remove.append(self._summary_index)
        hessian = gtsam.HessianFactor(lin)
        point = gtsam.Values()
        for key in list(hessian.keys()):
            point.insert(key, theta.atPose3(key))
        return gtsam.LinearContainerFactor(hessian, point), remove

    def _publish(self) -> None:
        theta = self.isam.calculateEstimate()
        T = [matrix_from_pose(theta.atPose3(camera_key(c, self.epochs[c]))) for c in range(self.n)]
        self._theta = T
        T_ref = invert(T[self.reference])
        covs = []
        for c in range(self.n):
            try:
                covs.append(np.asarray(self.isam.marginalCovariance(camera_key(c, self.epochs[c]))))
            except RuntimeError:
                covs.append(np.full((6, 6), np.nan))
        self.estimate = Estimate(
            version=self.version, T_ref_cam=[T_ref @ Tc for Tc in T], cov=covs, epochs=list(self.epochs)
        )

    @property
    def factor_count(self) -> int:
        return int(self.isam.getFactorsUnsafe().nrFactors())

    @classmethod
    def replay(
        cls,
        camera_ids: list[str],
        K: list[FloatArray],
        reference: int,
        T_prior: list[FloatArray],
        records: Iterable[BatchRecord],
        options: EngineOptions | None = None,
    ) -> Engine:
        """Rebuild an engine from its stored records (in order)."""
        eng = cls(camera_ids, K, reference, T_prior, options)
        for rec in records:
            eng.apply(rec)
        return eng


def _concat_batches(batches: list[RigBatch]) -> RigBatch:
    """Frames of several batches as one (for a re-solve over the batches since a move)."""
    if len(batches) == 1:
        return batches[0]
    first = batches[0]
    n = len(first.camera_ids)
    depths: list[DepthStack | None] = []
    images: list[list[NDArray[np.uint8]] | None] = []
    for c in range(n):
        ds = [b.depths[c] for b in batches]
        depths.append(
            None
            if any(d is None for d in ds)
            else DepthStack(raw=np.concatenate([d.raw for d in ds if d is not None]))
        )
        ims = [b.images[c] for b in batches]
        images.append(None if any(i is None for i in ims) else [im for i in ims if i is not None for im in i])
    return RigBatch(
        camera_ids=first.camera_ids,
        K=first.K,
        reference=first.reference,
        depths=depths,
        images=images,
        n_frames=sum(b.n_frames for b in batches),
    )
