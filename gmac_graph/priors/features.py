"""The embedded default prior, which needs no weights and no GPU: pair hypotheses from several
sources, one verification for all of them, cycle consistency, a robust pose graph.

1. Per camera (first frame of the batch): depth as points with normals and a band-passed image
   (:mod:`gmac_graph.priors.views`), its largest planes and SIFT keypoints on the
   contrast-equalized image (rectified planes and FPFH descriptors are built when a pair first
   needs them).
2. Per pair, hypotheses ``T_j_i`` from, cheapest first:
   * ``pnp``: SIFT matches lifted with one side's depth, EPnP in RANSAC (the other direction
     when the first is missing or weak) -- on every pair;
   * ``plane-sift``: SIFT between rectified planes with a 2-D rigid RANSAC
     (:func:`gmac_graph.priors.planes_reg.rectified_plane_hypotheses`): wide baselines over a
     textured floor or wall;
   * ``planes``: three non-parallel plane pairs, or two with a search along their common line
     (textureless rooms and furniture);
   * ``fpfh``: FPFH descriptors of the depth with RANSAC (:mod:`gmac_graph.priors.fpfh`);
   * ``chain``: through a third camera, ``T_j_k T_k_i``, for pairs still without a pose.
   The three costly sources run, in that order, only for pairs whose cameras are not yet
   connected by verified pairs; inside a connected group the chained pose is tried instead.
   Every hypothesis is verified the same way (:func:`gmac_graph.priors.verify.verify_pair`: a
   short point-to-plane refinement, then depth agreement, free-space violations and band-passed
   image NCC in both directions). When two clearly different poses of a pair both verify with
   about the same score, the pair is *ambiguous* (a symmetric scene) and gives no edge.
3. Cycle consistency (:mod:`gmac_graph.priors.cycles`): every triangle of verified pairs must
   close; pairs that break triangles are dropped.
4. A robust pose graph in GTSAM (Huber between-factors), started along a maximum spanning tree
   from the reference. A camera without a verified path to the reference is left at the
   reference's pose with an infinite sigma, listed in ``stats["unplaced"]`` and given a reason
   in ``stats["unplaced_reasons"]``; ``stats["placed_by"]`` names the source of the edge that
   placed each camera.

Convention: ``T_j_i`` maps points of camera i into camera j; poses are ``T_ref_cam``.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import (
    backproject,
    invert,
    matrix_from_pose,
    pose_from_matrix,
    rotation_error_deg,
    translation_error_mm,
)
from gmac_graph.priors.base import PriorEstimate, RigBatch
from gmac_graph.priors.cycles import CycleOptions, check_cycles
from gmac_graph.priors.fpfh import FpfhFeatures, fpfh_features, fpfh_hypotheses
from gmac_graph.priors.planes_reg import (
    Plane,
    RectifiedPlane,
    extract_planes,
    plane_pair_hypotheses,
    plane_triplet_hypotheses,
    rectified_plane_hypotheses,
    rectify_plane,
)
from gmac_graph.priors.verify import Verdict, VerifyOptions, coarse_scores, verify_pair
from gmac_graph.priors.views import View, make_view

FloatArray = NDArray[np.float64]

SOURCES = ("pnp", "plane-sift", "planes", "fpfh", "chain")


@dataclass(frozen=True)
class FeaturesOptions:
    max_features: int = 1500
    contrast_threshold: float = 0.02  # SIFT: low, for weakly textured scenes
    ratio: float = 0.85
    pnp_reprojection_px: float = 6.0
    ransac_iterations: int = 300
    min_inliers: int = 8
    view_points: int = 800  # sampled points per camera for verification and refinement
    rectified_planes: int = 2  # largest planes per camera resampled for plane-sift
    per_source: int = 3  # hypotheses of one source refined and verified per pair
    ambiguity_margin: float = 0.08  # a second, different pose within this score: ambiguous
    use_fpfh: bool = True
    use_chain: bool = True
    workers: int = 2  # threads for the per-camera work and the PnP pass
    verify: VerifyOptions = field(default_factory=VerifyOptions)
    cycles: CycleOptions = field(default_factory=CycleOptions)
    seed: int = 0


@dataclass
class Edge:
    i: int
    j: int
    T_j_i: FloatArray
    weight: float  # for the spanning tree
    sigma_rot_deg: float
    sigma_trans_m: float
    source: str  # one of SOURCES
    share: float = 1.0
    ncc: float = 1.0


@dataclass
class PairOutcome:
    """What was learned about one pair: its edge, or why there is none."""

    edge: Edge | None = None
    reason: str = "no hypothesis from any source"
    tried: dict[str, int] = field(default_factory=dict)
    ambiguous: bool = False


@dataclass
class _Camera:
    view: View
    kp: FloatArray
    des: NDArray[Any] | None
    planes: list[Plane]
    rect: list[RectifiedPlane] | None = None  # built when a pair first needs them
    fpfh: FpfhFeatures | None = None


class FeaturesPrior:
    """``features``: see the module docstring."""

    name = "features"

    def __init__(self, options: FeaturesOptions | None = None) -> None:
        self.opt = options or FeaturesOptions()
        self._sift_planes = self._new_sift(800)

    def _new_sift(self, n: int) -> Any:
        """A SIFT detector (one per thread: OpenCV's detectors are not documented thread-safe)."""
        sift = cv2.SIFT_create  # type: ignore[attr-defined]
        return sift(nfeatures=n, contrastThreshold=self.opt.contrast_threshold)

    # ----- per camera ---------------------------------------------------------------------------

    def _camera(self, batch: RigBatch, c: int, rng: np.random.Generator) -> _Camera:
        stack = batch.depths[c]
        imgs = batch.images[c]
        depth = None if stack is None else np.asarray(stack.raw[0], dtype=np.float64)
        image = None if imgs is None else imgs[0]
        view = make_view(depth, image, batch.K[c], self.opt.view_points, rng)
        kp = np.zeros((0, 2))
        des = None
        if image is not None:
            gray = view.gray
            assert gray is not None
            eq = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(gray)
            k, des = self._new_sift(self.opt.max_features).detectAndCompute(eq, None)
            kp = np.array([p.pt for p in k], dtype=np.float64).reshape(-1, 2)
        planes = extract_planes(view, rng, min_share=0.01) if view.has_depth else []
        return _Camera(view=view, kp=kp, des=des, planes=planes)

    # ----- sources ------------------------------------------------------------------------------

    def _match(self, da: NDArray[Any] | None, db: NDArray[Any] | None) -> NDArray[np.int64]:
        if da is None or db is None or len(da) < 2 or len(db) < 2:
            return np.zeros((0, 2), dtype=np.int64)
        # brute force, not a kd-tree forest: FLANN's random trees make the prior differ from run
        # to run
        bf = cv2.BFMatcher(cv2.NORM_L2)
        fwd = [
            (m[0].queryIdx, m[0].trainIdx)
            for m in bf.knnMatch(da, db, k=2)
            if len(m) == 2 and m[0].distance < self.opt.ratio * m[1].distance
        ]
        return np.array(fwd, dtype=np.int64).reshape(-1, 2)

    def _pnp(
        self, src: _Camera, dst: _Camera, uv_src: FloatArray, uv_dst: FloatArray
    ) -> tuple[FloatArray, int] | None:
        """``T_dst_src`` from src's keypoints lifted with its depth."""
        if not src.view.has_depth or len(uv_src) < self.opt.min_inliers:
            return None
        c = np.round(uv_src).astype(np.int64)
        z = src.view.depth[c[:, 1], c[:, 0]]
        ok = z > 0
        X = backproject(src.view.K, uv_src[ok], z[ok])
        uv = uv_dst[ok]
        if len(X) < max(self.opt.min_inliers, 6):
            return None
        ok_, rvec, tvec, inl = cv2.solvePnPRansac(
            X,
            uv,
            dst.view.K,
            None,
            iterationsCount=self.opt.ransac_iterations,
            reprojectionError=self.opt.pnp_reprojection_px,
            confidence=0.999,
            flags=cv2.SOLVEPNP_EPNP,
        )
        n_inl = 0 if inl is None else len(inl)
        if not ok_ or n_inl < self.opt.min_inliers:
            return None
        idx = np.asarray(inl, dtype=np.intp).ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[idx], uv[idx], dst.view.K, None, rvec, tvec)
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        return T, n_inl

    def _pnp_hypotheses(self, ci: _Camera, cj: _Camera) -> list[tuple[FloatArray, int]]:
        m = self._match(ci.des, cj.des)
        if len(m) < self.opt.min_inliers:
            return []
        uv_i, uv_j = ci.kp[m[:, 0]], cj.kp[m[:, 1]]
        out = []
        fwd = self._pnp(ci, cj, uv_i, uv_j)
        if fwd is not None:
            out.append(fwd)
        # the other direction only where the first is missing or weak (it is the same pose)
        if fwd is None or fwd[1] < 40:
            bwd = self._pnp(cj, ci, uv_j, uv_i)
            if bwd is not None:
                out.append((invert(bwd[0]), bwd[1]))
        return out

    def _hypotheses(
        self, cams: list[_Camera], i: int, j: int, source: str, rng: np.random.Generator
    ) -> list[FloatArray]:
        ci, cj = cams[i], cams[j]
        vi, vj = ci.view, cj.view
        vo = self.opt.verify
        if source == "pnp":
            return [T for T, _n in sorted(self._pnp_hypotheses(ci, cj), key=lambda h: -h[1])]
        if source == "plane-sift":
            found = rectified_plane_hypotheses(list(ci.rect or []), list(cj.rect or []), rng)
            return [T for T, _n in sorted(found, key=lambda h: -h[1])]
        if source == "planes":
            hyps = plane_triplet_hypotheses(ci.planes, cj.planes)
            hyps += plane_pair_hypotheses(
                vi, vj, ci.planes[:4], cj.planes[:4], lambda T: coarse_scores(vi, vj, T, vo, n_max=120)
            )
            return hyps
        if source == "fpfh":
            if ci.fpfh is None:
                ci.fpfh = fpfh_features(vi, rng)
            if cj.fpfh is None:
                cj.fpfh = fpfh_features(vj, rng)
            return fpfh_hypotheses(ci.fpfh, cj.fpfh, rng)
        raise ValueError(f"source: expected one of {SOURCES}, got {source!r}")

    # ----- one pair -----------------------------------------------------------------------------

    def _rank(self, vi: View, vj: View, hyps: list[FloatArray], k: int) -> list[FloatArray]:
        """The ``k`` best-scoring distinct hypotheses (coarse score, no refinement)."""
        if not hyps:
            return []
        H = np.stack(hyps)
        s = coarse_scores(vi, vj, H, self.opt.verify)
        out: list[FloatArray] = []
        for idx in np.argsort(-s):
            if s[idx] <= 0.0 or len(out) >= k:
                break
            if any(_close(H[idx], T, 2.0, 50.0) for T in out):
                continue
            out.append(H[idx])
        return out

    def _verify(self, vi: View, vj: View, hyps: list[FloatArray]) -> list[Verdict]:
        return [verify_pair(vi, vj, T, self.opt.verify) for T in hyps]

    def _decide(self, i: int, j: int, verdicts: list[tuple[str, Verdict]], outcome: PairOutcome) -> None:
        passed = [(s, v) for s, v in verdicts if v.ok]
        if not passed:
            if verdicts:
                top = max(verdicts, key=lambda sv: sv[1].score)
                outcome.reason = f"no hypothesis verified (best, from {top[0]}: {top[1].reason})"
            return
        passed.sort(key=lambda sv: -sv[1].score)
        src, best = passed[0]
        rivals = [v for _s, v in passed[1:] if not _close(v.T_j_i, best.T_j_i, 5.0, 150.0)]
        if rivals and rivals[0].score > best.score - self.opt.ambiguity_margin:
            r = rivals[0]
            outcome.ambiguous = True
            outcome.reason = (
                "ambiguous: two poses "
                f"{rotation_error_deg(best.T_j_i, r.T_j_i):.0f} deg / "
                f"{translation_error_mm(best.T_j_i, r.T_j_i) / 1000:.2f} m apart both fit "
                f"(scores {best.score:.2f}, {r.score:.2f}): a symmetric scene"
            )
            outcome.edge = None
            return
        cov: FloatArray = (
            np.asarray(np.linalg.inv(best.H + 1e-9 * np.eye(6)), dtype=np.float64)
            if np.any(best.H)
            else np.full((6, 6), np.nan)
        )
        rot, trans = _sigmas(cov)
        # ICP's formal sigma ignores bias and correlated noise: floor it
        outcome.edge = Edge(
            i,
            j,
            best.T_j_i,
            weight=best.score * min(best.ij.agree, best.ji.agree),
            sigma_rot_deg=max(rot * 10.0, 0.5) if np.isfinite(rot) else 1.0,
            sigma_trans_m=max(trans * 10.0, 0.02) if np.isfinite(trans) else 0.05,
            source=src,
            share=best.share,
            ncc=best.ncc,
        )
        outcome.reason = "verified"

    def _pair_without_depth(self, cams: list[_Camera], i: int, j: int) -> PairOutcome:
        """A pair where one side has no depth: nothing to verify with, so a PnP pose only,
        trusted by its inlier count."""
        out = PairOutcome()
        if not (_has_features(cams[i]) and _has_features(cams[j])):
            out.reason = "no depth and no image features on one side"
            return out
        hyps = self._pnp_hypotheses(cams[i], cams[j])
        out.tried["pnp"] = len(hyps)
        if hyps:
            T, n_inl = max(hyps, key=lambda h: h[1])
            k = np.sqrt(30.0 / max(n_inl, 1))
            out.edge = Edge(i, j, T, float(n_inl), 1.0 * k, 0.05 * k, "pnp")
            out.reason = "unverified PnP (no depth on one side)"
        else:
            out.reason = "no depth on one side and too few feature matches"
        return out

    def _try_source(
        self, cams: list[_Camera], i: int, j: int, source: str, out: PairOutcome, rng: np.random.Generator
    ) -> None:
        """Hypotheses of one source for pair (i, j), verified; ``out`` gets the edge or why not."""
        vi, vj = cams[i].view, cams[j].view
        if source == "plane-sift":
            for c in (cams[i], cams[j]):
                self._rectify(c)
        hyps = self._hypotheses(cams, i, j, source, rng)
        out.tried[source] = len(hyps)
        ranked = self._rank(vi, vj, hyps, self.opt.per_source)
        verdicts = [(source, v) for v in self._verify(vi, vj, ranked)]
        before = out.reason
        self._decide(i, j, verdicts, out)
        if not verdicts and before != PairOutcome().reason:
            out.reason = before

    def _first_pass(self, cams: list[_Camera], i: int, j: int) -> PairOutcome:
        if not (cams[i].view.has_depth and cams[j].view.has_depth):
            return self._pair_without_depth(cams, i, j)
        out = PairOutcome()
        # PnP draws no random numbers of ours (OpenCV's RANSAC seeds itself)
        self._try_source(cams, i, j, "pnp", out, np.random.default_rng(0))
        return out

    def _rectify(self, c: _Camera) -> None:
        if c.rect is None:
            c.rect = []
            for p in c.planes[: self.opt.rectified_planes]:
                r = rectify_plane(c.view, p, self._sift_planes)
                if r is not None:
                    c.rect.append(r)

    # ----- the estimate -------------------------------------------------------------------------

    def estimate(self, batch: RigBatch) -> PriorEstimate:
        t0 = time.perf_counter()
        rng = np.random.default_rng(self.opt.seed)
        n = len(batch.camera_ids)
        ids = batch.camera_ids
        # OpenCV and most of numpy release the GIL: cameras, then the PnP pass over all pairs,
        # in a few threads (each camera with its own random stream, so results do not depend
        # on the scheduling)
        cam_rngs = rng.spawn(n)
        with ThreadPoolExecutor(max_workers=self.opt.workers) as pool:
            cams = list(pool.map(lambda c: self._camera(batch, c, cam_rngs[c]), range(n)))
            t_cams = time.perf_counter() - t0
            pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
            outcomes = dict(
                zip(pairs, pool.map(lambda e: self._first_pass(cams, e[0], e[1]), pairs), strict=True)
            )
        # the costlier sources only where a pair would join two groups not yet connected: within
        # a group, the pose through the group (``chain``) is verified instead
        costly = ["plane-sift", "planes"] + (["fpfh"] if self.opt.use_fpfh else [])
        for source in costly:
            for i, j in pairs:
                o = outcomes[(i, j)]
                if (
                    o.edge is not None
                    or o.ambiguous
                    or not (cams[i].view.has_depth and cams[j].view.has_depth)
                ):
                    continue
                comp = _components(n, [oo.edge for oo in outcomes.values() if oo.edge is not None])
                if comp[i] == comp[j]:
                    continue
                self._try_source(cams, i, j, source, o, rng)
        if self.opt.use_chain:
            self._chain(cams, outcomes)
        t_pairs = time.perf_counter() - t0 - t_cams
        edges = {e: o.edge for e, o in outcomes.items() if o.edge is not None}
        cyc = check_cycles({e: ed.T_j_i for e, ed in edges.items()}, self.opt.cycles)
        for e, why in cyc.dropped.items():
            outcomes[e].reason = f"dropped by the cycle check ({why})"
            outcomes[e].edge = None
        kept = [edges[e] for e in cyc.kept]
        T, covs, unplaced, placed_by = _pose_graph(n, batch.reference, kept)
        sig = [_sigmas(c) if c is not None else (float("inf"), float("inf")) for c in covs]
        for c in unplaced:
            sig[c] = (float("inf"), float("inf"))
        reasons = {ids[c]: _unplaced_reason(c, n, ids, outcomes, cams, unplaced) for c in unplaced}
        by_source = {s: 0 for s in SOURCES}
        for c, s in placed_by.items():
            if c != batch.reference:
                by_source[s] += 1
        verified = {s: 0 for s in SOURCES}
        for ed in kept:
            verified[ed.source] += 1
        return PriorEstimate(
            T_ref_cam=T,
            sigma_rot_deg=[s[0] for s in sig],
            sigma_trans_m=[s[1] for s in sig],
            metric=True,
            stats={
                "edges": [
                    {
                        "pair": [ids[e.i], ids[e.j]],
                        "via": e.source,
                        "depth_share": round(e.share, 3),
                        "ncc": round(e.ncc, 3),
                    }
                    for e in kept
                ],
                "unplaced": [ids[c] for c in unplaced],
                "unplaced_reasons": reasons,
                "placed_by": {ids[c]: s for c, s in placed_by.items()},
                "placed_by_source": by_source,
                "verified_by_source": verified,
                "ambiguous": [[ids[i], ids[j]] for (i, j), o in outcomes.items() if o.ambiguous],
                "cycle_dropped": [[ids[i], ids[j]] for (i, j) in cyc.dropped],
                "triangles": {"checked": cyc.triangles, "closed": cyc.closed},
                "tried": {s: sum(o.tried.get(s, 0) for o in outcomes.values()) for s in SOURCES},
                "seconds_cameras": t_cams,
                "seconds_pairs": t_pairs,
                "seconds": time.perf_counter() - t0,
            },
        )

    def _chain(self, cams: list[_Camera], outcomes: dict[tuple[int, int], PairOutcome]) -> None:
        """Pairs without an edge, tried at ``T_j_k T_k_i`` through every third camera k with
        edges to both (repeated while new edges appear)."""
        n = len(cams)

        def rel(a: int, b: int) -> FloatArray | None:  # T_b_a
            o = outcomes[(min(a, b), max(a, b))]
            if o.edge is None:
                return None
            return o.edge.T_j_i if a < b else invert(o.edge.T_j_i)

        for _round in range(2):
            grown = False
            for (i, j), o in outcomes.items():
                if o.edge is not None or o.ambiguous:
                    continue
                vi, vj = cams[i].view, cams[j].view
                if not (vi.has_depth and vj.has_depth):
                    continue
                hyps = []
                for k in range(n):
                    if k in (i, j):
                        continue
                    a, b = rel(i, k), rel(k, j)
                    if a is not None and b is not None:
                        hyps.append(b @ a)
                if not hyps:
                    continue
                o.tried["chain"] = o.tried.get("chain", 0) + len(hyps)
                ranked = self._rank(vi, vj, hyps, 2)
                verdicts = [("chain", v) for v in self._verify(vi, vj, ranked)]
                before = o.reason
                self._decide(i, j, verdicts, o)
                if o.edge is not None:
                    grown = True
                elif not verdicts:
                    o.reason = before
            if not grown:
                break


