"""The association step shared by the batch solve and the stream engine.

At one estimate, for every camera i, the cameras it sees most of (covisibility, bounded per camera
so that the cost grows with the cameras and not with their pairs) are chosen; i's sampled points
are associated with each chosen target's depth (:func:`gmac_graph.measure.planes.associate_pair`) and,
where both have images, with its band-passed image (:mod:`gmac_graph.measure.photometric`). The result is
a set of frozen measurement rows (:class:`Rows`): which rows count is decided here and nowhere
else, until the next association. :func:`row_factors` turns rows into GTSAM factors, for both the
batch solve and the engine (which stores the rows per batch and replays them).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.depth_gain import FieldBasis, FieldRows, correct_points, gained_factor
from gmac_graph.factors.photo import PhotoMeasurement, photo_factor
from gmac_graph.factors.plane import PlaneMeasurement, plane_factor
from gmac_graph.geometry import invert, project
from gmac_graph.measure.pair_graph import reinforce
from gmac_graph.measure.photometric import BandImages, PhotoPoints, associate_photo, band_pass
from gmac_graph.measure.planes import PairCheck, PlaneCache, SourcePoints, associate_pair, sample_sources
from gmac_graph.options import AssociationOptions, NoiseOptions
from gmac_graph.rig import RigBatch

FloatArray = NDArray[np.float64]
Pair = tuple[int, int]


@dataclass
class Measured:
    """A batch prepared once: sampled source points per camera, and its images, band-passed on
    first use (the stream needs only the fine band)."""

    sources: list[SourcePoints | None]
    images: list[list[NDArray[np.uint8]] | None]
    opts: AssociationOptions
    planes: list[PlaneCache | None]  # each camera's plane fits, kept between associations
    _bands: dict[tuple[str, int], BandImages | None] = field(default_factory=dict)

    def band(self, which: str, c: int) -> BandImages | None:
        """Camera ``c``'s ``"fine"`` or ``"coarse"`` band-passed frames (None without images)."""
        key = (which, c)
        if key not in self._bands:
            imgs = self.images[c]
            sigmas = self.opts.photo_band if which == "fine" else self.opts.photo_band_coarse
            self._bands[key] = band_pass(imgs, sigmas) if imgs is not None and self.opts.photo else None
        return self._bands[key]

    def release(self, which: str) -> None:
        """Let go of every camera's ``which`` band-passed frames (passed again if used again): a
        solve done with a band frees its images (value and gradients, 7.4 MB a camera at 640x480
        x 2 frames) for what it allocates next, instead of growing into fresh pages."""
        for key in [k for k in self._bands if k[0] == which]:
            del self._bands[key]


def prepare(
    batch: RigBatch, opts: AssociationOptions, noise: NoiseOptions, rng: np.random.Generator
) -> Measured:
    """Sample every camera's source points (local planes); its images are band-passed when first used."""
    sources: list[SourcePoints | None] = []
    for c, stack in enumerate(batch.depths):
        if stack is None:
            sources.append(None)
            continue
        s = sample_sources(
            stack.raw, batch.K[c], opts.source_points, opts.radius_px, noise, rng, normal_space=True
        )
        sources.append(s if len(s.X) >= opts.min_pair_points else None)
    planes = [None if st is None else PlaneCache(st.raw, opts.radius_px) for st in batch.depths]
    return Measured(sources=sources, images=list(batch.images), opts=opts, planes=planes)


def covisibility(
    batch: RigBatch,
    m: Measured,
    T: list[FloatArray],
    opts: AssociationOptions,
    probe: int = 96,
    candidates: Iterable[Pair] | None = None,
) -> dict[Pair, float]:
    """Share of a probe of i's points that land in front of j, inside its image, on valid depth
    within the gate: a cheap overlap estimate for every ordered pair (or for the ordered pairs
    ``candidates``)."""
    out: dict[Pair, float] = {}
    n = len(batch.camera_ids)
    todo = (
        [(i, j) for i in range(n) for j in range(n) if i != j]
        if candidates is None
        else sorted(set(candidates))
    )
    by_target: dict[int, list[int]] = {}
    for i, j in todo:
        if m.sources[i] is not None and batch.depths[j] is not None and i != j:
            by_target.setdefault(j, []).append(i)
    gate = max(opts.gate_m, 0.05)
    # one pass per target camera over every source's probe (O(n) passes, not O(n^2))
    for j, srcs in by_target.items():
        stack = batch.depths[j]
        assert stack is not None
        probes = [m.sources[i] for i in srcs]
        X = np.concatenate([s.X[:probe] for s in probes if s is not None])
        f = np.concatenate([s.frame[:probe] for s in probes if s is not None])
        counts = np.array([min(len(s.X), probe) for s in probes if s is not None])
        which = np.repeat(np.arange(len(srcs)), counts)
        T_j = np.stack([invert(T[j]) @ T[i] for i in srcs])
        p = np.einsum("nab,nb->na", T_j[which, :3, :3], X) + T_j[which, :3, 3]
        front = p[:, 2] > 0.05
        uv = np.rint(project(batch.K[j], np.where(front[:, None], p, 1.0))).astype(np.int64)
        _, H, W = stack.raw.shape
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        z = np.zeros(len(X))
        z[inside] = stack.raw[f[inside], uv[inside, 1], uv[inside, 0]]
        ok = inside & (z > 0) & (np.abs(z - p[:, 2]) < gate + 0.02 * z)
        hits = np.bincount(which, weights=ok, minlength=len(srcs))
        for k, i in enumerate(srcs):
            out[(i, j)] = float(hits[k]) / max(int(counts[k]), 1)
    return {pair: out[pair] for pair in todo if pair in out}


