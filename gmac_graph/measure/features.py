"""Image features for the keypoint factor: ORB keypoints, mutual ratio-test matching, and a
PnP-RANSAC check of each pair's matches against the lifted 3-D points (independent of any pose
estimate, so a wrong prior cannot select wrong matches)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import backproject
from gmac_graph.measure.parallel import map_ordered
from gmac_graph.measure.planes import clean_surface, fit_planes
from gmac_graph.options import NoiseOptions
from gmac_graph.rig import RigBatch

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Features:
    uv: FloatArray  # (N, 2) pixel positions
    descriptors: NDArray[np.uint8] | None  # (N, 32) ORB descriptors


def detect(image_bgr: NDArray[np.uint8], max_features: int, fast_threshold: int = 6) -> Features:
    """ORB keypoints of one image."""
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    orb = cv2.ORB_create(nfeatures=max_features, fastThreshold=fast_threshold)  # type: ignore[attr-defined]
    kps, desc = orb.detectAndCompute(gray, None)
    # the keypoints' float32 positions in one call (not a Python loop over 600 KeyPoint objects)
    pts = cv2.KeyPoint_convert(kps) if kps else np.zeros((0, 2))  # type: ignore[attr-defined]
    uv = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    return Features(uv=uv, descriptors=desc)


class FeatureCache:
    """ORB features of the images already detected, by image object, for a caller that matches the
    same captures in several pairs (a moving rig's odometry matches each capture with the step
    before and the step after, and again across time): each image is detected once. It holds the
    images it has seen, so an entry cannot outlive its image."""

    def __init__(self) -> None:
        self._seen: dict[tuple[int, int], tuple[NDArray[np.uint8], Features]] = {}

    def detect(self, image_bgr: NDArray[np.uint8], max_features: int) -> Features:
        key = (id(image_bgr), max_features)
        hit = self._seen.get(key)
        if hit is not None and hit[0] is image_bgr:
            return hit[1]
        out = detect(image_bgr, max_features)
        self._seen[key] = (image_bgr, out)
        return out


def match(a: Features, b: Features, ratio: float = 0.85) -> NDArray[np.int64]:
    """Index pairs (M, 2): nearest neighbours a -> b that pass Lowe's ratio test, one per b
    (outliers left are removed geometrically by :func:`pnp_inliers`)."""
    if a.descriptors is None or b.descriptors is None or len(a.uv) < 2 or len(b.uv) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    # BFMatcher.knnMatch's own search (cv2.batchDistance), without a DMatch object per query
    dist, nidx = cv2.batchDistance(a.descriptors, b.descriptors, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    q = np.flatnonzero((nidx[:, 1] >= 0) & (dist[:, 0] < ratio * dist[:, 1].astype(np.float64)))
    j, d = nidx[q, 0].astype(np.int64), dist[q, 0]
    # per b its nearest a (the first of equal distances), in the order the b were first reached
    order = np.lexsort((q, d, j))
    best = order[np.r_[True, j[order][1:] != j[order][:-1]]] if len(order) else order
    uj, first_seen = np.unique(j, return_index=True)
    by_first = np.argsort(first_seen)
    return np.stack([q[best][by_first], uj[by_first]], axis=1).astype(np.int64).reshape(-1, 2)


def pnp_inliers(
    X_i: FloatArray, uv_j: FloatArray, K_j: FloatArray, threshold_px: float = 3.0
) -> NDArray[np.bool_]:
    """Matches consistent with one rigid motion (PnP with RANSAC on points of i and pixels of j)."""
    mask = np.zeros(len(X_i), dtype=bool)
    if len(X_i) < 6:
        return mask
    ok, _rvec, _tvec, inl = cv2.solvePnPRansac(
        X_i.astype(np.float64),
        uv_j.astype(np.float64),
        K_j,
        None,
        iterationsCount=100,
        reprojectionError=threshold_px,
        confidence=0.999,
        flags=cv2.SOLVEPNP_EPNP,
    )
    if ok and inl is not None:
        mask[np.asarray(inl, dtype=np.intp).reshape(-1)] = True
    return mask


@dataclass
class KeypointPair:
    """Matches of an ordered pair (i, j): keypoints of i lifted with i's depth, and where j saw them."""

    X_i: FloatArray  # (N, 3)
    uv_j: FloatArray  # (N, 2)


