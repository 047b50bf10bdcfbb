"""Image features for the keypoint factor: ORB keypoints, mutual ratio-test matching, and a
PnP-RANSAC check of each pair's matches against the lifted 3-D points (independent of any pose
estimate, so a wrong prior cannot select wrong matches)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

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
    uv = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
    return Features(uv=uv, descriptors=desc)


def match(a: Features, b: Features, ratio: float = 0.85) -> NDArray[np.int64]:
    """Index pairs (M, 2): nearest neighbours a -> b that pass Lowe's ratio test, one per b
    (outliers left are removed geometrically by :func:`pnp_inliers`)."""
    if a.descriptors is None or b.descriptors is None or len(a.uv) < 2 or len(b.uv) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    best: dict[int, tuple[float, int]] = {}
    for pair in cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a.descriptors, b.descriptors, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            j = pair[0].trainIdx
            if j not in best or pair[0].distance < best[j][0]:
                best[j] = (pair[0].distance, pair[0].queryIdx)
    pairs = [(i, j) for j, (_d, i) in best.items()]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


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
        mask[inl.reshape(-1)] = True
    return mask
