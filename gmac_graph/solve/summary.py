"""The stream's running summary: how old batches' information is forgotten before each merge.

Each camera may drift by a random walk between batches; down-weighting the summary accordingly
bounds its information (its steady state holds about ``sigma_batch / q`` batches), follows a slow
drift, and stops the marginals shrinking where the data stop adding."""

from __future__ import annotations

import gtsam
import numpy as np

from gmac_graph.factors.depth_gain import is_gain_key

# a depth sensor's gain and offset drift far slower than a pose may: per batch, 1 sigma
GAIN_WALK = (1e-4, 1e-4)


def forget(h: gtsam.HessianFactor, rot_deg: float, trans_m: float) -> gtsam.GaussianFactor:
    """``h`` after one batch of a random walk of ``rot_deg`` / ``trans_m`` (1 sigma) per camera
    (and :data:`GAIN_WALK` per depth gain and offset): its information ``H`` becomes
    ``(H^-1 + Q)^-1 = H - H (H + Q^-1)^-1 H`` (Woodbury; no inverse of the gauge-free, singular
    ``H``) and its linear term ``g - H (H + Q^-1)^-1 g`` (the same mean)."""
    q = np.array([np.radians(rot_deg)] * 3 + [trans_m] * 3)
    if not np.all(q > 0):
        return h
    keys = list(h.keys())
    if not keys:  # a summary of batches that bound no variable (images without depth)
        return h
    dims = [2 if is_gain_key(k) else 6 for k in keys]
    H = np.asarray(h.information())
    g = np.asarray(h.linearTerm()).reshape(-1)
    f = float(h.constantTerm())
    Q_inv = np.diag(np.concatenate([1.0 / np.asarray(GAIN_WALK if d == 2 else q) ** 2 for d in dims]))
    M = np.linalg.solve(H + Q_inv, np.column_stack([H, g]))
    H_new = H - H @ M[:, :-1]
    H_new = 0.5 * (H_new + H_new.T)
    g_new = g - H @ M[:, -1]
    parts = gtsam.GaussianFactorGraph()
    start = np.cumsum([0, *dims])
    for a, ka in enumerate(keys):
        sa = slice(start[a], start[a + 1])
        parts.add(gtsam.HessianFactor(ka, H_new[sa, sa], g_new[sa], f if a == 0 else 0.0))
        for b in range(a + 1, len(keys)):
            sb = slice(start[b], start[b + 1])
            if np.any(H_new[sa, sb]):
                za, zb = np.zeros((dims[a], dims[a])), np.zeros((dims[b], dims[b]))
                parts.add(
                    gtsam.HessianFactor(
                        ka, keys[b], za, H_new[sa, sb], np.zeros(dims[a]), zb, np.zeros(dims[b]), 0.0
                    )
                )
    return gtsam.HessianFactor(parts)
