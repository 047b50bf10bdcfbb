"""Shared pieces of the factors: Pose3 access, robust noise models, Jacobian helpers."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from itertools import pairwise
from typing import Any, Protocol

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
    est: gtsam.noiseModel.mEstimator.Base
    if kernel == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(k, scheme)
    elif kernel == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(k, scheme)
    elif kernel == "none":
        return base
    else:
        raise ValueError(f"kernel: expected 'huber', 'cauchy' or 'none', got {kernel!r}")
    return gtsam.noiseModel.Robust.Create(est, base)


def _cross_then(a: FloatArray, b: FloatArray, rest: FloatArray) -> FloatArray:
    """``[a x b, rest]`` over the last axis (broadcasting), written into one (..., 6) array: no
    stacked or concatenated temporaries (this runs in every factor callback)."""
    shape = a.shape if a.shape == b.shape == rest.shape else np.broadcast(a, b, rest).shape
    out = np.empty((*shape[:-1], 6))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    out[..., 3:] = rest
    return out


def source_jacobian(X: FloatArray, g_X: FloatArray) -> FloatArray:
    """d r / d xi_a for a point X of camera a moved by ``T_b^-1 T_a``, given g_X = d r / d X
    (..., 3): [X x g_X, g_X] (right perturbation ``T_a Exp(xi)``; tangent [rot, trans])."""
    return _cross_then(X, g_X, g_X)


def target_jacobian(p: FloatArray, g_p: FloatArray) -> FloatArray:
    """d r / d xi_b for p = T_b^-1 T_a X, given g_p = d r / d p (..., 3): [g_p x p, -g_p]."""
    return _cross_then(g_p, p, -g_p)


def relative_rotation(
    R_ref_a: FloatArray, t_ref_a: FloatArray, R_ref_b: FloatArray, t_ref_b: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(R_b_a, t_b_a) of ``T_b_a = T_ref_b^-1 T_ref_a``."""
    R_b_a = R_ref_b.T @ R_ref_a
    t_b_a = R_ref_b.T @ (t_ref_a - t_ref_b)
    return R_b_a, t_b_a


class PairResidual(Protocol):
    """What a two-pose residual returns: whitened rows and, when asked, both Jacobians."""

    r: FloatArray
    J_i: FloatArray | None
    J_j: FloatArray | None


PairResidualFn = Callable[[FloatArray, FloatArray, FloatArray, FloatArray, Any, bool], PairResidual]


def _pair_error(
    residual: PairResidualFn,
    key_i: int,
    key_j: int,
    m: Any,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[FloatArray] | None,
) -> FloatArray:
    R_i, t_i = pose_parts(values, key_i)
    R_j, t_j = pose_parts(values, key_j)
    res = residual(R_i, t_i, R_j, t_j, m, H is not None)
    if H is not None:
        assert res.J_i is not None and res.J_j is not None
        H[0] = res.J_i
        H[1] = res.J_j
    return res.r


