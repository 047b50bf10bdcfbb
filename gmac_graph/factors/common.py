"""Shared pieces of the factors: Pose3 access, robust noise models, Jacobian helpers."""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def pose_parts(values: gtsam.Values, key: int) -> tuple[FloatArray, FloatArray]:
    """(R, t) of the ``T_ref_cam`` stored under ``key``."""
    T = values.atPose3(key)
    return np.asarray(T.rotation().matrix()), np.asarray(T.translation())


def robust_unit(dim: int, kernel: str, k: float) -> gtsam.noiseModel.Base:
    """A unit-sigma model of ``dim`` rows (residuals come whitened) under a per-row robust kernel."""
    base = gtsam.noiseModel.Unit.Create(dim)
    scheme = gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar
    if kernel == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(k, scheme)
    elif kernel == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(k, scheme)
    elif kernel == "none":
        return base
    else:
        raise ValueError(f"kernel: expected 'huber', 'cauchy' or 'none', got {kernel!r}")
    return gtsam.noiseModel.Robust.Create(est, base)


def source_jacobian(X: FloatArray, g_X: FloatArray) -> FloatArray:
    """d r / d xi_a for a point X of camera a moved by ``T_b^-1 T_a``, given g_X = d r / d X
    (..., 3): [X x g_X, g_X] (right perturbation ``T_a Exp(xi)``; tangent [rot, trans])."""
    return np.concatenate([np.cross(X, g_X), g_X], axis=-1)


def target_jacobian(p: FloatArray, g_p: FloatArray) -> FloatArray:
    """d r / d xi_b for p = T_b^-1 T_a X, given g_p = d r / d p (..., 3): [g_p x p, -g_p]."""
    return np.concatenate([np.cross(g_p, p), -g_p], axis=-1)


def relative_rotation(R_ref_a: FloatArray, t_ref_a: FloatArray, R_ref_b: FloatArray, t_ref_b: FloatArray) -> tuple[
    FloatArray, FloatArray
]:
    """(R_b_a, t_b_a) of ``T_b_a = T_ref_b^-1 T_ref_a``."""
    R_b_a = R_ref_b.T @ R_ref_a
    t_b_a = R_ref_b.T @ (t_ref_a - t_ref_b)
    return R_b_a, t_b_a
