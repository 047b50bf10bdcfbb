"""The incremental engine: a rig's calibration kept current with iSAM2 as batches arrive.

One batch is one synchronized capture (one or more frames per camera). For each batch the engine

1. samples and associates the batch at the current estimate with the batch solve's measurement
   model (:mod:`gmac_graph.measure.association`: local depth planes and linearized band-passed images,
   frozen at association), so a batch's measurements are a few numbers per point: a
   :class:`BatchRecord`, which serializes to a compact file and replays into an identical engine;
2. tests the batch against the estimate before folding it in: per camera, one robust Gauss-Newton
   step over its pairs with the others held (:meth:`Engine.move_test`) says where this batch alone
   wants it, and the step's chi-square (against the batch's and the estimate's uncertainty) how
   strongly; per pair, an inlier share or covisibility fallen below half its usual says that the
   association collapsed (a camera knocked so far that few of its points still land). A camera
   far above its usual test, or most of whose pairs collapsed, is *flagged*; the flagged cameras
   are re-solved together with the core's batch solve, the others held (the last level from a
   near start; a keypoint pre-alignment, and failing that the features prior's placement, from a
   far one). A camera the re-solve shifts beyond a size floor and beyond the uncertainty, with the
   batch agreeing there, is *moved*: it gets a new variable (an epoch; the old one keeps its
   history apart) and a ``camera_moved`` event. Otherwise its pairs are left out of this batch
   and it is listed as ``suspect``; after ``max_suspect_batches`` batches in a row it is decided
   from all of them together: moved, or *cleared* (what those batches gave becomes its usual), so
   that no camera is re-solved for ever. Objects that move through the view are seen
   consistently by synchronized cameras and pull no camera away;
3. updates iSAM2 and summarizes old batches: the batch that leaves the window of recent
   (nonlinear) batches is linearized at the current estimate and merged with the running summary
   into one ``LinearContainerFactor(HessianFactor)``. Before each merge the summary forgets a
   random walk's worth of information per camera (``random_walk_*``): it is bounded, a slow drift
   is followed, and the marginals level off where the data stop adding. The graph holds a
   bounded number of factors whatever the history (batch priors are summarized too), and an
   update's cost stays flat (docs/method.md);
4. publishes the estimate with a version number and per-camera covariances from the batch
   solve's model (:func:`gmac_graph.solve.uncertainty.combine`, the same function):
   the cluster-robust sandwich (or the leave-one-camera-out jackknife, where larger) of the rows of
   the recent batches (:attr:`EngineOptions.covariance_batches`) at the current estimate, scaled,
   plus the pairs' systematic errors with each pair's misregistration measured by the verdict on
   this batch. The iSAM2 marginals treat every batch as new evidence and shrink with their count,
   while the rig's systematic error (the same sensor pattern, the same scene) repeats in every
   batch; the model's tiles are the same pixels in every batch, so an error that repeats counts
   once (tests/test_uncertainty.py and tests/test_engine_moves.py check the NEES both ways). The
   marginals stay what the move test weighs a batch's step against.

The first batch bootstraps: the core's coarse-to-fine batch solve (:func:`solve_batch`) takes the
prior into the basin, then its measurements are associated at that solution.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.alignment import align_poses, apply_similarity
from gmac_graph.factors.depth_gain import gain_key, gain_prior_factor, is_gain_key
from gmac_graph.factors.prior import gauge_prior_factor, pose_prior_factor
from gmac_graph.geometry import (
    check_intrinsics,
    check_pose_matrix,
    invert,
    matrix_from_pose,
    pose_from_matrix,
    relative,
    rotation_error_deg,
    translation_error_mm,
)
from gmac_graph.measure.association import (
    Association,
    Measured,
    Rows,
    associate,
    corrected_rows,
    prepare,
    row_factors,
    rows_of,
)
from gmac_graph.measure.planes import NormalEquations, PairCheck, StepTerm, pair_normal_equations, solve_step
from gmac_graph.options import KEYPOINT_ALIGN, AssociationOptions, SolveOptions
from gmac_graph.rig import PriorEstimate, RigBatch, concat_batches, sigmas_from_cov
from gmac_graph.solve import status as camera_verdict
from gmac_graph.solve.batch import TILES, pattern_weak, solve_batch
from gmac_graph.solve.records import BatchRecord, EngineError, camera_key
from gmac_graph.solve.status import (
    PairEvidence,
    camera_evidence,
    covariance_status,
    pair_evidence,
    published_status,
)
from gmac_graph.solve.summary import forget
from gmac_graph.solve.threads import tune_process
from gmac_graph.solve.uncertainty import (
    Linearized,
    Term,
    combine,
    linearize_terms,
    pair_shifts,
    parts_stats,
    row_terms,
)

FloatArray = NDArray[np.float64]

CHI2_MEDIAN_6DOF = 5.348  # the median of a chi-square with 6 degrees of freedom


@dataclass(frozen=True)
class EngineOptions:
    """The stream engine's sampling, iSAM2, summarization and change-detection settings."""

    solve: SolveOptions = field(default_factory=SolveOptions)  # the bootstrap and re-solves
    # per batch: the batch solve's association, lighter (the stream sums batches, a batch need
    # not pin a rig alone): fewer source points, fewer points and targets per camera
    stream_source_points: int = 400
    stream_points_per_pair: int = 150
    stream_pairs_per_camera: int = 3
    window: int = 2  # batches kept as nonlinear factors; older ones are summarized
    summarize: bool = True  # False: every batch stays nonlinear (a baseline for benchmarks)
    relinearize_threshold: float = 1e-3
    isam_iterations: int = 2  # iSAM2 updates per batch (the first adds the factors)
    detect: bool = True
    move_chi2: float = 40.0  # flag a camera whose move test (chi-square, 6 dof) exceeds this ...
    move_factor: float = 8.0  # ... and this many times its median over recent batches
    # a re-solve that shifts a flagged camera by less than both of these is no move (noise)
    moved_min_rot_deg: float = 0.05
    moved_min_trans_m: float = 0.0015
    # ... nor one whose shift is within the uncertainty of the estimate and of the re-solve
    # (chi-square of the 6-dof shift against the sum of both covariances)
    moved_chi2: float = 12.6  # (the 95 % point of chi-square with 6 dof)
    # within this many batches of the bootstrap (its epoch), a flagged camera whose re-solve lies
    # within the published uncertainty (the shift's chi-square against the published covariance
    # under moved_chi2) is the one-frame bootstrap refined by the new data, not a move
    refine_batches: int = 4
    # a flagged camera whose move-test step is below both is re-solved with the last level only
    fine_resolve_rot_deg: float = 1.0
    fine_resolve_trans_m: float = 0.03
    baseline_batches: int = 10  # a camera's usual move test: the median over this many batches
    held_prior_scale: float = 0.01  # prior sigma scale of the cameras held during a re-solve
    # a camera suspect this many batches in a row is decided from all of them: a new epoch, or
    # cleared (its usual move test and pair shares reset to what those batches gave)
    max_suspect_batches: int = 3
    # a pair's association has collapsed when its inlier share falls below this fraction of its
    # usual (median) share, where that was at least collapse_min_usual: evidence for a move that
    # the move test cannot see (a camera knocked so far that few of its points still associate)
    collapse_share: float = 0.5
    # a re-solved pose is agreed with where its pairs' inlier shares are back to this fraction of
    # their usual (on average), beside its move test there
    agree_share: float = 0.8
    collapse_min_usual: float = 0.3
    # between batches each camera may drift by this much (1 sigma of a random walk, per batch):
    # the summary's information is down-weighted accordingly at each merge, so it forgets, a
    # slow drift is followed, and the marginals stop shrinking where the data stop adding
    random_walk_rot_deg: float = 0.01
    random_walk_trans_m: float = 0.0005
    # the batch's a-posteriori variance factor (the squared robust spread of its whitened depth
    # residuals, >= 1) scales its information
    variance_factor: bool = True
    # the published covariance: the batch solve's model (gmac_graph.solve.uncertainty) on the rows
    # of the last this many batches pooled (the same tiles in every batch: an error that repeats
    # from batch to batch counts once, one that does not averages down), at the current estimate
    covariance_batches: int = 4
    # ... recomputed every this many batches from the covariance_batches batches up to it (the
    # only ones linearized: each when folded in), on each of an epoch's first covariance_batches
    # batches and on every batch that moved a camera or changed the cameras with rows; in
    # between a camera keeps its last covariance (docs/method.md)
    covariance_every: int = 12
    # each pair's image evidence (the verdict's, and the covariance's misregistration) is measured
    # again at least every this many batches: a batch measures its share of the pairs whose
    # evidence is the oldest, and at once every pair new to the association, with a camera flagged
    # in this batch or on a new epoch, or whose relative pose moved by more than evidence_rot_deg /
    # evidence_trans_m since its evidence; the others keep their last (docs/method.md)
    evidence_every: int = 3
    evidence_rot_deg: float = 0.02
    evidence_trans_m: float = 0.0005
    seed: int = 0