def select_pairs(cov: dict[Pair, float], n: int, opts: AssociationOptions) -> list[Pair]:
    """Per source camera its best-overlapping targets (at most ``max_pairs_per_camera``), plus the
    reverse of every chosen pair, so that both cameras of a pair measure each other, plus pairs
    across any weak cut of the pair graph (:func:`gmac_graph.measure.pair_graph.reinforce`)."""
    chosen: set[Pair] = set()
    for i in range(n):
        ranked = sorted((c, j) for (a, j), c in cov.items() if a == i and c >= opts.min_overlap)
        for _c, j in ranked[::-1][: opts.max_pairs_per_camera]:
            chosen.add((i, j))
    for i, j in list(chosen):
        if cov.get((j, i), 0.0) >= opts.min_overlap:
            chosen.add((j, i))
    reinforce(chosen, cov, n, opts.min_overlap)  # no cluster tied to the rest by a weak cut
    return sorted(chosen)


@dataclass
class Association:
    """One association: per ordered pair its depth check, and its photometric rows."""

    depth: dict[Pair, PairCheck]
    photo: dict[Pair, PhotoPoints]
    pairs: list[Pair]
    overlap: dict[Pair, float] = field(default_factory=dict)


def associate(
    batch: RigBatch,
    m: Measured,
    T: list[FloatArray],
    opts: AssociationOptions,
    noise: NoiseOptions,
    gate_m: float | None = None,
    photo: str = "fine",
    only: int | None = None,
    pairs: list[Pair] | None = None,
) -> Association:
    """Associate at estimate ``T`` (``T_ref_cam`` per camera): the covisible pairs (only those
    with camera ``only`` when given; ``pairs`` when given, chosen by the caller), the depth gate
    ``gate_m`` (default the options'), photometric rows from the ``"fine"`` or ``"coarse"`` band,
    or none (``"off"``)."""
    n = len(batch.camera_ids)
    gate = opts.gate_m if gate_m is None else gate_m
    cov = covisibility(batch, m, T, opts) if pairs is None else {}
    todo = select_pairs(cov, n, opts) if pairs is None else list(pairs)
    if only is not None:
        todo = [p for p in todo if only in p]
    depth: dict[Pair, PairCheck] = {}
    phot: dict[Pair, PhotoPoints] = {}
    for i, j in todo:
        src, stack = m.sources[i], batch.depths[j]
        if src is None or stack is None:
            continue
        T_j_i = invert(T[j]) @ T[i]
        chk = _associate_depth(
            src, T_j_i, stack.raw, batch.K[j], opts, noise, gate, batch.n_frames, m.planes[j]
        )
        depth[(i, j)] = chk
        if photo == "off" or chk.points is None:
            continue
        bi, bj = m.band(photo, i), m.band(photo, j)
        if bi is not None and bj is not None:
            pp = associate_photo(
                src, chk.points, bi, bj, T_j_i, batch.K[j], opts.photo_sigma_floor, opts.min_pair_points
            )
            if pp is not None:
                phot[(i, j)] = pp
    return Association(depth=depth, photo=phot, pairs=list(todo), overlap=cov)


def _associate_depth(
    src: SourcePoints,
    T_j_i: FloatArray,
    depth_j: FloatArray,
    K_j: FloatArray,
    opts: AssociationOptions,
    noise: NoiseOptions,
    gate_m: float,
    n_frames: int,
    cache: PlaneCache | None,
) -> PairCheck:
    return associate_pair(
        src,
        T_j_i,
        depth_j,
        K_j,
        opts.radius_px,
        noise,
        gate_m,
        opts.gate_sigmas,
        opts.inlier_sigmas,
        opts.points_per_pair * n_frames,
        opts.min_pair_points,
        cache,
        max_candidates=3 * opts.points_per_pair * n_frames,
    )