def lift_keypoints(
    depth: FloatArray, K: FloatArray, frame: int, uv: FloatArray, noise: NoiseOptions, radius: int = 3
) -> tuple[NDArray[np.bool_], FloatArray]:
    """Lift pixels ``uv`` (N, 2) of ``depth[frame]`` (F, H, W) with the local plane around each:
    ``(good, X)``; a corner on a silhouette has no single depth, so only keypoints on clean
    surfaces are good."""
    centre = np.round(uv).astype(np.int64)
    fit = fit_planes(depth, np.full(len(uv), frame, dtype=np.int64), centre, radius)
    good = clean_surface(fit, float(K[0, 0]), noise)
    z = fit.a + np.einsum("nk,nk->n", fit.slope, uv - centre)
    return good & (z > 0), backproject(K, uv, np.where(z > 0, z, 1.0))


Lifted = dict[int, tuple[NDArray[np.bool_], FloatArray]]  # per camera of a pair: (good, X)


def _pair_matches(
    batch: RigBatch, feats: list[list[Features] | None], a: int, b: int, noise: NoiseOptions
) -> list[tuple[dict[int, FloatArray], Lifted, NDArray[np.bool_]]]:
    """Unordered pair (a, b): per frame with matches, the matched pixels per camera, the matches
    lifted with each camera's depth, and which of them PnP keeps. Each frame has its own PnP: one
    over both frames' matches would find one motion more often wrong, as a frame of few good
    matches dilutes the other's consensus (measured: 3 of a 6-camera rig's 12 matched pairs
    lost)."""
    fa, fb = feats[a], feats[b]
    if fa is None or fb is None:
        return []
    out = []
    for f in range(batch.n_frames):
        idx = match(fa[f], fb[f])
        if len(idx) < 6:
            continue
        uv = {a: fa[f].uv[idx[:, 0]], b: fb[f].uv[idx[:, 1]]}
        lift: Lifted = {}
        for cam in (a, b):
            stack = batch.depths[cam]
            if stack is not None:
                lift[cam] = lift_keypoints(stack.raw, batch.K[cam], f, uv[cam], noise)
        if not lift:
            continue
        src = a if a in lift else b
        dst = b if src == a else a
        good_src, X_src = lift[src]
        inl = np.zeros(len(idx), dtype=bool)
        inl[good_src] = pnp_inliers(X_src[good_src], uv[dst][good_src], batch.K[dst])
        out.append((uv, lift, inl))
    return out


def match_keypoints(
    batch: RigBatch,
    max_keypoints: int,
    min_matches: int,
    noise: NoiseOptions,
    pairs: list[tuple[int, int]] | None = None,
    cache: FeatureCache | None = None,
    workers: int = 1,
) -> dict[tuple[int, int], KeypointPair]:
    """Per ordered pair (i, j): keypoints of i lifted with i's depth and their matches in j, over
    all frames, kept only where PnP-RANSAC agrees (at least ``min_matches``). Images are matched
    once per unordered pair (``pairs``, a < b; default all) and frame; both directions share the
    geometric check. Only the cameras of those pairs are detected (``cache``: features detected
    before, kept for the next call).

    ``workers`` > 1: the images are detected, and the pairs matched, in that many threads (ORB,
    the descriptor search and PnP are OpenCV's and release the GIL; each task's result is
    deterministic, PnP's RANSAC seeding its own generator per call), gathered in order: the same
    result as one thread."""
    n = len(batch.camera_ids)
    todo = pairs if pairs is not None else [(a, b) for a in range(n) for b in range(a + 1, n)]
    find = cache.detect if cache is not None else detect
    wanted = {c for p in todo for c in p}
    images = [im for c, ims in enumerate(batch.images) if ims is not None and c in wanted for im in ims]
    found = iter(map_ordered(lambda im: find(im, max_keypoints), images, workers))
    feats: list[list[Features] | None] = [
        None if ims is None or c not in wanted else [next(found) for _ in ims]
        for c, ims in enumerate(batch.images)
    ]
    matched = map_ordered(lambda p: _pair_matches(batch, feats, p[0], p[1], noise), todo, workers)
    lifted: dict[tuple[int, int], tuple[list[FloatArray], list[FloatArray]]] = {}
    for (a, b), frames in zip(todo, matched, strict=True):
        for uv, lift, inl in frames:
            for i, j in ((a, b), (b, a)):
                if i not in lift:
                    continue
                good_i, X_i = lift[i]
                keep = inl & good_i
                Xs, uvs = lifted.setdefault((i, j), ([], []))
                Xs.append(X_i[keep])
                uvs.append(uv[j][keep])
    out: dict[tuple[int, int], KeypointPair] = {}
    for key, (Xs, uvs) in lifted.items():
        if sum(len(x) for x in Xs) >= min_matches:
            out[key] = KeypointPair(X_i=np.concatenate(Xs), uv_j=np.concatenate(uvs))
    return out