@dataclass(frozen=True)
class Estimate:
    """The published calibration: ``T_ref_cam`` per camera (the reference at the identity), 6x6
    marginal covariances ([rot, trans]), each camera's epoch and, with depth gains on, each
    camera's ``[gain, offset_m]`` with its 2x2 marginal covariance."""

    version: int
    T_ref_cam: list[FloatArray]
    cov: list[FloatArray]
    epochs: list[int]
    depth_gain: list[FloatArray] = field(default_factory=list)
    depth_gain_cov: list[FloatArray] = field(default_factory=list)

    def sigmas(self, c: int) -> tuple[float, float]:
        return sigmas_from_cov(self.cov[c])


GainOf = Callable[[int], int | None] | None  # camera -> its depth-gain key (None: no gains)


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
        relocalise: Callable[[RigBatch], PriorEstimate] | None = None,
    ) -> None:
        """``relocalise`` places a batch's cameras from nothing (the features prior, for a
        camera knocked beyond what a re-solve from its last pose reaches); None: no such start."""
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
        self.relocalise = relocalise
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
        self._depth: dict[int, float] = {}  # each camera's median scene depth (latest batch)
        self._marginals: list[FloatArray] = []  # iSAM2's marginals (what the move test weighs against)
        # the published covariance (uncertainty.combine): the recent records whose rows it pools,
        # the prior factors that stay in the graph (per variable key), each camera's image size
        # (px, the longer side: the tiles), the covariances as last computed and on which epochs
        self._cov_records: deque[BatchRecord] = deque(maxlen=max(1, self.opt.covariance_batches))
        self._kept_priors: dict[int, Any] = {}
        self._image_px: dict[int, float] = {}
        self._cov_parts: dict[int, Linearized] = {}  # per pooled record (index) its rows linearized
        self._covs: list[FloatArray] = []
        self._cov_epochs: list[int] = []
        self._cov_cameras: frozenset[int] = frozenset()
        self._cov_batch = -1  # the batch the covariances were last computed at
        self._run_epochs: list[int] = []  # the epochs of the latest records, and how many in a row
        self._run = 0
        self.cov_stats: dict[str, Any] = {}
        # the pairs' image evidence as last measured: per ordered pair, and per unordered pair the
        # batch it was measured at, its cameras' epochs and their relative pose then
        self._evidence: dict[tuple[int, int], PairEvidence] = {}
        self._evidence_at: dict[tuple[int, int], tuple[int, tuple[int, int], FloatArray]] = {}
        self._steps: dict[int, FloatArray] = {}  # a flagged camera's move-test step
        self._schedule = ""  # the last re-solve's schedule (for its stats)
        self._shares: dict[tuple[int, int], deque[float]] = {}  # usual inlier share per pair
        self._overlaps: dict[tuple[int, int], deque[float]] = {}  # ... and covisibility
        self._batch_prior_count = 0
        self._theta: list[FloatArray] = list(self.T_prior)
        self._gains: list[FloatArray] = []  # each camera's [gain, offset] at the last publish
        self.estimate: Estimate | None = None
        self._linked: set[tuple[int, int]] = set()  # camera pairs that any batch's data linked
        # per camera its status on the published estimate (gmac_graph.solve.status)
        self.camera_status: dict[str, dict[str, Any]] = {}
        # the cameras that the bootstrap's pattern check found weak (batch.pattern_weak)
        self._pattern_weak: dict[str, dict[str, str]] = {}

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
        tune_process()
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
            relocalise = self.relocalise
            alternatives = None if relocalise is None else (lambda: [relocalise(batch).T_ref_cam])
            # the bootstrap's poses and gains start the stream; its pattern check (the batch
            # solve's) is the stream's too: a camera it moves beyond the bounds stays weak
            boot = solve_batch(batch, self.T_prior, self.opt.solve, alternatives=alternatives)
            if boot.stats.get("pattern_check") is not None:
                found = boot.stats["pattern_check"]
                stats["pattern_check"] = {k: found[k] for k in ("depth_pattern_max", "moved")}
            T = [np.asarray(x) for x in boot.T_ref_cam]
            new_values = [(c, 0, T[c]) for c in range(self.n)]
            priors = [("gauge", self.reference, 0, np.eye(4), 1.0)]
            priors += [("prior", c, 0, self.T_prior[c], 1.0) for c in range(self.n) if c != self.reference]
            if self.opt.solve.depth_gain:
                # the bootstrap's gains start the stream's: [gain, offset, estimated] (a gain the
                # bootstrap held, or a camera without depth, stays held at 1)
                stats["depth_gain_start"] = [
                    [1.0, 0.0, 0.0] if gc is None else [float(gc[0]), float(gc[1]), float(cv is not None)]
                    for gc, cv in zip(boot.depth_gain, boot.depth_gain_cov, strict=True)
                ] or [[1.0, 0.0, 0.0]] * self.n
            stats["bootstrap"] = {
                "seconds": boot.stats["seconds"],
                "iterations": boot.stats["iterations"],
                "unconstrained": boot.stats["unconstrained"],
            }
        else:
            T = list(self._theta)
        rng = np.random.default_rng([self.opt.seed, self.version])
        measured = prepare(batch, self._assoc_opt, self.opt.solve.noise, rng)
        stats["median_depth_m"] = {
            self.camera_ids[c]: float(np.median(src.X[:, 2]))
            for c, src in enumerate(measured.sources)
            if src is not None and len(src.X)
        }
        assoc = self._associate(batch, measured, T)
        checks = assoc.depth
        self._blind = {c for c, src in enumerate(measured.sources) if src is None}
        events: list[dict[str, Any]] = []
        suspect: list[int] = []
        cleared: list[int] = []
        if self.version > 0 and self.opt.detect:
            flagged, tests, collapsed = self._flag(checks, T, assoc.overlap)
            stats["move_test"] = {self.camera_ids[c]: tests[c] for c in range(self.n) if c not in flagged}
            if flagged:
                stats["flagged"] = {
                    self.camera_ids[c]: {"test": tests[c], "collapsed": c in collapsed} for c in flagged
                }
                T, assoc, decided = self._decide(batch, measured, T, assoc, flagged, collapsed, stats)
                checks = assoc.depth
                for c, verdict in decided.items():
                    if verdict == "moved":
                        epochs[c] += 1
                        new_values.append((c, epochs[c], T[c]))
                        priors.append(("prior", c, epochs[c], T[c], 1.0))
                        events.append(
                            {
                                "type": "camera_moved",
                                "camera": self.camera_ids[c],
                                "batch": self.version,
                                "after_batches": self._suspect_streak[c] + 1,
                                "collapsed": c in collapsed,
                            }
                        )
                    elif verdict == "suspect":
                        suspect.append(c)
                    elif verdict == "cleared":
                        cleared.append(c)
        if cleared:
            stats["cleared"] = [self.camera_ids[c] for c in cleared]
        if suspect:
            self._recent.append(batch)
        else:
            self._recent.clear()
        if prior is not None and self.version > 0:
            batch_priors = self._batch_priors(prior, T, epochs)
            priors += batch_priors
            stats["batch_prior"] = len(batch_priors)
        stats["image_px"] = {
            self.camera_ids[c]: float(max(d.raw.shape[1:]))
            for c, d in enumerate(batch.depths)
            if d is not None
        }
        record = self._record(batch, t, assoc, epochs, new_values, priors, suspect, events, stats)
        t_apply = time.perf_counter()
        evidence: dict[tuple[int, int], PairEvidence] = {}
        seconds_evidence = 0.0
        urgent = {self.camera_ids.index(cid) for cid in stats.get("flagged", {})}

        def shifts(T_ref_cam: list[FloatArray]) -> dict[str, float]:
            """The pairs' images at the updated estimate (the verdict's evidence): each unordered
            pair's sub-pixel misregistration, for the covariance's systematic error."""
            nonlocal seconds_evidence
            t_e = time.perf_counter()
            evidence.update(self._pair_evidence(batch, assoc, measured, T_ref_cam, urgent, record.stats))
            seconds_evidence = time.perf_counter() - t_e
            return {_pair_name(i, j): v for (i, j), v in pair_shifts(evidence).items()}

        self.apply(record, shifts if self.opt.solve.verdict else None)
        if self.opt.solve.verdict:
            t_v = time.perf_counter()
            self.camera_status = record.stats["camera_status"] = self._verdict(evidence)
            record.stats["seconds_verdict"] = seconds_evidence + time.perf_counter() - t_v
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

    @property
    def _assoc_opt(self) -> AssociationOptions:
        return replace(
            self.opt.solve.effective_association,
            source_points=self.opt.stream_source_points,
            points_per_pair=self.opt.stream_points_per_pair,
            max_pairs_per_camera=self.opt.stream_pairs_per_camera,
        )

    def _associate(
        self, batch: RigBatch, measured: Measured, T: list[FloatArray], only: int | None = None
    ) -> Association:
        """The batch's association at ``T`` (only the pairs with camera ``only`` when given)."""
        return associate(batch, measured, T, self._assoc_opt, self.opt.solve.noise, photo="fine", only=only)

    def _pair_ratios(self, checks: dict[tuple[int, int], PairCheck]) -> dict[tuple[int, int], float]:
        """Inlier share per unordered pair (both directions pooled), where there is enough."""
        out: dict[tuple[int, int], float] = {}
        for i in range(self.n):
            for j in range(i + 1, self.n):
                a, b = checks.get((i, j)), checks.get((j, i))
                cand = (a.candidates if a else 0) + (b.candidates if b else 0)
                inl = (a.inliers if a else 0) + (b.inliers if b else 0)
                if cand >= 2 * self.opt.solve.association.min_pair_points:
                    out[(i, j)] = inl / cand
        return out

    def _pair_overlaps(self, overlap: dict[tuple[int, int], float]) -> dict[tuple[int, int], float]:
        """Covisibility per unordered pair (the mean of both directions)."""
        return {
            (i, j): 0.5 * (overlap.get((i, j), 0.0) + overlap.get((j, i), 0.0))
            for i in range(self.n)
            for j in range(i + 1, self.n)
        }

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
    def _information_of(
        normal: dict[tuple[int, int], NormalEquations], c: int, exclude: set[int]
    ) -> FloatArray:
        """Camera ``c``'s information (6x6) over its pairs, those with a camera in ``exclude`` aside."""
        H = np.zeros((6, 6))
        for (i, j), (H_s, _g_s, H_t, _g_t) in normal.items():
            if c in (i, j) and i not in exclude and j not in exclude:
                H += H_s if i == c else H_t
        return H

    def _step_of(
        self, normal: dict[tuple[int, int], NormalEquations], c: int, exclude: set[int]
    ) -> tuple[float, FloatArray]:
        """Camera ``c``'s step over its pairs (those with a camera in ``exclude`` set aside) and its
        chi-square against the batch's and the estimate's uncertainty together, ``delta^T
        (H^-1 + Sigma_c)^-1 delta``: a camera whose estimate is still loose (a fresh epoch) is not
        flagged for what its next batch adds."""
        H = np.zeros((6, 6))
        g = np.zeros(6)
        for (i, j), (H_s, g_s, H_t, g_t) in normal.items():
            if c not in (i, j) or i in exclude or j in exclude:
                continue
            H += H_s if i == c else H_t
            g += g_s if i == c else g_t
        delta, chi2 = solve_step(H, g)
        sigma = self._marginals[c] if c < len(self._marginals) else None
        if chi2 > 0 and sigma is not None and np.all(np.isfinite(sigma)):
            chi2 = float(delta @ H @ np.linalg.solve(np.eye(6) + sigma @ H, delta))
        return chi2, delta

    def move_test(
        self, checks: dict[tuple[int, int], PairCheck], T: list[FloatArray], c: int, exclude: set[int]
    ) -> tuple[float, FloatArray]:
        """What this batch alone says about camera ``c`` with the others held at ``T``: one robust
        Gauss-Newton step ``delta`` (6, [rot, trans]) over c's pairs and its chi-square
        ``delta^T H delta`` (large when the batch wants c somewhere else)."""
        mine = {p: chk for p, chk in checks.items() if c in p}
        return self._step_of(self._normal_equations(mine, T), c, exclude)

    def _usual(self, c: int) -> float:
        """Camera ``c``'s usual move test: the median over its recent batches, or while it has
        fewer than three, the median over this batch's cameras (correlated depth error makes
        every camera's test larger than its chi-square: a rig-wide level is no move)."""
        hist = self._baselines.get(c)
        if hist and len(hist) >= 3:
            return float(np.median(hist))
        return self._batch_usual

    def _threshold(self, c: int) -> float:
        """The move test's limit for camera ``c``: well above what it usually gives."""
        return max(self.opt.move_chi2, self.opt.move_factor * self._usual(c))

    def _overconfidence(self, c: int) -> float:
        """How many times the batch's information overstates what its batches scatter by: the
        usual move test over the median of a 6-dof chi-square (at least 1)."""
        return max(1.0, self._usual(c) / CHI2_MEDIAN_6DOF)

    def _pair_usual(self, p: tuple[int, int]) -> tuple[float, float] | None:
        """A pair's usual inlier share and overlap (medians over recent batches), where it has one."""
        shares, overlaps = self._shares.get(p), self._overlaps.get(p)
        if not shares or len(shares) < 2 or not overlaps:
            return None
        usual = float(np.median(shares))
        if usual < self.opt.collapse_min_usual:
            return None
        return usual, float(np.median(overlaps))

    def _collapsed(
        self,
        checks: dict[tuple[int, int], PairCheck],
        overlap: dict[tuple[int, int], float],
        blind: set[int] | frozenset[int] = frozenset(),
    ) -> tuple[set[tuple[int, int]], set[tuple[int, int]]]:
        """Pairs with a usual share (judged), and those whose association collapsed in this batch:
        their inlier share (0 where the pair was not associated at all) or their overlap fell below
        ``collapse_share`` of the usual. Pairs with a camera in ``blind`` (no depth in this batch:
        no evidence either way) are not judged."""
        ratios = self._pair_ratios(checks)
        overlaps = self._pair_overlaps(overlap)
        judged: set[tuple[int, int]] = set()
        out: set[tuple[int, int]] = set()
        f = self.opt.collapse_share
        for p in list(self._shares):
            usual = self._pair_usual(p)
            if usual is None or p[0] in blind or p[1] in blind:
                continue
            judged.add(p)
            share, ov = ratios.get(p), overlaps.get(p, 0.0)
            if (share is None and ov < f * usual[1]) or (share is not None and share < f * usual[0]):
                out.add(p)
        return judged, out

    def _flag(
        self,
        checks: dict[tuple[int, int], PairCheck],
        T: list[FloatArray],
        overlap: dict[tuple[int, int], float],
    ) -> tuple[list[int], list[float], set[int]]:
        """Cameras this batch wants elsewhere, every camera's move test, and the cameras flagged by
        collapsed associations. A moved camera spoils all its pairs, a neighbour only the one it
        shares with it: the worst camera is taken first (a camera most of whose pairs collapsed,
        else the largest move test relative to its limit) and its pairs are set aside before the
        rest are judged again."""
        flagged: list[int] = []
        by_collapse: set[int] = set()
        normal = self._normal_equations(checks, T)
        judged, collapsed = self._collapsed(checks, overlap, self._blind)
        first = [self._step_of(normal, c, set())[0] for c in range(self.n)]
        self._batch_usual = float(np.median(first)) if first else 0.0
        while True:
            out = set(flagged)
            tests = [self._step_of(normal, c, out)[0] for c in range(self.n)]
            free = [c for c in range(self.n) if c not in flagged]
            if len(free) <= 1:
                break
            share: dict[int, tuple[float, int]] = {}
            for c in free:
                mine = [p for p in judged if c in p and not (set(p) & out)]
                bad = [p for p in mine if p in collapsed]
                if bad and len(bad) >= 0.5 * len(mine):
                    share[c] = (len(bad) / len(mine), len(bad))
            if share:
                worst = max(share, key=lambda c: (share[c], tests[c] / self._threshold(c)))
                flagged.append(worst)
                by_collapse.add(worst)
                continue
            worst = max(free, key=lambda c: tests[c] / self._threshold(c))
            if tests[worst] <= self._threshold(worst):
                break
            flagged.append(worst)
        # a flagged camera's own test: its pairs with the other flagged cameras set aside
        for c in flagged:
            tests[c], self._steps[c] = self._step_of(normal, c, {f for f in flagged if f != c})
        return flagged, tests, by_collapse

    def _decide(
        self,
        batch: RigBatch,
        measured: Measured,
        T: list[FloatArray],
        assoc: Association,
        flagged: list[int],
        collapsed: set[int],
        stats: dict[str, Any],
    ) -> tuple[list[FloatArray], Association, dict[int, str]]:
        """Re-solve the flagged cameras together (the others held), from the batches since the
        first of them looked moved, and judge each: ``"moved"`` where the re-solve shifted it by
        more than the size floor and more than the estimate's and the re-solve's uncertainty, and
        this batch agrees with it there; otherwise ``"suspect"``, or, once it has been suspect for
        ``max_suspect_batches`` batches, a forced verdict from all of them: ``"moved"`` where
        shifted beyond the floor and agreed with, else ``"cleared"``. Returns the poses (moved
        cameras at their new pose), the association at those poses and the verdicts."""
        streak = max(self._suspect_streak[c] for c in flagged)
        frames = [*self._recent, batch] if streak > 0 else [batch]
        rb = concat_batches(frames)
        rough = self._rough(batch, measured, T, flagged)

        def score(js: dict[int, dict[str, Any]]) -> tuple[int, float]:
            return sum(j["agrees"] for j in js.values()), float(np.mean([j["share"] for j in js.values()]))

        # from the cheapest re-solve to the costliest, until the batch agrees: the last level from
        # where the cameras were (a near start), a keypoint pre-alignment first (a far start), the
        # features prior's placement of the flagged cameras (the keypoints matched too little)
        T_res = self._resolve(rb, T, flagged, collapsed, rough)
        schedule = self._schedule
        new_assoc, judged = self._judge(batch, measured, T, T_res, flagged)
        tries = [False] if self._schedule == "fine" else []
        tries.append(True)
        for use_features in tries:
            if all(j["agrees"] for j in judged.values()):
                break
            if use_features:
                start = self._features_start(batch, T, flagged)
                if start is None:
                    continue
                T_alt = self._resolve(rb, T, flagged, collapsed, True, start=start)
            else:
                T_alt = self._resolve(rb, T, flagged, collapsed, True)
            alt_assoc, alt = self._judge(batch, measured, T, T_alt, flagged)
            if score(alt) > score(judged):
                T_res, new_assoc, judged, schedule = T_alt, alt_assoc, alt, self._schedule
        if rough and "features" not in schedule:
            # depth alone can agree with a pose slid along the scene's planes (measured: an inward
            # rig's camera knocked 10 deg re-solved 3 deg off, every test passed): where the
            # features prior, whose evidence is the images', places a camera elsewhere, the
            # re-solve from there is taken when the batch agrees with it
            start = self._features_start(batch, T, flagged)
            if start is not None and any(
                rotation_error_deg(start[c], T_res[c]) > 1.0
                or translation_error_mm(start[c], T_res[c]) > 30.0
                for c in flagged
            ):
                T_alt = self._resolve(rb, T, flagged, collapsed, True, start=start)
                alt_assoc, alt = self._judge(batch, measured, T, T_alt, flagged)
                if all(j["agrees"] for j in alt.values()):
                    T_res, new_assoc, judged, schedule = T_alt, alt_assoc, alt, self._schedule
        decided: dict[int, str] = {}
        detail: dict[str, Any] = {}
        for c in flagged:
            j = judged[c]
            last = self._suspect_streak[c] + 1 >= self.opt.max_suspect_batches
            significant = j["shift_chi2"] / self._overconfidence(c) >= self.opt.moved_chi2
            refined = (
                self.epochs[c] == 0
                and self.version <= self.opt.refine_batches
                and j["published_chi2"] < self.opt.moved_chi2
            )
            if refined:
                # the bootstrap's one frame refined: its rows stay, iSAM2 takes the new data in
                decided[c] = "refined"
            elif j["big"] and j["agrees"] and (significant or last):
                decided[c] = "moved"
            elif last:
                decided[c] = "cleared"
            else:
                decided[c] = "suspect"
            detail[self.camera_ids[c]] = {
                **{k: v for k, v in j.items() if k not in ("big", "agrees")},
                "verdict": decided[c],
                "batches": len(frames),
                "schedule": schedule,
            }
        stats["resolve"] = detail
        T_out = [T_res[c] if decided.get(c) == "moved" else T[c] for c in range(self.n)]
        if all(v == "moved" for v in decided.values()):
            return T_out, new_assoc, decided
        if any(v == "moved" for v in decided.values()):
            return T_out, self._associate(batch, measured, T_out), decided
        return T_out, assoc, decided

    def _judge(
        self,
        batch: RigBatch,
        measured: Measured,
        T: list[FloatArray],
        T_res: list[FloatArray],
        flagged: list[int],
    ) -> tuple[Association, dict[int, dict[str, Any]]]:
        """How the batch agrees with the re-solved poses ``T_res``: per flagged camera its shift
        from ``T`` (size, and chi-square against this batch's information at the new pose and the
        estimate's own uncertainty, both without the systematic floor, which the same camera in
        the same scene shares), its move test there and its pairs still collapsed there."""
        new_assoc = self._associate(batch, measured, T_res)
        normal = self._normal_equations(new_assoc.depth, T_res)
        judged_pairs, collapsed_new = self._collapsed(new_assoc.depth, new_assoc.overlap, self._blind)
        ratios = self._pair_ratios(new_assoc.depth)
        held = [d for d in range(self.n) if d not in flagged]
        out: dict[int, dict[str, Any]] = {}
        for c in flagged:
            rot = rotation_error_deg(T[c], T_res[c])
            trans = translation_error_mm(T[c], T_res[c]) / 1000.0
            d = np.asarray(gtsam.Pose3.Logmap(pose_from_matrix(invert(T[c]) @ T_res[c])))
            H_c = self._information_of(normal, c, set())
            sigma = self._own_covariance(self._marginals, c, held, np.zeros((6, 6)))
            sigma = np.where(np.isfinite(sigma), sigma, 0.0)
            chi2_shift = float(d @ H_c @ np.linalg.solve(np.eye(6) + sigma @ H_c, d)) if np.any(H_c) else 0.0
            # the shift against what the estimate publishes
            published = self._own_covariance(self._covs, c, held, np.full((6, 6), np.nan))
            chi2_published = (
                float(d @ np.linalg.solve(published, d)) if np.all(np.isfinite(published)) else float("inf")
            )
            agree = self._step_of(normal, c, set())[0]
            still = [p for p in judged_pairs if c in p and p in collapsed_new]
            # the inlier shares of c's pairs back to their usual (a wrong pose slid along the
            # planes agrees locally, with fewer inliers)
            shares = [
                ratios[p] / usual[0]
                for p in judged_pairs
                if c in p and p in ratios and (usual := self._pair_usual(p)) is not None
            ]
            share = float(np.mean(shares)) if shares else 1.0
            out[c] = {
                "rot_deg": rot,
                "trans_mm": trans * 1000.0,
                "shift_chi2": chi2_shift,
                "published_chi2": chi2_published,
                "test_after": agree,
                "collapsed_after": [_pair_name(*p) for p in still],
                "big": rot >= self.opt.moved_min_rot_deg or trans >= self.opt.moved_min_trans_m,
                "share": share,
                "agrees": agree <= self._threshold(c) and not still and share >= self.opt.agree_share,
            }
        return new_assoc, out

    def _own_covariance(
        self, covs: list[FloatArray], c: int, held: list[int], missing: FloatArray
    ) -> FloatArray:
        """Camera ``c``'s 6x6 of ``covs`` (``missing`` where there is none); the reference's, which
        the gauge holds, is the mean of the ``held`` cameras'."""
        if c == self.reference and held and covs:
            return np.asarray(np.mean([covs[k] for k in held], axis=0))
        return covs[c] if c < len(covs) else missing

    def _features_start(
        self, batch: RigBatch, T: list[FloatArray], flagged: list[int]
    ) -> list[FloatArray] | None:
        """``T`` with the flagged cameras where the features prior places them relative to the
        held ones (None where it places too few or no relocaliser was given)."""
        if self.relocalise is None:
            return None
        try:
            pe = self.relocalise(batch)
        except Exception:  # a prior that fails leaves the first re-solve standing
            return None
        held = [d for d in range(self.n) if d not in flagged and pe.placed[d]]
        if not held or not all(pe.placed[c] for c in flagged):
            return None
        s, S = align_poses([pe.T_ref_cam[d] for d in held], [T[d] for d in held], not pe.metric)
        aligned = apply_similarity(s, S, pe.T_ref_cam)
        start = list(T)
        for c in flagged:
            start[c] = aligned[c]
        return start

    def _rough(self, batch: RigBatch, measured: Measured, T: list[FloatArray], flagged: list[int]) -> bool:
        """Whether the flagged cameras' depth is far from where it should be: the median depth
        residual of their pairs at a wide gate above the batch solve's ``rough_median_m``."""
        wide = associate(batch, measured, T, self._assoc_opt, self.opt.solve.noise, gate_m=0.5, photo="off")
        raw = [
            np.abs(chk.points.raw_m)
            for (i, j), chk in wide.depth.items()
            if chk.points is not None and (i in flagged or j in flagged)
        ]
        return not raw or float(np.median(np.concatenate(raw))) > self.opt.solve.rough_median_m

    def _resolve(
        self,
        rb: RigBatch,
        T: list[FloatArray],
        flagged: list[int],
        collapsed: set[int],
        rough: bool,
        start: list[FloatArray] | None = None,
    ) -> list[FloatArray]:
        """Re-solve the flagged cameras from ``rb`` with the others held (the reference, when
        flagged, from where the others now sit relative to it): every camera's pose. ``start``:
        the flagged cameras' starting poses (default ``T``), re-solved with the last level only."""
        # a small step (no collapse, the depth still close) needs only the last level
        small = start is not None or (
            not rough
            and all(
                c in self._steps
                and np.degrees(np.linalg.norm(self._steps[c][:3])) < self.opt.fine_resolve_rot_deg
                and np.linalg.norm(self._steps[c][3:]) < self.opt.fine_resolve_trans_m
                for c in flagged
            )
        )
        # the stream's lighter association, its points spread over the frames of the batches
        frames = max(1, rb.n_frames)
        a = self._assoc_opt
        a = replace(
            a,
            source_points=max(a.min_pair_points, -(-a.source_points // frames)),
            points_per_pair=max(a.min_pair_points, -(-a.points_per_pair // frames)),
        )
        fine = small and (start is not None or not collapsed)
        self._schedule = ("features+" if start is not None else "") + ("fine" if fine else "keypoints+fine")
        T0 = T if start is None else start
        if fine:
            # the last level, from where the camera was (no keypoints: they are for rough starts)
            opt = replace(self.opt.solve, association=a, schedule="fine", use_keypoints=False, verdict=False)
        else:
            # a keypoint pre-alignment (its association does not depend on the pose: a camera
            # knocked by degrees is outside the depth term's gates), then the finer levels
            stages = (KEYPOINT_ALIGN, *self.opt.solve.stages[1:])
            opt = replace(self.opt.solve, association=a, schedule="coarse", stages=stages, verdict=False)
        T_new = list(T)
        if self.reference not in flagged:
            scale = [self.opt.held_prior_scale] * self.n
            for c in flagged:
                scale[c] = 1.0
            res = solve_batch(rb, T0, opt, T_prior=T0, prior_scale=scale, moving=flagged)
            for c in flagged:
                T_new[c] = T[self.reference] @ res.T_ref_cam[c]
            return T_new
        # the reference moved: the held cameras kept their poses, so the new reference pose is
        # their chordal mean (the rigid alignment of identities onto where each puts it)
        res = solve_batch(rb, T0, opt)
        held = [d for d in range(self.n) if d not in flagged]
        estimates = [T[d] @ invert(res.T_ref_cam[d]) for d in held]
        _scale, T_new[self.reference] = align_poses([np.eye(4)] * len(held), estimates, with_scale=False)
        for c in flagged:
            if c != self.reference:
                T_new[c] = T_new[self.reference] @ res.T_ref_cam[c]
        return T_new

    def _clear(self, c: int, test: float, ratios: dict[str, float]) -> None:
        """A camera suspect for too long that did not move: what its batches gave is its usual now."""
        self._baselines[c] = deque([test] * 3, maxlen=self.opt.baseline_batches)
        for p in list(self._shares):
            if c in p:
                share = ratios.get(_pair_name(*p), 0.0)
                self._shares[p] = deque([share] * 3, maxlen=self.opt.baseline_batches)

    def _record(
        self,
        batch: RigBatch,
        t: float | None,
        assoc: Association,
        epochs: list[int],
        new_values: list[tuple[int, int, FloatArray]],
        priors: list[tuple[str, int, int, FloatArray, float]],
        suspect: list[int],
        events: list[dict[str, Any]],
        stats: dict[str, Any],
    ) -> BatchRecord:
        checks = assoc.depth
        rows = rows_of(assoc, "depth", exclude=set(suspect))
        photo = rows_of(assoc, "photo", exclude=set(suspect))
        scales = [
            chk.scale
            for (i, j), chk in checks.items()
            if chk.points is not None and i not in suspect and j not in suspect
        ]
        constrained = {int(c) for c in np.concatenate([rows.source, rows.target])}
        ratios = self._pair_ratios(checks)
        raw = [
            chk.points.raw_m
            for (i, j), chk in checks.items()
            if chk.points is not None and i not in suspect and j not in suspect
        ]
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
                "overlap": {_pair_name(i, j): v for (i, j), v in self._pair_overlaps(assoc.overlap).items()},
                "points": len(rows),
                "photo_points": len(photo),
                "unconstrained": [self.camera_ids[c] for c in range(self.n) if c not in constrained],
                "suspect": [self.camera_ids[c] for c in suspect],
                "events": events,
                "median_depth_residual_m": float(np.median(np.abs(np.concatenate(raw)))) if raw else None,
            }
        )
        f32 = np.float32
        return BatchRecord(
            index=self.version,
            t=float(self.version if t is None else t),
            epochs=epochs,
            kernel_scale=float(np.median(scales)) if scales else 1.0,
            new_values=new_values,
            priors=priors,
            source=rows.source.astype(np.int16),
            target=rows.target.astype(np.int16),
            X=np.asarray(rows.X, dtype=f32).reshape(-1, 3),
            uv0=np.asarray(rows.uv0, dtype=f32).reshape(-1, 2),
            z0=np.asarray(rows.level, dtype=f32),
            grad=np.asarray(rows.grad, dtype=f32).reshape(-1, 2),
            inv_sigma=np.asarray(rows.inv_sigma, dtype=f32),
            stats=stats,
            photo=Rows(
                "photo",
                photo.source,
                photo.target,
                np.asarray(photo.X, dtype=f32).reshape(-1, 3),
                np.asarray(photo.uv0, dtype=f32).reshape(-1, 2),
                np.asarray(photo.level, dtype=f32),
                np.asarray(photo.grad, dtype=f32).reshape(-1, 2),
                np.asarray(photo.inv_sigma, dtype=f32),
            ),
        )

    # ----- shared by live and replay ---------------------------------------------------------

    def _row_sets(self, rec: BatchRecord) -> list[tuple[Rows, float, float, GainOf]]:
        """The record's rows as its factors weigh them: ``(rows, Huber threshold, weight, gain of)``
        for the depth rows and the photometric rows (shared by its factors and the covariance)."""
        noise = self.opt.solve.noise
        # the depth rows' robust spread is the batch's variance factor: rows whitened by it (the
        # Huber threshold in the same units), or only the threshold widened (variance_factor off);
        # each camera's depth read through its gain variable (one per camera, across epochs)
        gains: GainOf = gain_key if self.opt.solve.depth_gain else None
        out: list[tuple[Rows, float, float, GainOf]]
        if self.opt.variance_factor:
            out = [(rec.depth_rows(), noise.huber_k, 1.0 / max(1.0, rec.kernel_scale), gains)]
        else:
            out = [(rec.depth_rows(), noise.huber_k * rec.kernel_scale, 1.0, gains)]
        if rec.photo is not None and len(rec.photo) and self.opt.solve.use_photo:
            # the photometric points at the estimate's gains (when the batch is folded in)
            start = self._gains or [
                np.asarray(g[:2], dtype=np.float64) for g in rec.stats.get("depth_gain_start", [])
            ]
            at = np.stack(start) if gains is not None and start else None
            out.append((corrected_rows(rec.photo, at), noise.huber_k, self.opt.solve.photo_weight, None))
        return out

    def kept_prior(self, key: int) -> gtsam.NonlinearFactor:
        """The weak prior kept on variable ``key`` (a pose's, or a depth gain's) since it came in."""
        return self._kept_priors[key]

    def factors_of(self, rec: BatchRecord) -> gtsam.NonlinearFactorGraph:
        """The batch's data factors (plane and photometric, one of each per target camera), bound
        to the record's epochs: the same rows and factors as the batch solve's."""

        def key_of(c: int) -> int:
            return camera_key(c, rec.epochs[c])

        g = gtsam.NonlinearFactorGraph()
        for rows, k, weight, gains in self._row_sets(rec):
            g.push_back(row_factors(rows, key_of, self.K, "huber", k, weight, gain_of=gains))
        return g

    def priors_of(self, rec: BatchRecord, which: str = "all") -> gtsam.NonlinearFactorGraph:
        """The record's prior factors: ``"all"``, ``"kept"`` (the gauge and a weak prior on each new
        variable: they stay in the graph) or ``"batch"`` (the batch's own priors, the last
        ``stats["batch_prior"]`` of them: summarized with its data)."""
        noise = self.opt.solve.noise
        n_batch = int(rec.stats.get("batch_prior", 0) or 0)
        cut = len(rec.priors) - n_batch
        chosen = {"all": rec.priors, "kept": rec.priors[:cut], "batch": rec.priors[cut:]}[which]
        g = gtsam.NonlinearFactorGraph()
        for kind, c, e, T, scale in chosen:
            key = camera_key(c, e)
            g.add(
                gauge_prior_factor(key, noise)
                if kind == "gauge"
                else pose_prior_factor(key, pose_from_matrix(T), noise, scale)
            )
        return g

    def apply(
        self, rec: BatchRecord, shifts: Callable[[list[FloatArray]], dict[str, float]] | None = None
    ) -> None:
        """Fold one record into iSAM2 (live, or replaying stored records in order). ``shifts``
        (live): the pairs' misregistration at the updated estimate, stored in the record for the
        covariance (a replayed record brings the one it had)."""
        if rec.index != self.version:
            raise EngineError(f"record.index: expected {self.version}, got {rec.index}")
        if len(rec.epochs) != self.n:
            raise EngineError(f"record.epochs: expected {self.n} entries, got {len(rec.epochs)}")
        t0 = time.perf_counter()
        # the gauge and each new variable's weak prior stay (one per variable); a batch's own
        # priors are data of that batch: summarized with it, so the graph stays bounded
        new = self.priors_of(rec, "kept")
        batch_graph = self.factors_of(rec)
        batch_graph.push_back(self.priors_of(rec, "batch"))
        values = gtsam.Values()
        for c, e, T in rec.new_values:
            values.insert(camera_key(c, e), pose_from_matrix(T))
        if rec.index == 0:
            self._pattern_weak = pattern_weak(rec.stats.get("pattern_check") or {}, self.opt.solve)
        if rec.index == 0 and self.opt.solve.depth_gain:
            # every camera's depth gain and offset, once, with its weak prior (the reference's held:
            # the gauge, see factors/depth_gain.py; so are gains the bootstrap did not see)
            start = rec.stats.get("depth_gain_start") or [[1.0, 0.0, 0.0]] * self.n
            for c in range(self.n):
                values.insert(gain_key(c), np.asarray(start[c][:2], dtype=np.float64))
                free = c != self.reference and bool(start[c][2] if len(start[c]) > 2 else 1.0)
                offset = free and self.opt.solve.depth_offset
                new.add(gain_prior_factor(gain_key(c), self.opt.solve.noise, free, offset))
        for f in range(new.size()):  # the kept priors, for the covariance
            factor = new.at(f)
            self._kept_priors[int(factor.keys()[0])] = factor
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
        self._remember_pairs(rec.stats)
        for cid, z in rec.stats.get("median_depth_m", {}).items():
            self._depth[self.camera_ids.index(cid)] = float(z)
        suspect = set(rec.stats.get("suspect", []))
        self._suspect_streak = [
            self._suspect_streak[c] + 1 if cid in suspect else 0 for c, cid in enumerate(self.camera_ids)
        ]
        for cid in rec.stats.get("cleared", []):
            test = float(rec.stats.get("flagged", {}).get(cid, {}).get("test", 0.0))
            self._clear(self.camera_ids.index(cid), test, rec.stats.get("ratios", {}))
        self.events.extend(rec.stats.get("events", []))
        if rec.stats.get("batch_prior"):
            self._batch_prior_count += 1
        if len(rec.source):
            both = np.unique(np.stack([rec.source, rec.target], axis=1).astype(np.int64), axis=0)
            self._linked |= {(int(min(a, b)), int(max(a, b))) for a, b in both if a != b}
        for cid, px in rec.stats.get("image_px", {}).items():
            self._image_px[self.camera_ids.index(cid)] = float(px)
        self._cov_records.append(rec)
        self._publish(rec, shifts)
        # the status from the published covariance; add_batch adds the images' verdict (and a
        # replayed record brings the one it had)
        self.camera_status = rec.stats.get("camera_status") or self._covariance_status()
        self.batch_seconds.append(float(rec.stats.get("seconds", time.perf_counter() - t0)))

    def _covariance_status(self) -> dict[str, dict[str, Any]]:
        est = self.estimate
        assert est is not None
        solve = self.opt.solve
        status = covariance_status(
            est.cov,
            est.T_ref_cam,
            sorted(self._linked),
            self.reference,
            self.camera_ids,
            solve.weak_rot_deg,
            solve.weak_trans_m,
        )
        # as the batch solve: weak too where the published covariance puts 2 sigma beyond the bounds
        return published_status(
            status,
            est.cov,
            est.T_ref_cam,
            self.camera_ids,
            solve.weak_rot_deg,
            solve.weak_trans_m,
            solve.weak_published_sigmas,
        )

    def _pair_evidence(
        self,
        batch: RigBatch,
        assoc: Association,
        measured: Measured,
        T_ref_cam: list[FloatArray],
        urgent: set[int] | None = None,
        stats: dict[str, Any] | None = None,
    ) -> dict[tuple[int, int], PairEvidence]:
        """The images' evidence at ``T_ref_cam`` (gmac_graph.solve.status, as in the batch solve) on
        the pairs this batch was associated on (the stream's bounded pairs per camera), sparser
        pixels than the batch solve's, so that a batch's cost stays small. Measured on this batch
        for the pairs due (``evidence_every``: the oldest share, and every pair new, with a camera
        in ``urgent`` or on a new epoch, or moved since its evidence); the others keep their
        last. ``stats["evidence_at"]``: per pair the batch its evidence is from."""
        pairs = sorted(
            {(min(i, j), max(i, j)) for (i, j), chk in assoc.depth.items() if chk.points is not None}
        )
        now = self.version - 1  # the batch being published
        every = max(1, self.opt.evidence_every)
        urgent = urgent or set()
        rel = {p: relative(T_ref_cam[p[0]], T_ref_cam[p[1]]) for p in pairs}

        def due(p: tuple[int, int]) -> bool:
            at = self._evidence_at.get(p)
            if at is None or p[0] in urgent or p[1] in urgent or now - at[0] >= every:
                return True
            if at[1] != (self.epochs[p[0]], self.epochs[p[1]]):
                return True
            return (
                rotation_error_deg(at[2], rel[p]) > self.opt.evidence_rot_deg
                or translation_error_mm(at[2], rel[p]) > 1000.0 * self.opt.evidence_trans_m
            )

        todo = {p for p in pairs if due(p)}
        # the rotation: this batch's share of the pairs, the oldest evidence first
        stale = sorted((p for p in pairs if p not in todo), key=lambda p: (self._evidence_at[p][0], p))
        todo |= set(stale[: max(0, -(-len(pairs) // every) - len(todo))])
        if todo:
            width = max((d.raw.shape[2] for d in batch.depths if d is not None), default=320)
            stride = max(8, width // 40)  # about 40 x 30 pixels a frame, whatever the resolution
            fresh = pair_evidence(
                batch.K,
                batch.depths,
                batch.images,
                T_ref_cam,
                stride,
                bands=[measured.band("fine", c) for c in range(self.n)],  # the association's own
                only=todo,
                max_pixels=300,
                raw_depth=True,
            )
            for i, j in todo:
                self._evidence.pop((i, j), None)
                self._evidence.pop((j, i), None)
                self._evidence_at[(i, j)] = (now, (self.epochs[i], self.epochs[j]), rel[(i, j)])
            self._evidence.update(fresh)
        if stats is not None:
            stats["evidence_at"] = {_pair_name(*p): self._evidence_at[p][0] for p in pairs}
        keep = set(pairs)
        return {
            (i, j): self._evidence[(i, j)]
            for i, j in sorted(self._evidence)
            if (min(i, j), max(i, j)) in keep
        }

    def _verdict(self, pairs: dict[tuple[int, int], PairEvidence]) -> dict[str, dict[str, Any]]:
        """Each camera's status on the published estimate: its covariance's, with the pairs'
        evidence ``pairs`` (at that estimate) folded per camera."""
        evidence = camera_evidence(pairs, self.n, self.camera_ids, self.reference)
        out = camera_verdict.verdict(
            self._covariance_status(), evidence, self.camera_ids, self.reference, sorted(self._linked)
        )
        for cid, weak in self._pattern_weak.items():
            # the bootstrap's pattern check, while the camera sits where it was checked
            c = self.camera_ids.index(cid)
            if self.epochs[c] == 0 and out.get(cid, {}).get("status") == "ok":
                out[cid] = {**out[cid], **weak}
        return out

    def _remember_pairs(self, stats: dict[str, Any]) -> None:
        """Each pair's inlier share and covisibility in this batch, for the collapse test."""

        def pair(name: str) -> tuple[int, int] | None:  # "i-j", camera indices
            a, _, b = name.partition("-")
            if not (a.isdigit() and b.isdigit()) or max(int(a), int(b)) >= self.n:
                return None
            return int(a), int(b)

        m = self.opt.baseline_batches
        for name, share in stats.get("ratios", {}).items():
            p = pair(name)
            if p is not None:
                self._shares.setdefault(p, deque(maxlen=m)).append(float(share))
        suspect = set(stats.get("suspect", []))
        for name, ov in stats.get("overlap", {}).items():
            p = pair(name)
            if p is not None and not {self.camera_ids[p[0]], self.camera_ids[p[1]]} & suspect:
                self._overlaps.setdefault(p, deque(maxlen=m)).append(float(ov))

    def _summarize(self) -> tuple[gtsam.LinearContainerFactor, list[int]]:
        """Merge the oldest windowed batch into the running summary at iSAM2's linearization point:
        where iSAM2's own linear system stands, within ``relinearize_threshold`` of the estimate,
        and where the batch's factors were last linearized, so that their callbacks return what
        they returned there (:class:`gmac_graph.factors.common.LastEvaluation`).

        Before the merge the old summary forgets: each camera may have drifted by the random walk
        of one batch (``random_walk_*``), so its information ``H`` becomes ``(H^-1 + Q)^-1 =
        H - H (H + Q^-1)^-1 H`` (Woodbury; no inverse of the gauge-free, singular ``H``) and its
        linear term ``g - H (H + Q^-1)^-1 g`` (the same mean). The summary's information is thereby
        bounded (its steady state holds about ``sigma_batch / q`` batches), a slow drift is
        followed, and the marginals stop shrinking where the data stop adding."""
        graph, idx = self._window.popleft()
        theta = self.isam.getLinearizationPoint()
        lin = graph.linearize(theta)
        remove = list(idx)
        if self._summary is not None:
            old = gtsam.HessianFactor(self._summary.linearize(theta))
            lin.push_back(forget(old, self.opt.random_walk_rot_deg, self.opt.random_walk_trans_m))
            assert self._summary_index is not None
            remove.append(self._summary_index)
        hessian = gtsam.HessianFactor(lin)
        point = gtsam.Values()
        for key in list(hessian.keys()):
            if is_gain_key(key):
                point.insert(key, theta.atVector(key))
            else:
                point.insert(key, theta.atPose3(key))
        return gtsam.LinearContainerFactor(hessian, point), remove

    def _publish(
        self, rec: BatchRecord, shifts: Callable[[list[FloatArray]], dict[str, float]] | None = None
    ) -> None:
        theta = self.isam.calculateEstimate()
        T = [matrix_from_pose(theta.atPose3(camera_key(c, self.epochs[c]))) for c in range(self.n)]
        self._theta = T
        T_ref = invert(T[self.reference])
        T_ref_cam = [T_ref @ Tc for Tc in T]
        if shifts is not None:
            rec.stats["pair_shift"] = shifts(T_ref_cam)
        marginals = []
        for c in range(self.n):
            try:
                marginals.append(np.asarray(self.isam.marginalCovariance(camera_key(c, self.epochs[c]))))
            except RuntimeError:
                marginals.append(np.full((6, 6), np.nan))
        self._marginals = marginals
        gains: list[FloatArray] = []
        gain_covs: list[FloatArray] = []
        self._gains = gains
        if self.opt.solve.depth_gain:
            for c in range(self.n):
                gains.append(np.asarray(theta.atVector(gain_key(c)), dtype=np.float64))
                try:
                    gain_covs.append(np.asarray(self.isam.marginalCovariance(gain_key(c))))
                except RuntimeError:
                    gain_covs.append(np.full((2, 2), np.nan))
        covs = self._covariances(rec, theta)
        self.estimate = Estimate(
            version=self.version,
            T_ref_cam=T_ref_cam,
            cov=covs,
            epochs=list(self.epochs),
            depth_gain=gains,
            depth_gain_cov=gain_covs,
        )

    def _covariances(self, rec: BatchRecord, theta: gtsam.Values) -> list[FloatArray]:
        """The published covariances: the batch solve's model
        (:func:`gmac_graph.solve.uncertainty.combine`) on the rows of the recent records bound to
        the current epochs (``covariance_batches`` of them), the kept priors and each pair's
        misregistration as measured on this batch (``rec.stats["pair_shift"]``), at ``theta``. Each
        record's rows are linearized once, when it is folded in (at the estimate it gives; an older
        record's residuals stay those of the estimate then, first-order the same); what pools them
        costs a few milliseconds. Recomputed every ``covariance_every`` batches and on every batch
        that changes an epoch or the cameras with rows; in between, and for a camera without rows
        in those records (suspect, or without depth), the last ones."""
        t0 = time.process_time()
        pool = [r for r in self._cov_records if list(r.epochs) == list(self.epochs)]
        self._cov_parts = {r.index: part for r in pool if (part := self._cov_parts.get(r.index)) is not None}
        pose_keys = [camera_key(c, self.epochs[c]) for c in range(self.n)]
        gain_keys: list[int | None] = [
            gain_key(c) if self.opt.solve.depth_gain else None for c in range(self.n)
        ]
        m, every_k = max(1, self.opt.covariance_batches), max(1, self.opt.covariance_every)
        if list(rec.epochs) != self._run_epochs:  # a new epoch: its first batches fill the pool
            self._run_epochs, self._run = list(rec.epochs), 0
        self._run += 1
        filling = self._run <= m
        # a record is linearized only where a refresh will pool it: while the pool fills, and the
        # covariance_batches records up to each refresh (so that every refresh pools the latest)
        soon = (-self.version) % every_k < m
        if rec.index not in self._cov_parts and any(r is rec for r in pool) and (filling or soon):
            self._cov_parts[rec.index] = linearize_terms(self._terms_of(rec), theta, pose_keys, gain_keys)
        every = [np.concatenate([r.source, r.target]).astype(np.int64) for r in pool]
        every += [np.concatenate([r.photo.source, r.photo.target]).astype(np.int64) for r in pool if r.photo]
        cams = frozenset(int(c) for c in np.unique(np.concatenate(every))) if every else frozenset()
        due = (
            not self._covs
            or self._cov_epochs != list(self.epochs)
            or cams != self._cov_cameras
            or filling
            or self.version % every_k == 0
        )
        if not due:
            rec.stats["covariance"] = "kept"
            rec.stats["covariance_batch"] = self._cov_batch
            return list(self._covs)
        priors = gtsam.NonlinearFactorGraph()
        ref_key = pose_keys[self.reference]
        moved_reference = self.epochs[self.reference] > 0
        for key in [*pose_keys, *gain_keys]:
            if key is not None and key in self._kept_priors and not (moved_reference and key == ref_key):
                priors.add(self._kept_priors[key])
        if moved_reference:
            # the covariances are those of T_ref_cam: the reference held where it is. After a move
            # of its own its variable is a new one with a weak prior (the gauge stays on its first
            # epoch's, which no pooled row touches), so it is held here at its estimate
            priors.add(gauge_prior_factor(ref_key, self.opt.solve.noise, theta.atPose3(ref_key)))
        shift: dict[tuple[int, int], float] = {}
        for name, v in (rec.stats.get("pair_shift") or {}).items():
            a, _, b = name.partition("-")
            shift[(int(a), int(b))] = float(v)
        res = combine(
            [self._cov_parts[r.index] for r in pool if r.index in self._cov_parts],
            priors,
            theta,
            pose_keys,
            gain_keys,
            self.reference,
            self.opt.solve.noise,
            [float(K[0, 0]) for K in self.K],
            [self._depth.get(c, 2.0) for c in range(self.n)],
            shift,
            integrated=self._run,
        )
        covs = list(res.cov)
        if self._covs and self._cov_epochs:
            for c in range(self.n):  # a camera without rows now keeps what it had on its epoch
                if c not in cams and c != self.reference and self._cov_epochs[c] == self.epochs[c]:
                    covs[c] = self._covs[c]
        self._covs, self._cov_epochs, self._cov_cameras = covs, list(self.epochs), cams
        self._cov_batch = rec.stats["covariance_batch"] = rec.index  # the batch it is computed at
        rec.stats["covariance"] = {
            "batches": len(pool),
            "rows": res.rows,
            "clusters": res.clusters,
            "cpu_seconds": time.process_time() - t0,
            # per camera the 1-sigma of each part (the data's scatter, the pairs' systematic error)
            # and each pair's systematic error (deg) and design effect, as the batch solve's stats
            "parts": {
                self.camera_ids[c]: parts_stats(S, B)
                for c, (S, B) in res.parts.items()
                if c != self.reference
            },
            "pair_bias_deg": {_pair_name(*p): float(np.degrees(b)) for p, b in res.pair_bias_rad.items()},
            "design_effect": {_pair_name(*p): d for p, d in res.design_effect.items()},
            # the batches the estimate integrates on these epochs, and per camera the share of its
            # data's scatter that repeats from batch to batch (the rest averages over them)
            "integrated": self._run,
            "repeated": {self.camera_ids[c]: r for c, r in res.repeated.items()},
        }
        return list(covs)

    def _terms_of(self, rec: BatchRecord) -> list[Term]:
        """The record's rows as the covariance's terms (weighted as its factors), bound to its epochs."""

        def tile_px(c: int) -> float:  # the image's longer side (records before image_px: 2 c_x)
            K = self.K[c]
            return self._image_px.get(c, max(2.0 * K[0, 2], 2.0 * K[1, 2])) / TILES

        def key_of(c: int) -> int:
            return camera_key(c, rec.epochs[c])

        terms: list[Term] = []
        for rows, k, weight, gains in self._row_sets(rec):
            terms += row_terms(rows, self.K, tile_px, key_of, "huber", k, weight, gains)
        return terms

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
        relocalise: Callable[[RigBatch], PriorEstimate] | None = None,
    ) -> Engine:
        """Rebuild an engine from its stored records (in order)."""
        eng = cls(camera_ids, K, reference, T_prior, options, relocalise)
        for rec in records:
            eng.apply(rec)
        return eng