@dataclass
class Rows:
    """Frozen measurement rows of one kind (``"depth"``: ``level`` is j's plane depth z0;
    ``"photo"``: the intensity difference d0), for point n: camera ``source[n]``'s point ``X[n]``
    lands in camera ``target[n]`` at ``uv0[n]``."""

    kind: str
    source: NDArray[np.int16]
    target: NDArray[np.int16]
    X: NDArray[np.float32] | FloatArray
    uv0: NDArray[np.float32] | FloatArray
    level: NDArray[np.float32] | FloatArray
    grad: NDArray[np.float32] | FloatArray
    inv_sigma: NDArray[np.float32] | FloatArray

    def __len__(self) -> int:
        return len(self.source)

    @staticmethod
    def empty(kind: str) -> Rows:
        z = np.zeros(0)
        return Rows(
            kind,
            np.zeros(0, np.int16),
            np.zeros(0, np.int16),
            np.zeros((0, 3)),
            np.zeros((0, 2)),
            z,
            np.zeros((0, 2)),
            z,
        )


def rows_of(
    assoc: Association, kind: str, exclude: set[int] | frozenset[int] = frozenset(), normalize: bool = False
) -> Rows:
    """The association's rows of one kind, leaving out pairs with a camera in ``exclude``.
    ``normalize``: each pair's depth rows whitened by the pair's measured spread as well (a
    variance component per pair), so that depth whose error exceeds the sensor model (a fixed
    pattern, correlated noise) does not outweigh the photometric rows, which are whitened by their
    own measured spread."""
    parts: list[tuple[int, int, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]] = []
    if kind == "depth":
        for (i, j), chk in sorted(assoc.depth.items()):
            p = chk.points
            if p is not None and i not in exclude and j not in exclude:
                w = p.inv_sigma / chk.scale if normalize else p.inv_sigma
                parts.append((i, j, p.X, p.uv0, p.z0, p.grad, w))
    else:
        for (i, j), q in sorted(assoc.photo.items()):
            if i not in exclude and j not in exclude:
                parts.append((i, j, q.X, q.uv0, q.d0, q.grad, q.inv_sigma))
    if not parts:
        return Rows.empty(kind)
    return Rows(
        kind=kind,
        source=np.concatenate([np.full(len(x[2]), x[0]) for x in parts]).astype(np.int16),
        target=np.concatenate([np.full(len(x[2]), x[1]) for x in parts]).astype(np.int16),
        X=np.concatenate([x[2] for x in parts]),
        uv0=np.concatenate([x[3] for x in parts]),
        level=np.concatenate([x[4] for x in parts]),
        grad=np.concatenate([x[5] for x in parts]),
        inv_sigma=np.concatenate([x[6] for x in parts]),
    )


# binds one grouped measurement (kind, target camera, source cameras, measurement, noise) to a
# factor on other variables than one pose per camera (the moving rig's: gmac_graph.solve.motion)
Bind = Callable[
    [str, int, list[int], PlaneMeasurement | PhotoMeasurement, gtsam.noiseModel.Base], gtsam.NonlinearFactor
]


def corrected_rows(rows: Rows, gains: FloatArray | None) -> Rows:
    """``rows`` with each source point moved along its ray to the depth its camera's gain and
    offset (``gains`` (n, 2), None: as measured) give it: how the terms without gain variables
    (photometric, keypoints) read depth. With gain variables on the photometric rows, the gains
    fitted the images' own view-dependent residuals (measured: 1.4 mm off on noise-free depth)."""
    if gains is None or not len(rows):
        return rows
    g = gains[rows.source.astype(np.int64)]
    X = correct_points(np.asarray(rows.X, dtype=np.float64), g[:, 0], g[:, 1])
    return replace(rows, X=X)


FieldOf = Callable[[int], tuple[int | None, FieldBasis, FloatArray] | None]


def field_rows(
    m: PlaneMeasurement, src_cams: list[int], j: int, K: list[FloatArray], field_of: FieldOf
) -> FieldRows | None:
    """The fields the plane rows ``m`` (into camera ``j`` from ``src_cams``) read: each source's
    basis at the row's source pixel, the target's at ``uv0``, with each field's key (None: held
    at its coefficients); None when no camera has a field."""
    src = [field_of(i) for i in src_cams]
    tgt = field_of(j)
    known = [f for f in [*src, tgt] if f is not None]
    if not known:
        return None
    B_src = np.zeros((len(m.X), known[0][1].size))
    for s, f in enumerate(src):
        if f is not None:
            sel = m.source == s
            X = m.X[sel]
            B_src[sel] = f[1](project(K[src_cams[s]], np.where(X[:, 2:] > 1e-6, X, 1.0)))
    B_tgt = tgt[1](m.uv0) if tgt is not None else np.zeros((len(m.X), known[0][1].size))
    return FieldRows(
        src_keys=[None if f is None else f[0] for f in src],
        tgt_key=None if tgt is None else tgt[0],
        B_src=B_src,
        B_tgt=B_tgt,
        src_values=[None if f is None else f[2] for f in src],
        tgt_value=None if tgt is None else tgt[2],
    )