def _has_features(c: _Camera) -> bool:
    return c.des is not None and len(c.des) > 0


def _components(n: int, edges: list[Edge]) -> list[int]:
    """Connected-component label of every camera under ``edges``."""
    label = list(range(n))

    def root(a: int) -> int:
        while label[a] != a:
            label[a] = label[label[a]]
            a = label[a]
        return a

    for e in edges:
        label[root(e.i)] = root(e.j)
    return [root(c) for c in range(n)]


def _close(T_a: FloatArray, T_b: FloatArray, rot_deg: float, trans_mm: float) -> bool:
    return rotation_error_deg(T_a, T_b) < rot_deg and translation_error_mm(T_a, T_b) < trans_mm


def _sigmas(cov: FloatArray) -> tuple[float, float]:
    """1-sigma (largest axis) rotation (deg) and translation (m) of a 6x6 [rot, trans] covariance."""
    if not np.all(np.isfinite(cov)):
        return float("nan"), float("nan")
    rot = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0))))
    trans = float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:]).max(), 0.0)))
    return rot, trans


def _unplaced_reason(
    c: int,
    n: int,
    ids: list[str],
    outcomes: dict[tuple[int, int], PairOutcome],
    cams: list[_Camera],
    unplaced: list[int],
) -> str:
    """One line on why camera ``c`` has no verified path to the reference."""
    if not cams[c].view.has_depth:
        if not _has_features(cams[c]):
            return "no depth and no image" if cams[c].view.gray is None else "no depth and no image features"
        return "no depth, and too few feature matches with any camera for a pose without it"
    mine = [(o, k) for (a, b), o in outcomes.items() if c in (a, b) for k in (b if a == c else a,)]
    linked = [k for o, k in mine if o.edge is not None]
    if linked:
        return (
            "its verified pairs (with " + ", ".join(ids[k] for k in linked) + ") reach no camera placed "
            "from the reference"
        )
    amb = [(o, k) for o, k in mine if o.ambiguous]
    if amb:
        o, k = amb[0]
        return f"with {ids[k]}: {o.reason}"
    dropped = [(o, k) for o, k in mine if o.reason.startswith("dropped")]
    if dropped:
        o, k = dropped[0]
        return f"its pair with {ids[k]} was {o.reason}"
    tried = [(o, k) for o, k in mine if o.reason.startswith("no hypothesis verified")]
    if tried:
        o, k = tried[0]
        return f"no verified pair; with {ids[k]}: {o.reason}"
    return "no verified pair: no source gave a hypothesis (no overlap with any other camera?)"