def pair_factor(
    residual: PairResidualFn, key_i: int, key_j: int, m: Any, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """Bind a pure two-pose residual ``residual(R_i, t_i, R_j, t_j, m, want_jacobians)`` and its
    measurement to keys (i, j) as one ``CustomFactor``."""
    return gtsam.CustomFactor(noise, [key_i, key_j], partial(_pair_error, residual, key_i, key_j, m))


def fill_grouped(
    H: list[FloatArray], J_target: FloatArray, J_source: FloatArray, source: NDArray[np.int64], n_sources: int
) -> None:
    """Jacobians of a grouped factor (keys: the target, then its sources): each source's block
    holds the rows of its own points and zeros elsewhere."""
    fill_blocks(H, J_target, J_source, source_blocks(source, n_sources))


Blocks = list[slice | NDArray[np.int64]]


def source_blocks(source: NDArray[np.int64], n_sources: int) -> Blocks:
    """Each source's rows of a grouped factor, as a slice where they are contiguous (as
    :func:`gmac_graph.measure.association.row_factors` lays them out) or else as indices: computed
    once per factor, not on every linearization."""
    out: Blocks = []
    for n in range(n_sources):
        idx = np.flatnonzero(source == n)
        contiguous = len(idx) > 0 and idx[-1] - idx[0] + 1 == len(idx)
        out.append(slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx)
    return out


def fill_blocks(H: list[FloatArray], J_target: FloatArray, J_source: FloatArray, blocks: Blocks) -> None:
    """:func:`fill_grouped` with the sources' rows given by :func:`source_blocks`: a single source
    takes the Jacobian as it is; otherwise each block is zeros with its own rows copied in."""
    H[0] = J_target
    if len(blocks) == 1 and isinstance(blocks[0], slice) and blocks[0] == slice(0, len(J_source)):
        H[1] = J_source
        return
    for n, rows in enumerate(blocks):
        block = np.zeros_like(J_source)
        block[rows] = J_source[rows]
        H[n + 1] = block


class GroupedMeasurement(Protocol):
    """Rows landing in one target camera from several sources: each row's source index and its
    point in that source's axes."""

    @property
    def source(self) -> NDArray[np.int64]: ...

    @property
    def X(self) -> FloatArray: ...


GroupedResidualFn = Callable[
    [list[tuple[FloatArray, FloatArray]], tuple[FloatArray, FloatArray], Any, bool],
    tuple[FloatArray, FloatArray | None, FloatArray | None],
]


class RowRotations:
    """Each row's ``R_j_i`` of a grouped factor, kept as one rotation per run of rows from the same
    source (rows come grouped by source, as :func:`gmac_graph.measure.association.row_factors`
    lays them out), not as an (N, 3, 3) gather: the callbacks apply it to (N, 3) arrays run by run."""

    __slots__ = ("R", "runs")

    def __init__(self, R: list[FloatArray], runs: list[tuple[int, int, int]]) -> None:
        self.R = R  # per source, R_j_i
        self.runs = runs  # (source, first row, end row)

    def apply(self, X: FloatArray, t: list[FloatArray]) -> FloatArray:
        """``R_j_i X + t_j_i`` of each row's point ``X`` (N, 3), ``t`` per source."""
        out = np.empty_like(X)
        for s, a, b in self.runs:
            np.matmul(X[a:b], self.R[s].T, out=out[a:b])
            out[a:b] += t[s]
        return out

    def pull(self, g: FloatArray) -> FloatArray:
        """``g R_j_i`` of each row's row vector ``g`` (N, 3): a gradient taken back to its source."""
        out = np.empty_like(g)
        for s, a, b in self.runs:
            np.matmul(g[a:b], self.R[s], out=out[a:b])
        return out


def source_runs(source: NDArray[np.int64]) -> list[tuple[int, int, int]]:
    """``(source, first row, end row)`` of each run of equal entries of ``source``."""
    if not len(source):
        return []
    cut = [0, *(np.flatnonzero(source[1:] != source[:-1]) + 1).tolist(), len(source)]
    return [(int(source[a]), a, b) for a, b in pairwise(cut)]


def grouped_points(
    sources: list[tuple[FloatArray, FloatArray]], target: tuple[FloatArray, FloatArray], m: GroupedMeasurement
) -> tuple[RowRotations, FloatArray]:
    """Each row's ``R_j_i`` (:class:`RowRotations`) and its point moved into the target, ``p_j``
    (N, 3), for ``T_ref_*`` given as (R, t) of every source and of the target."""
    R_j, t_j = target
    R_jT = R_j.T
    R_ji = [R_jT @ R_i for R_i, _ in sources]
    t_ji = [R_jT @ (t_i - t_j) for _, t_i in sources]
    rot = RowRotations(R_ji, source_runs(m.source))
    return rot, rot.apply(m.X, t_ji)


class LastEvaluation:
    """One factor's last callback: the values of its variables and what it returned there.

    GTSAM's iSAM2 linearizes every factor of the graph again whenever an update's affected
    variables cover most of them (its batch step, ``recalculateBatch``: above 65 % of the
    variables), at the linearization point, which moves only for the variables it relinearizes.
    The stream's summary touches every camera, so every update took that step: each new factor
    was linearized twice and the window's older ones once more, at unchanged values (18 plane
    and 18 photometric callbacks per 6-camera batch instead of 6 and 6). A callback at the same
    values as the last one returns what it returned then (the same arrays: bitwise the same)."""

    __slots__ = ("H", "at", "r")

    def __init__(self) -> None:
        self.at: bytes | None = None
        self.r: FloatArray | None = None
        self.H: list[FloatArray] | None = None

    def recall(self, at: bytes, H: Any) -> FloatArray | None:
        """The residual (and, when ``H`` asks for them, the Jacobians written into it) of the last
        evaluation where it was at ``at`` (and had Jacobians); None otherwise."""
        if at != self.at or self.r is None or (H is not None and self.H is None):
            return None
        if H is not None:
            assert self.H is not None
            for k, block in enumerate(self.H):
                H[k] = block
        return self.r

    def keep(self, at: bytes, r: FloatArray, blocks: list[FloatArray] | None, H: Any) -> FloatArray:
        """Remember this evaluation (``blocks``: its Jacobians, None when none were asked for; a
        Jacobian-free one keeps those of the last where it was at the same values) and write the
        Jacobians into ``H``; returns ``r``."""
        if blocks is not None:
            for k, block in enumerate(blocks):
                H[k] = block
        same = at == self.at
        self.H = blocks if blocks is not None else (self.H if same else None)
        self.at, self.r = at, r
        return r


def values_at(*arrays: FloatArray) -> bytes:
    """The values a callback reads, as one key for :class:`LastEvaluation`."""
    return b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes() for a in arrays)


def _grouped_error(
    residual: GroupedResidualFn,
    key_j: int,
    source_keys: list[int],
    m: GroupedMeasurement,
    blocks: Blocks,
    last: LastEvaluation,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[FloatArray] | None,
) -> FloatArray:
    sources = [pose_parts(values, k) for k in source_keys]
    target = pose_parts(values, key_j)
    at = values_at(*target, *(x for pose in sources for x in pose))
    known = last.recall(at, H)
    if known is not None:
        return known
    r, J_s, J_t = residual(sources, target, m, H is not None)
    out: list[FloatArray] | None = None
    if H is not None:
        assert J_s is not None and J_t is not None
        out = [J_t] * (len(source_keys) + 1)
        fill_blocks(out, J_t, J_s, blocks)
    return last.keep(at, r, out, H)


def grouped_factor(
    residual: GroupedResidualFn,
    key_j: int,
    source_keys: list[int],
    m: GroupedMeasurement,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """Bind a grouped residual ``residual(sources, target, m, want_jacobians)`` (every row landing
    in camera j, from several sources) to keys (j, then the sources) as one ``CustomFactor``."""
    if len(set([key_j, *source_keys])) != len(source_keys) + 1:
        raise ValueError("grouped factor: the target and source keys must be distinct")
    blocks = source_blocks(np.asarray(m.source), len(source_keys))
    return gtsam.CustomFactor(
        noise,
        [key_j, *source_keys],
        partial(_grouped_error, residual, key_j, list(source_keys), m, blocks, LastEvaluation()),
    )