def row_factors(
    rows: Rows,
    key_of: Callable[[int], int],
    K: list[FloatArray],
    kernel: str,
    k: float,
    weight: float = 1.0,
    bind: Bind | None = None,
    gain_of: Callable[[int], int | None] | None = None,
    field_of: FieldOf | None = None,
) -> gtsam.NonlinearFactorGraph:
    """One grouped factor per target camera over ``rows`` (plane factors for depth rows,
    photometric factors for photo rows), rows whitened by ``inv_sigma * weight`` under a per-row
    robust kernel of threshold ``k`` (in sigmas); ``bind``, when given, makes each factor instead
    of the pose-per-camera plane and photometric factors. With ``gain_of`` (camera -> its
    depth-gain key, None where held) the depth rows read every camera's depth through its gain and
    offset (:mod:`gmac_graph.factors.depth_gain`); photometric rows never do (their points come
    corrected at the estimate's gains: :func:`corrected_rows`). With ``field_of`` (camera -> its
    depth-scale field's key and basis, None where it has none) the depth rows read depth through
    each camera's field as well."""
    g = gtsam.NonlinearFactorGraph()
    for j in np.unique(rows.target):
        sel = rows.target == j
        src_cams = np.unique(rows.source[sel])
        source = np.searchsorted(src_cams, rows.source[sel]).astype(np.int64)
        args = dict(
            X=np.asarray(rows.X[sel], dtype=np.float64),
            source=source,
            uv0=np.asarray(rows.uv0[sel], dtype=np.float64),
            grad=np.asarray(rows.grad[sel], dtype=np.float64),
            inv_sigma=np.asarray(rows.inv_sigma[sel], dtype=np.float64) * weight,
            K_j=K[int(j)],
        )
        level = np.asarray(rows.level[sel], dtype=np.float64)
        keys = [key_of(int(i)) for i in src_cams]
        noise = robust_unit(int(sel.sum()), kernel, k)
        if bind is not None:
            m: PlaneMeasurement | PhotoMeasurement = (
                PlaneMeasurement(z0=level, **args)
                if rows.kind == "depth"
                else PhotoMeasurement(d0=level, **args)
            )
            g.add(bind(rows.kind, int(j), [int(i) for i in src_cams], m, noise))
        elif field_of is not None and rows.kind == "depth":
            g_t = gain_of(int(j)) if gain_of is not None else None
            m_d = PlaneMeasurement(z0=level, **args)
            cams = [int(i) for i in src_cams]
            every = field_rows(m_d, cams, int(j), K, field_of)
            if every is None or not every.live:  # the fields held: one grouped factor
                gains = [gain_of(i) if gain_of is not None else None for i in cams]
                g.add(gained_factor(key_of(int(j)), keys, gains, g_t, m_d, noise, every))
                continue
            # one factor per pair: a grouped factor's Jacobian would carry every source's field
            for s, i in enumerate(cams):
                on = source == s
                m_s = replace(
                    m_d,
                    X=m_d.X[on],
                    source=np.zeros(int(on.sum()), np.int64),
                    uv0=m_d.uv0[on],
                    z0=m_d.z0[on],
                    grad=m_d.grad[on],
                    inv_sigma=m_d.inv_sigma[on],
                )
                g_s = [gain_of(i) if gain_of is not None else None]
                fields = field_rows(m_s, [i], int(j), K, field_of)
                unit = robust_unit(int(on.sum()), kernel, k)
                g.add(gained_factor(key_of(int(j)), [key_of(i)], g_s, g_t, m_s, unit, fields))
        elif gain_of is not None and rows.kind == "depth":
            gains = [gain_of(int(i)) for i in src_cams]
            m_d = PlaneMeasurement(z0=level, **args)
            g.add(gained_factor(key_of(int(j)), keys, gains, gain_of(int(j)), m_d, noise))
        elif rows.kind == "depth":
            g.add(plane_factor(key_of(int(j)), keys, PlaneMeasurement(z0=level, **args), noise))
        else:
            g.add(photo_factor(key_of(int(j)), keys, PhotoMeasurement(d0=level, **args), noise))
    return g
