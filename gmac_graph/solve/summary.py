"""The stream's running summary: how old batches' information is forgotten before each merge.

Each camera may drift by a random walk between batches; down-weighting the summary accordingly
bounds its information (its steady state holds about ``sigma_batch / q`` batches), follows a slow
drift, and stops the marginals shrinking where the data stop adding."""

from __future__ import annotations

import gtsam
import numpy as np


def forget(h: gtsam.HessianFactor, rot_deg: float, trans_m: float) -> gtsam.GaussianFactor:
    """``h`` after one batch of a random walk of ``rot_deg`` / ``trans_m`` (1 sigma) per camera:
    its information ``H`` becomes ``(H^-1 + Q)^-1 = H - H (H + Q^-1)^-1 H`` (Woodbury; no inverse
    of the gauge-free, singular ``H``) and its linear term ``g - H (H + Q^-1)^-1 g`` (the same mean)."""
    q = np.array([np.radians(rot_deg)] * 3 + [trans_m] * 3)
    if not np.all(q > 0):
        return h
    keys = list(h.keys())
    H = np.asarray(h.information())
    g = np.asarray(h.linearTerm()).reshape(-1)
    f = float(h.constantTerm())
    Q_inv = np.diag(np.tile(1.0 / q**2, len(keys)))
    M = np.linalg.solve(H + Q_inv, np.column_stack([H, g]))
    H_new = H - H @ M[:, :-1]
    H_new = 0.5 * (H_new + H_new.T)
    g_new = g - H @ M[:, -1]
    parts = gtsam.GaussianFactorGraph()
    zero6, zero_v = np.zeros((6, 6)), np.zeros(6)
    for a, ka in enumerate(keys):
        sa = slice(6 * a, 6 * a + 6)
        parts.add(gtsam.HessianFactor(ka, H_new[sa, sa], g_new[sa], f if a == 0 else 0.0))
        for b in range(a + 1, len(keys)):
            sb = slice(6 * b, 6 * b + 6)
            if np.any(H_new[sa, sb]):
                parts.add(gtsam.HessianFactor(ka, keys[b], zero6, H_new[sa, sb], zero_v, zero6, zero_v, 0.0))
    return gtsam.HessianFactor(parts)
