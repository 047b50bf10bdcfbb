"""The embedded default prior, which needs no weights: features, PnP, depth ICP, a pose graph.

1. SIFT (or ORB) keypoints on contrast-equalized images, matched per camera pair and frame with
   a ratio test (and optionally a mutual check).
2. Each pair's matches, lifted with sensor depth on one side, give a relative pose by EPnP inside
   RANSAC (OpenCV), then refined on the LM solver of ``solvePnPRansac``.
3. Where both cameras have depth, every candidate (the PnP pose in either direction and, for
   pairs whose matches are too few, the identity) is refined by point-to-plane ICP on the two
   depth maps (:func:`gmac_graph.planes.register_pair`) and kept only if the depths then agree
   (``min_share`` of the landing points within 3 sigmas). On weakly textured scenes (the TUM
   cabinet) few pairs survive the features, and this depth check both rejects wrong PnP poses
   and polishes right ones. A pair with no candidate, or none that agrees, adds no edge.
4. A robust pose graph in GTSAM (Huber between-factors, sigmas from each edge's inliers) over all
   accepted edges, initialized along a maximum spanning tree from the reference, gives every
   connected camera a pose and a marginal uncertainty. A camera with no accepted edge to the
   reference's component is left at the reference's pose with an infinite sigma and listed in
   ``stats["unplaced"]``: the GMAC refinement then has only its weak prior to start from there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.depth import DepthStack
from gmac_graph.geometry import (
    backproject,
    invert,
    matrix_from_pose,
    pose_from_matrix,
    project,
    rotation_error_deg,
    translation_error_mm,
)
from gmac_graph.options import NoiseOptions
from gmac_graph.planes import ICP_SCHEDULE, SourcePoints, register_pair, sample_sources
from gmac_graph.priors.base import PriorEstimate
from gmac_graph.solve import RigBatch, sigmas_from_cov

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FeaturesOptions:
    detector: str = "sift"  # "sift" or "orb"
    max_frames: int = 1  # frames of the batch used (the first ones): one capture is enough
    max_features: int = 2000
    contrast_threshold: float = 0.02  # SIFT: low, for weakly textured scenes
    ratio: float = 0.85
    mutual: bool = False
    pnp_reprojection_px: float = 6.0
    ransac_iterations: int = 500
    min_inliers: int = 8
    icp_points: int = 500  # per camera and frame
    min_share: float = 0.6  # depth agreement an edge needs after ICP
    min_candidates: int = 80  # landing points an edge needs after ICP
    try_identity: bool = False  # pairs without a PnP pose: ICP from the identity too (rarely
    # right: on plane-dominated scenes ICP settles where the big planes agree)
    min_ncc: float = 0.1  # band-passed image correlation an edge needs at its pose
    noise: NoiseOptions = field(default_factory=NoiseOptions)
    seed: int = 0


@dataclass
class Edge:
    i: int
    j: int
    T_j_i: FloatArray
    weight: float  # inlier count (for the spanning tree)
    sigma_rot_deg: float
    sigma_trans_m: float
    source: str  # "pnp", "pnp+icp" or "icp"


class FeaturesPrior:
    """``features``: see the module docstring."""

    name = "features"

    def __init__(self, options: FeaturesOptions | None = None) -> None:
        self.opt = options or FeaturesOptions()
        if self.opt.detector not in ("sift", "orb"):
            raise ValueError(f"detector: expected 'sift' or 'orb', got {self.opt.detector!r}")

    # ----- features -----------------------------------------------------------------------------

    def _detect(self, image: NDArray[np.uint8]) -> tuple[FloatArray, NDArray[Any] | None]:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        gray = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(gray)
        det: Any
        if self.opt.detector == "sift":
            sift = cv2.SIFT_create  # type: ignore[attr-defined]
            det = sift(nfeatures=self.opt.max_features, contrastThreshold=self.opt.contrast_threshold)
        else:
            det = cv2.ORB_create(nfeatures=self.opt.max_features)  # type: ignore[attr-defined]
        kp, des = det.detectAndCompute(gray, None)
        return np.array([k.pt for k in kp], dtype=np.float64).reshape(-1, 2), des

    def _match(self, da: NDArray[Any] | None, db: NDArray[Any] | None) -> NDArray[np.int64]:
        if da is None or db is None or len(da) < 2 or len(db) < 2:
            return np.zeros((0, 2), dtype=np.int64)
        norm = cv2.NORM_L2 if self.opt.detector == "sift" else cv2.NORM_HAMMING
        bf = cv2.BFMatcher(norm)
        fwd = {m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(da, db, k=2) if _passes(m, self.opt.ratio)}
        if self.opt.mutual:
            back = {
                m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(db, da, k=2) if _passes(m, self.opt.ratio)
            }
            fwd = {a: b for a, b in fwd.items() if back.get(b) == a}
        return np.array(sorted(fwd.items()), dtype=np.int64).reshape(-1, 2)

    def _pnp(
        self, batch: RigBatch, src: int, dst: int, uv_src: list[FloatArray], uv_dst: list[FloatArray]
    ) -> tuple[FloatArray, int] | None:
        """``T_dst_src`` from src's keypoints lifted with its depth (every frame pooled)."""
        stack = batch.depths[src]
        if stack is None:
            return None
        Xs, uvs = [], []
        for f, (us, ud) in enumerate(zip(uv_src, uv_dst, strict=True)):
            if not len(us):
                continue
            c = np.round(us).astype(np.int64)
            z = stack.raw[f, c[:, 1], c[:, 0]]
            ok = z > 0
            Xs.append(backproject(batch.K[src], us[ok], z[ok]))
            uvs.append(ud[ok])
        if not Xs:
            return None
        X, uv = np.concatenate(Xs), np.concatenate(uvs)
        if len(X) < max(self.opt.min_inliers, 6):
            return None
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X,
            uv,
            batch.K[dst],
            None,
            iterationsCount=self.opt.ransac_iterations,
            reprojectionError=self.opt.pnp_reprojection_px,
            confidence=0.999,
            flags=cv2.SOLVEPNP_EPNP,
        )
        n_inl = 0 if inl is None else len(inl)
        if not ok or n_inl < self.opt.min_inliers:
            return None
        idx = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[idx], uv[idx], batch.K[dst], None, rvec, tvec)
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        return T, n_inl

    # ----- the estimate -------------------------------------------------------------------------

    def _gray(self, batch: RigBatch, c: int) -> list[FloatArray] | None:
        if c not in self._gray_cache:
            imgs = batch.images[c]
            self._gray_cache[c] = None if imgs is None else [_band_pass(im) for im in imgs]
        return self._gray_cache[c]

    def _photometric(self, batch: RigBatch, i: int, j: int, src: SourcePoints, T_j_i: FloatArray) -> float:
        """Correlation of the images at i's points and where they land in j: near 1 when the
        pose is right, near 0 when depth agrees only because the surfaces are alike."""
        gi, gj = self._gray(batch, i), self._gray(batch, j)
        if gi is None or gj is None:
            return 1.0  # nothing to check with
        p = src.X @ T_j_i[:3, :3].T + T_j_i[:3, 3]
        uv = project(batch.K[j], np.where(p[:, 2:3] > 0.05, p, 1.0))
        H, W = gj[0].shape
        ok = (p[:, 2] > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        if ok.sum() < 30:
            return 0.0
        stack_j = batch.depths[j]
        assert stack_j is not None
        c = np.round(uv[ok]).astype(np.int64)
        z_j = stack_j.raw[src.frame[ok], c[:, 1], c[:, 0]]
        agree = np.abs(z_j - p[ok, 2]) < 3.0 * self.opt.noise.depth_sigma(p[ok, 2]) + 0.01
        if agree.sum() < 30:
            return 0.0
        ui = src.uv[ok][agree].astype(np.int64)
        f = src.frame[ok][agree]
        a = np.array([gi[ff][v, u] for ff, (u, v) in zip(f, ui, strict=True)])
        b = np.array([gj[ff][v, u] for ff, (u, v) in zip(f, c[agree], strict=True)])
        if a.std() < 1e-6 or b.std() < 1e-6:
            return 0.0
        return float(np.corrcoef(a, b)[0, 1])

    def estimate(self, batch: RigBatch) -> PriorEstimate:
        t0 = time.perf_counter()
        if batch.n_frames > self.opt.max_frames:
            batch = _first_frames(batch, self.opt.max_frames)
        self._gray_cache: dict[int, list[FloatArray] | None] = {}
        self.checked: list[dict[str, Any]] = []  # every candidate that passed the depth check
        n = len(batch.camera_ids)
        feats: list[list[tuple[FloatArray, NDArray[Any] | None]] | None] = []
        for imgs in batch.images:
            feats.append(None if imgs is None else [self._detect(im) for im in imgs])
        t_detect = time.perf_counter() - t0
        rng = np.random.default_rng(self.opt.seed)
        sources: list[SourcePoints | None] = []
        for c, stack in enumerate(batch.depths):
            sources.append(
                None
                if stack is None
                else sample_sources(stack.raw, batch.K[c], self.opt.icp_points, 3, self.opt.noise, rng)
            )
        edges: list[Edge] = []
        tried: dict[str, int] = {"pairs": 0, "pnp": 0, "icp_accepted": 0, "identity_accepted": 0}
        for i in range(n):
            for j in range(i + 1, n):
                tried["pairs"] += 1
                edge = self._pair(batch, feats, sources, i, j, tried)
                if edge is not None:
                    edges.append(edge)
        T, covs, unplaced = self._pose_graph(n, batch.reference, edges)
        sig = [sigmas_from_cov(c) if c is not None else (float("inf"), float("inf")) for c in covs]
        return PriorEstimate(
            T_ref_cam=T,
            sigma_rot_deg=[s[0] for s in sig],
            sigma_trans_m=[s[1] for s in sig],
            metric=True,
            stats={
                "edges": [
                    {
                        "pair": [batch.camera_ids[e.i], batch.camera_ids[e.j]],
                        "via": e.source,
                        "weight": e.weight,
                    }
                    for e in edges
                ],
                "unplaced": [batch.camera_ids[c] for c in unplaced],
                "tried": tried,
                "seconds_detect": t_detect,
                "seconds": time.perf_counter() - t0,
            },
        )

    def _pair(
        self,
        batch: RigBatch,
        feats: list[list[tuple[FloatArray, NDArray[Any] | None]] | None],
        sources: list[SourcePoints | None],
        i: int,
        j: int,
        tried: dict[str, int],
    ) -> Edge | None:
        """The best verified relative pose of pair (i, j), or None."""
        candidates: list[tuple[FloatArray, int, str]] = []  # (T_j_i, inliers, how)
        fi, fj = feats[i], feats[j]
        if fi is not None and fj is not None:
            uv_i, uv_j = [], []
            for f in range(batch.n_frames):
                m = self._match(fi[f][1], fj[f][1])
                uv_i.append(fi[f][0][m[:, 0]])
                uv_j.append(fj[f][0][m[:, 1]])
            fwd = self._pnp(batch, i, j, uv_i, uv_j)
            if fwd is not None:
                candidates.append((fwd[0], fwd[1], "pnp"))
            bwd = self._pnp(batch, j, i, uv_j, uv_i)
            if bwd is not None:
                candidates.append((invert(bwd[0]), bwd[1], "pnp"))
            tried["pnp"] += len(candidates)
        si, stack_j = sources[i], batch.depths[j]
        if si is None or stack_j is None:
            # no depth on both sides: the PnP pose as it is, trusted by its inlier count
            if not candidates:
                return None
            T, n_inl, how = max(candidates, key=lambda c: c[1])
            return Edge(i, j, T, float(n_inl), *_pnp_sigmas(n_inl), how)
        if self.opt.try_identity and not candidates:
            candidates.append((np.eye(4), 0, "icp"))
        # both directions usually agree: refine the second only when it is another pose
        if len(candidates) == 2 and _close(candidates[0][0], candidates[1][0]):
            candidates = [max(candidates, key=lambda c: c[1])]
        best: tuple[float, Edge] | None = None
        for T0, n_inl, how in candidates:
            schedule = ICP_SCHEDULE if how == "icp" else ICP_FROM_PNP
            reg = register_pair(si, stack_j.raw, batch.K[j], T0, self.opt.noise, schedule=schedule)
            if reg is None or reg.share < self.opt.min_share or reg.candidates < self.opt.min_candidates:
                continue
            ncc = self._photometric(batch, i, j, si, reg.T_j_i)
            self.checked.append(
                {
                    "pair": [batch.camera_ids[i], batch.camera_ids[j]],
                    "from": how,
                    "depth_share": round(reg.share, 3),
                    "ncc": round(ncc, 3),
                    "T_j_i": reg.T_j_i,
                }
            )
            if ncc < self.opt.min_ncc:
                continue
            score = ncc
            if best is None or score > best[0]:
                cov = np.asarray(np.linalg.inv(reg.H + 1e-9 * np.eye(6)), dtype=np.float64)
                rot, trans = sigmas_from_cov(cov)
                # ICP's formal sigma ignores bias and correlated noise: floor it
                edge = Edge(
                    i,
                    j,
                    reg.T_j_i,
                    float(max(n_inl, 1) + reg.share * reg.candidates / 10.0),
                    max(rot * 10.0, 0.2),
                    max(trans * 10.0, 0.01),
                    "pnp+icp" if how == "pnp" else "icp",
                )
                best = (score, edge)
        if best is None:
            return None
        tried["icp_accepted" if best[1].source == "pnp+icp" else "identity_accepted"] += 1
        return best[1]

    @staticmethod
    def _pose_graph(
        n: int, reference: int, edges: list[Edge]
    ) -> tuple[list[FloatArray], list[FloatArray | None], list[int]]:
        """Maximum spanning tree from the reference for the start, then a robust pose graph."""
        T: list[FloatArray | None] = [None] * n
        T[reference] = np.eye(4)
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
                else:
                    Tj = T[e.j]
                    assert Tj is not None
                    T[e.i] = Tj @ e.T_j_i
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
        return out, covs, unplaced


# a PnP pose is within a few centimetres: a short, narrow ICP
ICP_FROM_PNP: tuple[tuple[float, int], ...] = ((0.10, 4), (0.04, 4))


def _close(T_a: FloatArray, T_b: FloatArray) -> bool:
    return rotation_error_deg(T_a, T_b) < 0.5 and translation_error_mm(T_a, T_b) < 10.0


def _passes(m: Any, ratio: float) -> bool:
    return len(m) == 2 and m[0].distance < ratio * m[1].distance


def _pnp_sigmas(n_inliers: int) -> tuple[float, float]:
    """A PnP pose's sigma from its inlier count alone (about 1 deg / 5 cm at 30 inliers)."""
    k = np.sqrt(30.0 / max(n_inliers, 1))
    return float(1.0 * k), float(0.05 * k)


def _band_pass(image: NDArray[np.uint8]) -> FloatArray:
    """Texture at a few pixels' scale (a difference of Gaussians): shading and exposure drop out."""
    gray = (image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)).astype(np.float32)
    out: FloatArray = (cv2.GaussianBlur(gray, (0, 0), 1.0) - cv2.GaussianBlur(gray, (0, 0), 4.0)).astype(
        np.float64
    )
    return out


def _first_frames(batch: RigBatch, k: int) -> RigBatch:
    return RigBatch(
        camera_ids=batch.camera_ids,
        K=batch.K,
        reference=batch.reference,
        depths=[None if d is None else DepthStack(raw=d.raw[:k]) for d in batch.depths],
        images=[None if im is None else im[:k] for im in batch.images],
        n_frames=k,
    )
