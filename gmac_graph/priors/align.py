"""The metric scale of a non-metric prior against sensor depth (pose-set alignment itself lives in
:mod:`gmac_graph.alignment`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import invert
from gmac_graph.measure.planes import associate_pair, sample_sources
from gmac_graph.options import NoiseOptions
from gmac_graph.rig import RigBatch

FloatArray = NDArray[np.float64]


def rescale(poses: list[FloatArray], scale: float, reference: int) -> list[FloatArray]:
    """Scale every translation relative to the reference camera by ``scale``."""
    T_ref = invert(poses[reference])
    out = []
    for P in poses:
        Q = T_ref @ P
        Q[:3, 3] *= scale
        out.append(Q)
    return out


def metric_scale(
    batch: RigBatch,
    T_ref_cam: list[FloatArray],
    noise: NoiseOptions,
    lo: float = 0.05,
    hi: float = 20.0,
    source_points: int = 300,
    seed: int = 0,
) -> tuple[float, float]:
    """The scale that makes non-metric poses agree best with metric sensor depth: the share of
    points that land on the other cameras' depth within 3 sigmas, searched over a log grid in
    ``[lo, hi]`` then refined. Returns ``(scale, share at it)``; ``(nan, 0)`` without two cameras
    with depth."""
    rng = np.random.default_rng(seed)
    cams = [c for c, d in enumerate(batch.depths) if d is not None]
    if len(cams) < 2:
        return float("nan"), 0.0
    sources = {}
    for c in cams:
        stack = batch.depths[c]
        assert stack is not None
        sources[c] = sample_sources(stack.raw, batch.K[c], source_points, 3, noise, rng)

    def share(scale: float) -> float:
        T = rescale(T_ref_cam, scale, batch.reference)
        cand = inl = 0
        for i in cams:
            for j in cams:
                if i == j:
                    continue
                stack = batch.depths[j]
                assert stack is not None
                chk = associate_pair(
                    sources[i], invert(T[j]) @ T[i], stack.raw, batch.K[j], 3, noise, 0.5, 4.0, 3.0, 10, 1
                )
                cand += chk.candidates
                inl += chk.inliers
        # points that leave every other view count against a scale too (a share of all sources)
        total = sum(len(s.X) for s in sources.values()) * (len(cams) - 1)
        return inl / max(total, 1) + 1e-3 * cand / max(total, 1)

    grid = np.geomspace(lo, hi, 41)
    scores = [share(float(s)) for s in grid]
    k = int(np.argmax(scores))
    fine = np.geomspace(grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)], 21)
    fine_scores = [share(float(s)) for s in fine]
    m = int(np.argmax(fine_scores))
    return float(fine[m]), float(fine_scores[m])