def _pose_graph(
    n: int, reference: int, edges: list[Edge]
) -> tuple[list[FloatArray], list[FloatArray | None], list[int], dict[int, str]]:
    """Maximum spanning tree from the reference for the start, then a robust pose graph:
    ``(T_ref_cam, covariances, unplaced cameras, source of the edge that placed each camera)``."""
    T: list[FloatArray | None] = [None] * n
    T[reference] = np.eye(4)
    placed_by: dict[int, str] = {reference: "reference"}
    remaining = sorted(edges, key=lambda e: -e.weight)
    grown = True
    while grown:
        grown = False
        for e in remaining:
            if (T[e.i] is None) == (T[e.j] is None):
                continue
            if T[e.i] is not None:
                Ti = T[e.i]
                assert Ti is not None
                T[e.j] = Ti @ invert(e.T_j_i)
                placed_by[e.j] = e.source
            else:
                Tj = T[e.j]
                assert Tj is not None
                T[e.i] = Tj @ e.T_j_i
                placed_by[e.i] = e.source
            grown = True
            break
    placed = [c for c in range(n) if T[c] is not None]
    unplaced = [c for c in range(n) if T[c] is None]
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(reference, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
    for e in edges:
        if T[e.i] is None or T[e.j] is None:
            continue
        sig = np.array([np.radians(e.sigma_rot_deg)] * 3 + [e.sigma_trans_m] * 3)
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sig))
        # between(j, i) measures T_ref_j^-1 T_ref_i = T_j_i
        graph.add(gtsam.BetweenFactorPose3(e.j, e.i, pose_from_matrix(e.T_j_i), noise))
    values = gtsam.Values()
    for c in placed:
        Tc = T[c]
        assert Tc is not None
        values.insert(c, pose_from_matrix(Tc))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    try:
        marg = gtsam.Marginals(graph, result)
        covs: list[FloatArray | None] = [
            np.asarray(marg.marginalCovariance(c)) if c in placed else None for c in range(n)
        ]
    except RuntimeError:
        covs = [None] * n
    out = [matrix_from_pose(result.atPose3(c)) if c in placed else np.eye(4) for c in range(n)]
    return out, covs, unplaced, {c: s for c, s in placed_by.items() if c in placed}
