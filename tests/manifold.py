"""Shared helper: analytic Jacobians against central differences on the Pose3 manifold."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gtsam
import numpy as np


def numerical_jacobians(
    f: Callable[[list[gtsam.Pose3]], np.ndarray], poses: Sequence[gtsam.Pose3], eps: float = 1e-7
) -> list[np.ndarray]:
    """d f / d xi_k for each pose k, perturbing ``T_k Exp(xi)`` (GTSAM's right perturbation)."""
    out = []
    for k in range(len(poses)):
        cols = []
        for d in range(6):
            xi = np.zeros(6)
            xi[d] = eps
            plus = list(poses)
            minus = list(poses)
            plus[k] = poses[k].compose(gtsam.Pose3.Expmap(xi))
            minus[k] = poses[k].compose(gtsam.Pose3.Expmap(-xi))
            cols.append((f(plus) - f(minus)) / (2 * eps))
        out.append(np.stack(cols, axis=1))
    return out


def check_factor_jacobians(
    factor: gtsam.CustomFactor,
    keys: Sequence[int],
    poses: Sequence[gtsam.Pose3],
    rtol: float = 1e-5,
    atol: float = 1e-6,
) -> list[np.ndarray]:
    """Check a CustomFactor's whitened Jacobians (through GTSAM's own linearize) against central
    differences of its unwhitened error vector; returns the analytic Jacobians."""

    def values_of(ps: Sequence[gtsam.Pose3]) -> gtsam.Values:
        v = gtsam.Values()
        for key, p in zip(keys, ps, strict=True):
            v.insert(key, p)
        return v

    def err(ps: list[gtsam.Pose3]) -> np.ndarray:
        return np.asarray(factor.unwhitenedError(values_of(ps)))

    num = numerical_jacobians(err, poses)
    jf = factor.linearize(values_of(poses))
    A, _b = jf.jacobian()
    ana = [A[:, 6 * k : 6 * (k + 1)] for k in range(len(keys))]
    for k, (a, n) in enumerate(zip(ana, num, strict=True)):
        assert a.shape == n.shape, f"key {k}: shape {a.shape} != {n.shape}"
        np.testing.assert_allclose(a, n, rtol=rtol, atol=atol, err_msg=f"Jacobian of key {k}")
    return ana
