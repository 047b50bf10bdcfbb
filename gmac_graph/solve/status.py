"""A verdict per camera that needs no ground truth, shared by the batch solve and the stream.

The curvature of the information at the final pose says how sharp the basin is, not whether it is
the right one. What says the latter without ground truth is whether the cameras' *images* agree
where their depth carries one into another: each ordered pair's normalized cross-correlation of
band-passed images over the pixels that camera i's depth carries into j (where j's depth agrees,
so occlusions are left out). A pose in a wrong basin can agree with the depth locally (a pose slid
along the scene's planes, or the fixed-pattern error of a sensor favouring it: the depth residual
at the wrong pose was measured lower than at the truth), but the texture then lands pixels off and
the correlation collapses (measured: 0.13-0.29 for a wrong camera against 0.54-0.58 for the right
ones of the same rig).

:func:`pair_evidence` measures each ordered pair; :func:`camera_evidence` folds it into one score
per camera (the median over the pairs it takes part in, weighted by their pixels) and compares it
with the rig's own distribution (the median over the cameras), so that a rig with little texture
or little overlap, whose every camera scores low, is not flagged as a whole. :func:`verdict` makes
the status from the evidence and the information:

- ``unconstrained``: no data links the camera to the reference (or its information is singular);
- ``inconsistent``: its images disagree with the others' at its pose (a wrong basin);
- ``weak``: a named direction has a 1-sigma of the data alone above the bounds, or the published
  covariance (the data's scatter and what they cannot show) puts ``weak_published_sigmas`` of its
  sigmas beyond them (:func:`published_status`): on a long chain of cameras with little overlap
  the pairs' systematic errors add up where no residual shows them;
- ``ok``.

A reference camera that sees nobody makes every other camera ``unconstrained``: the verdict names
it, and which camera would serve as a reference instead (:func:`isolated_reference`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import backproject, project, relative
from gmac_graph.measure.depth import DepthStack
from gmac_graph.measure.pair_graph import components, reachable
from gmac_graph.measure.parallel import map_ordered
from gmac_graph.measure.photometric import BandImages, band_values, bilinear

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

BAND = (1.0, 4.0)  # px: the band-pass of the agreement (the fine photometric band)
MIN_PIXELS = 150  # a pair scores with at least this many visible carried pixels
MAX_PIXELS = 2000  # ... of which at most about this many are correlated
SEARCH_PX = 4.0  # px: the image shifts searched for the correlation's peak
# a pair is misregistered where its correlation peaks this many pixels off ...
OFFSET_PX = 1.0
# ... gaining this share of the peak there
GAIN = 0.03
# a camera is inconsistent where more than this share of its pairs are misregistered (or exactly
# this share of at least two)
MISREGISTERED_SHARE = 0.5


@dataclass(frozen=True)
class PairEvidence:
    """Ordered pair (i, j): camera i's depth pixels carried into j at the pose."""

    ncc: float  # band-passed image correlation over the visible pixels (nan with too few)
    pixels: int  # carried pixels visible in j (in front, inside, on valid depth that agrees)
    seen: int  # carried pixels inside j's image on valid depth
    inlier_share: float  # visible / seen: how much of the overlap the depth agrees on
    peak: float = float("nan")  # the correlation's peak over image shifts (see _shift_peak)
    offset_px: float = float("nan")  # ... and the shift at which it peaks (half-pixel grid)
    shift_px: float = float("nan")  # ... and that shift to a sub-pixel (the covariance's floor)


def pair_evidence(
    K: list[FloatArray],
    depths: list[DepthStack | None],
    images: list[list[NDArray[np.uint8]] | None],
    T_ref_cam: list[FloatArray],
    stride: int = 4,
    bands: list[BandImages | None] | None = None,
    only: set[tuple[int, int]] | None = None,
    max_pixels: int = MAX_PIXELS,
    raw_depth: bool = False,
    workers: int = 1,
) -> dict[tuple[int, int], PairEvidence]:
    """Every ordered pair with depth in i and images in both (or those of the unordered pairs
    ``only``), at ``T_ref_cam``; ``raw_depth``: j's depth from its raw map's nearest pixel (the
    stream's cheaper variant) instead of its smoothed level. ``workers`` > 1: the band-passes and
    each source camera's pairs in that many threads (their array work runs outside the GIL), the
    same result."""
    n = len(K)
    wanted = [i for i in range(n) if only is None or any(i in p for p in only)]
    # only the band-passed values are correlated: no gradients computed where none are given
    vals = (
        [None if b is None else b.value for b in bands]
        if bands is not None
        else map_ordered(lambda ims: None if ims is None else band_values(ims, BAND), images, workers)
    )

    def of(i: int) -> dict[tuple[int, int], PairEvidence]:
        return _source_evidence(K, depths, vals, T_ref_cam, i, stride, only, max_pixels, raw_depth)

    out: dict[tuple[int, int], PairEvidence] = {}
    for found in map_ordered(of, wanted, workers):
        out.update(found)
    return out


def _source_evidence(
    K: list[FloatArray],
    depths: list[DepthStack | None],
    vals: list[NDArray[np.float32] | None],
    T_ref_cam: list[FloatArray],
    i: int,
    stride: int,
    only: set[tuple[int, int]] | None,
    max_pixels: int,
    raw_depth: bool,
) -> dict[tuple[int, int], PairEvidence]:
    """:func:`pair_evidence` of source camera ``i``'s pairs (i, j)."""
    n = len(K)
    out: dict[tuple[int, int], PairEvidence] = {}
    si, bi = depths[i], vals[i]
    if si is None or bi is None:
        return out
    F, H, W = si.raw.shape
    rows, cols = np.mgrid[stride // 2 : H : stride, stride // 2 : W : stride]
    z = si.raw[:, rows, cols].reshape(F, -1)
    uv_all = np.stack([cols.reshape(-1), rows.reshape(-1)], axis=1).astype(np.float64)
    frames, uvs, Xs = [], [], []
    for f in range(F):
        ok = z[f] > 0
        frames.append(np.full(int(ok.sum()), f, dtype=np.int64))
        uvs.append(uv_all[ok])
        Xs.append(backproject(K[i], uv_all[ok], z[f][ok]))
    frame, uv_i, X_i = np.concatenate(frames), np.concatenate(uvs), np.concatenate(Xs)
    a_all = bilinear(bi, frame, uv_i)
    for j in range(n):
        sj, bj = depths[j], vals[j]
        if j == i or sj is None or bj is None or (only is not None and (min(i, j), max(i, j)) not in only):
            continue
        T_j_i = relative(T_ref_cam[i], T_ref_cam[j])
        if not _may_overlap(K[j], sj.raw.shape, T_j_i, X_i[::PROBE]):
            continue  # (most pairs of a large rig) too few of i's pixels even inside j's image
        p_j = X_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
        front = p_j[:, 2] > 0.05
        # (the points behind j project anywhere: every use below is masked by ``front``)
        uv_j = project(K[j], p_j)
        if raw_depth:  # the nearest pixel of the raw map: no smoothed level to build
            _, Hj, Wj = sj.raw.shape
            u = np.rint(uv_j[:, 0]).astype(np.int64)
            v = np.rint(uv_j[:, 1]).astype(np.int64)
            inside = front & (u >= 0) & (u < Wj) & (v >= 0) & (v < Hj)
            z_j = np.zeros(len(u))
            z_j[inside] = sj.raw[frame[inside], v[inside], u[inside]]
            seen = inside & (z_j > 0)
        else:
            smp = sj.sample_raw(frame, uv_j)  # the raw level's values, without building it
            z_j, seen = smp.value, front & smp.valid
        vis = seen & (np.abs(z_j - p_j[:, 2]) < 0.03 + 0.02 * p_j[:, 2])
        n_seen, n_vis = int(seen.sum()), int(vis.sum())
        ncc, peak, offset, shift = (float("nan"),) * 4
        if n_vis >= MIN_PIXELS:
            sel = np.flatnonzero(vis)[:: max(1, n_vis // max_pixels)]
            ncc, peak, offset, shift = _shift_peak(a_all[sel], bj, frame[sel], uv_j[sel])
        if n_seen:
            out[(i, j)] = PairEvidence(ncc, n_vis, n_seen, n_vis / n_seen, peak, offset, shift)
    return out


PROBE = 16  # pair_evidence first carries every PROBE-th point into j ...


def _may_overlap(K: FloatArray, shape: tuple[int, ...], T_j_i: FloatArray, X: FloatArray) -> bool:
    """... and scores the pair only where that probe ``X`` (i's points) puts enough of them in
    front of j and inside its image (``shape`` (F, H, W)) for the pair to reach ``MIN_PIXELS``:
    a quarter of them, PROBE times over."""
    _, H, W = shape
    p = X @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    front = p[:, 2] > 0.05
    uv = project(K, np.where(front[:, None], p, 1.0))
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return int(inside.sum()) * PROBE * 4 >= MIN_PIXELS


def _ncc_rows(a: FloatArray, X: FloatArray) -> FloatArray:
    """Correlation of each row of ``X`` (k, N) with ``a`` (N,) centred and of unit norm."""
    B = X - X.mean(axis=1, keepdims=True)
    norm = np.sqrt(np.einsum("kn,kn->k", B, B))
    out: FloatArray = (B @ a) / np.maximum(norm, 1e-12)
    return out


def _shift_peak(
    a: FloatArray, img: NDArray[np.float32], frame: NDArray[np.int64], uv: FloatArray
) -> tuple[float, float, float, float]:
    """The correlation of ``a`` with ``img`` sampled at ``uv`` (the pose's registration), its peak
    over image shifts of up to ``SEARCH_PX`` (climbing whole pixels from no shift, then half pixels
    about the best), the peak's offset in pixels on that half-pixel grid and its sub-pixel offset
    (:func:`_vertex`). Registered images peak at no shift; where the
    pose is off, the texture lands beside where it should and the peak moves off by about as many
    pixels (the band-passed correlation is smooth over a few pixels: the climb finds it). The
    pixels are kept ``SEARCH_PX`` inside the image, so that every shift samples inside it. Each
    step of the climb samples all its candidate shifts at once (one gather per corner)."""
    _, H, W = img.shape
    pad = SEARCH_PX + 1.0
    a = a - a.mean()
    a = a / max(float(np.sqrt(a @ a)), 1e-12)
    flat = img.reshape(-1)
    # the image from each corner of a cell on: corner k of index b is corners[k][b] (no index sums)
    corners = (flat, flat[1:], flat[W:], flat[W + 1 :])

    def sampler(shift: FloatArray) -> tuple[IntArray, list[FloatArray]]:
        """Shifts (k, 2): the base index (k, N) and bilinear weights (each (k, N)) of each."""
        u = np.clip(uv[None, :, 0] + shift[:, :1], pad, W - 1.001 - pad)
        v = np.clip(uv[None, :, 1] + shift[:, 1:], pad, H - 1.001 - pad)
        u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        du, dv = u - u0, v - v0
        w = [(1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv]
        return (frame[None, :] * H + v0) * W + u0, w

    def values(base: IntArray, w: list[FloatArray], off: IntArray) -> FloatArray:
        """The correlation at each whole-pixel index offset ``off`` (k,) from ``base``."""
        b = base + off[:, None]
        X = w[0] * corners[0][b] + w[1] * corners[1][b] + w[2] * corners[2][b] + w[3] * corners[3][b]
        return _ncc_rows(a, X)

    steps = [(du, dv) for du in (-1, 0, 1) for dv in (-1, 0, 1) if du or dv]
    base, w = sampler(np.zeros((1, 2)))
    at_zero = float(values(base, w, np.zeros(1, dtype=np.int64))[0])
    best, best_d = at_zero, (0, 0)
    seen = {best_d: best}
    moved = True
    while moved:  # whole pixels: the same bilinear weights, the indices moved
        moved = False
        cu, cv = best_d
        todo = [
            d
            for d in ((cu + du, cv + dv) for du, dv in steps)
            if d not in seen and np.hypot(*d) <= SEARCH_PX + 0.5
        ]
        if not todo:
            break
        xs = values(base, w, np.array([d[0] + d[1] * W for d in todo], dtype=np.int64))
        for d, x in zip(todo, xs.tolist(), strict=True):  # in order: the first best wins ties
            seen[d] = x
            if x > best:
                best, best_d, moved = x, d, True
    centre = np.array(best_d, dtype=np.float64)
    fine = centre
    shifts = centre + 0.5 * np.array(steps, dtype=np.float64)  # half pixels about the best
    b_h, w_h = sampler(shifts)
    xs = values(b_h, w_h, np.zeros(len(steps), dtype=np.int64))
    half: dict[tuple[int, int], float] = {(0, 0): best, **dict(zip(steps, xs.tolist(), strict=True))}
    for shift, x in zip(shifts, xs.tolist(), strict=True):
        if x > best:
            best, fine = x, shift
    return at_zero, best, float(np.hypot(*fine)), float(np.hypot(*(centre + _vertex(half))))


def _vertex(f: dict[tuple[int, int], float]) -> FloatArray:
    """The sub-pixel offset of a peak from the correlation ``f`` at (du, dv) in {-1, 0, 1}^2 half
    pixels about it: the vertex of a parabola along each axis, within one half pixel."""
    out = np.zeros(2)
    for axis, (m, p) in enumerate((((-1, 0), (1, 0)), ((0, -1), (0, 1)))):
        curv = f[m] + f[p] - 2.0 * f[(0, 0)]
        if curv < 0:
            out[axis] = 0.5 * float(np.clip(0.5 * (f[m] - f[p]) / curv, -1.0, 1.0))
    return out


def misregistered(e: PairEvidence, offset_px: float = OFFSET_PX) -> bool:
    """The pair's correlation peaks at a shift of ``offset_px`` or more and gains ``GAIN`` there."""
    return bool(
        np.isfinite(e.peak) and e.offset_px >= offset_px and e.peak - e.ncc >= GAIN * max(e.peak, 0.1)
    )


def _offset(e: PairEvidence) -> float:
    """The pair's peak offset where its peak gains ``GAIN``, else 0 (no evidence of a shift)."""
    return e.offset_px if e.peak - e.ncc >= GAIN * max(e.peak, 0.1) else 0.0


def rig_offset(
    pairs: dict[tuple[int, int], PairEvidence], exclude: set[int] | frozenset[int] = frozenset()
) -> float:
    """The rig's own misregistration: the median over the scored pairs without a camera in
    ``exclude`` of their peak offset (px; 0 where the peak gains too little). A camera in a wrong
    basin offsets its own pairs only; an error the whole rig shares (depth not registered to
    colour, a lens model error, real data's motion between depth and colour) offsets most."""
    off = [
        _offset(e)
        for (i, j), e in pairs.items()
        if np.isfinite(e.peak) and i not in exclude and j not in exclude
    ]
    return float(np.median(off)) if off else 0.0


def camera_evidence(
    pairs: dict[tuple[int, int], PairEvidence], n: int, ids: list[str], reference: int | None = None
) -> dict[int, dict[str, Any]]:
    """Per camera: its agreement (the pixel-weighted median of the correlation over the ordered
    pairs it takes part in), the rig's usual agreement (the median over the other cameras), the
    share of its scored pairs that are misregistered (:func:`misregistered`, either direction)
    with the median peak offset over them, its worst pair and the median depth inlier share; and
    ``inconsistent``, from :func:`inconsistent_cameras`."""
    per: dict[int, list[tuple[float, int, str]]] = {c: [] for c in range(n)}
    share: dict[int, list[float]] = {c: [] for c in range(n)}
    for (i, j), e in pairs.items():
        share[i].append(e.inlier_share)
        share[j].append(e.inlier_share)
        if np.isfinite(e.ncc):
            name = f"{ids[i]}>{ids[j]}"
            per[i].append((e.ncc, e.pixels, name))
            per[j].append((e.ncc, e.pixels, name))
    score: dict[int, float] = {}
    for c, vals in per.items():
        if vals:
            v = np.array([x[0] for x in vals])
            w = np.array([x[1] for x in vals], dtype=np.float64)
            order = np.argsort(v)
            cum = np.cumsum(w[order])
            score[c] = float(v[order][np.searchsorted(cum, 0.5 * cum[-1])])
    links = _scored_links(pairs)
    bad, confounded = inconsistent_cameras(pairs, n, reference)
    rig = rig_offset(pairs, set(bad))
    out: dict[int, dict[str, Any]] = {}
    for c in range(n):
        others = [s for d, s in score.items() if d != c]
        usual = float(np.median(others)) if others else float("nan")
        agree = score.get(c, float("nan"))
        mine = [p for p in links if c in p]
        wrong = [p for p in mine if links[p][0]]
        offsets = [links[p][1] for p in mine]
        shifts = [e.shift_px for p, e in pairs.items() if c in p and np.isfinite(e.shift_px)]
        out[c] = {
            "agreement": agree,
            "rig_agreement": usual,
            "ratio": agree / usual if np.isfinite(agree * usual) and usual > 0 else float("nan"),
            "pairs_scored": len(mine),
            "pairs_misregistered": [f"{ids[p[0]]}-{ids[p[1]]}" for p in wrong],
            "misregistered_share": len(wrong) / len(mine) if mine else float("nan"),
            "offset_px": float(np.median(offsets)) if offsets else float("nan"),
            "shift_rms_px": float(np.sqrt(np.mean(np.square(shifts)))) if shifts else float("nan"),
            "worst_pair": min(per[c])[2] if per[c] else None,
            "depth_inlier_share": float(np.median(share[c])) if share[c] else float("nan"),
            "rig_offset_px": rig,
            "confounded": confounded,
            "inconsistent": c in bad,
        }
    return out


def _scored_links(pairs: dict[tuple[int, int], PairEvidence]) -> dict[tuple[int, int], tuple[bool, float]]:
    """Per unordered pair scored in either direction: misregistered (in either) and the larger
    peak offset (px)."""
    out: dict[tuple[int, int], tuple[bool, float]] = {}
    for (i, j), e in pairs.items():
        if not np.isfinite(e.peak):
            continue
        key = (min(i, j), max(i, j))
        bad, off = out.get(key, (False, 0.0))
        out[key] = (bad or misregistered(e), max(off, e.offset_px))
    return out


def inconsistent_cameras(
    pairs: dict[tuple[int, int], PairEvidence], n: int, reference: int | None = None
) -> tuple[list[int], bool]:
    """The cameras whose images disagree with the reference's rig at their pose:

    1. those whose pairs are mostly misregistered, worst first: a camera in a wrong basin spoils
       all its pairs, a right neighbour only the one it shares with it, so the camera with the
       largest share above one half is taken, its pairs set aside, and the rest judged again;
    2. then every camera with a scored pair that no chain of registered pairs (through cameras
       not taken in 1) joins to the reference: a group of cameras that agree among themselves but
       sit off the rest as one (pose is relative to the reference, so they are all off).

    The reference is never taken (the gauge holds it; its partners carry the blame). Where the
    rest of the rig is misregistered as well (:func:`rig_offset` without the cameras taken of
    ``OFFSET_PX`` or more), or more than half of the cameras would be taken, the images cannot
    single out a camera: none is (:func:`verdict` calls every camera weak instead)."""
    links = _scored_links(pairs)
    flagged: list[int] = []
    while True:
        best: tuple[float, float, int] | None = None
        for c in range(n):
            if c in flagged or c == reference:
                continue
            mine = [p for p in links if c in p and not set(p) & set(flagged)]
            if not mine:
                continue
            wrong = [p for p in mine if links[p][0]]
            frac = len(wrong) / len(mine)
            if frac > MISREGISTERED_SHARE or (frac == MISREGISTERED_SHARE and len(mine) >= 2):
                key = (frac, float(np.median([links[p][1] for p in mine])), c)
                best = key if best is None or key > best else best
        if best is None:
            break
        flagged.append(best[2])
    if reference is not None:
        good = [p for p, (bad, _off) in links.items() if not bad and not set(p) & set(flagged)]
        joined = reachable(good, reference, n)
        scored = {c for p in links for c in p}
        flagged += [c for c in sorted(scored) if c not in joined and c not in flagged and c != reference]
    if (len(flagged) > 1 and 2 * len(flagged) > n - 1) or rig_offset(pairs, set(flagged)) >= OFFSET_PX:
        return [], True
    return flagged, False


def is_inconsistent(ev: dict[str, Any]) -> bool:
    """The camera's images disagree with the rig's at its pose (see the module docstring)."""
    return bool(ev.get("inconsistent"))


def direction_status(
    C: FloatArray, R: FloatArray, weak_rot_deg: float, weak_trans_m: float
) -> dict[str, Any]:
    """From a camera's 6x6 [rot, trans] covariance ``C`` and its rotation ``R`` (camera to rig):
    ``weak`` where the 1-sigma about its least constrained rotation axis or along its least
    constrained translation (both in the rig frame) exceeds the bounds, else ``ok``, with both
    directions, their 1-sigma and information eigenvalue, and the weaker of the two."""
    w_r, v_r = np.linalg.eigh(0.5 * (C[:3, :3] + C[:3, :3].T))
    w_t, v_t = np.linalg.eigh(0.5 * (C[3:, 3:] + C[3:, 3:].T))
    rot = {
        "axis": (R @ v_r[:, -1]).tolist(),
        "sigma_deg": float(np.degrees(np.sqrt(max(w_r[-1], 0.0)))),
        "eigenvalue": float(1.0 / max(w_r[-1], 1e-300)),
    }
    tra = {
        "direction": (R @ v_t[:, -1]).tolist(),
        "sigma_m": float(np.sqrt(max(w_t[-1], 0.0))),
        "eigenvalue": float(1.0 / max(w_t[-1], 1e-300)),
    }
    ratio_r = rot["sigma_deg"] / weak_rot_deg
    ratio_t = tra["sigma_m"] / weak_trans_m
    if ratio_r >= ratio_t:
        weakest = {
            "kind": "rotation",
            "axis": rot["axis"],
            "sigma": rot["sigma_deg"],
            "eigenvalue": rot["eigenvalue"],
        }
    else:
        weakest = {
            "kind": "translation",
            "axis": tra["direction"],
            "sigma": tra["sigma_m"],
            "eigenvalue": tra["eigenvalue"],
        }
    return {
        "status": "weak" if max(ratio_r, ratio_t) > 1.0 else "ok",
        "weakest": weakest,
        "rotation": rot,
        "translation": tra,
    }


def published_status(
    status: dict[str, dict[str, Any]],
    covs: list[FloatArray],
    T: list[FloatArray],
    ids: list[str],
    weak_rot_deg: float,
    weak_trans_m: float,
    sigmas: float,
) -> dict[str, dict[str, Any]]:
    """``status`` with each ``ok`` camera made ``weak`` where its published covariance ``covs[c]``
    (the one the user reads) puts ``sigmas`` sigmas about its least constrained rotation axis or
    along its least constrained translation beyond the bounds, with that direction and why."""
    out = {cid: dict(st) for cid, st in status.items()}
    for c, cid in enumerate(ids):
        entry = out.get(cid)
        if entry is None or entry.get("status") != "ok" or not np.all(np.isfinite(covs[c])):
            continue
        pub = direction_status(covs[c], T[c][:3, :3], weak_rot_deg / sigmas, weak_trans_m / sigmas)
        if pub["status"] != "weak":
            continue
        w = pub["weakest"]
        unit, bound = ("deg", weak_rot_deg) if w["kind"] == "rotation" else ("m", weak_trans_m)
        entry["status"] = "weak"
        entry["weakest"] = w
        entry["reason"] = (
            f"its published uncertainty: {sigmas:g} sigma of its {w['kind']} is "
            f"{sigmas * w['sigma']:.3g} {unit}, beyond {bound:g} {unit} (the pairs that link it "
            "to the reference carry systematic errors that its residuals do not show)"
        )
        entry["help"] = "more overlap with the cameras that link it to the reference, or another frame"
    return out


def covariance_status(
    covs: list[FloatArray],
    T: list[FloatArray],
    links: list[tuple[int, int]],
    reference: int,
    ids: list[str],
    weak_rot_deg: float,
    weak_trans_m: float,
) -> dict[str, dict[str, Any]]:
    """Each camera's status from its published covariance (the stream's): ``reference``,
    ``unconstrained`` (no data links it to the reference, or no finite covariance), else
    :func:`direction_status`; with the cameras it shares data with."""
    reach = reachable(links, reference, len(ids))
    out: dict[str, dict[str, Any]] = {}
    for c, cid in enumerate(ids):
        partners = sorted({ids[b] for a, b in links if a == c} | {ids[a] for a, b in links if b == c})
        entry: dict[str, Any] = {"pairs": partners}
        if c == reference:
            entry["status"] = "reference"
        elif c not in reach or not np.all(np.isfinite(covs[c])):
            entry["status"] = "unconstrained"
            entry["reason"] = (
                "no data links it to the reference" if c not in reach else "singular information"
            )
        else:
            entry.update(direction_status(covs[c], T[c][:3, :3], weak_rot_deg, weak_trans_m))
        out[cid] = entry
    return out


HELP = {
    "inconsistent": "a closer prior for it, another frame, or more overlap with its neighbours",
    "unconstrained": (
        "more overlap with another camera, another frame with shared structure, or a prior for it"
    ),
    "weak": "another frame or more overlap along that direction",
}


def isolated_reference(links: list[tuple[int, int]], reference: int, n: int) -> int | None:
    """Where the reference camera shares data with no camera while others share data among
    themselves: the camera that would serve as a reference instead (the best linked camera of
    the largest linked group); else None."""
    if any(reference in p for p in links):
        return None
    groups = [g for g in components(links, n) if len(g) > 1]
    if not groups:
        return None
    best = max(groups, key=len)
    degree = {c: sum(c in p for p in links) for c in best}
    return max(sorted(best), key=lambda c: degree[c])


def verdict(
    status: dict[str, dict[str, Any]],
    evidence: dict[int, dict[str, Any]] | None,
    ids: list[str],
    reference: int,
    links: list[tuple[int, int]],
) -> dict[str, dict[str, Any]]:
    """The information's status per camera (``ok`` / ``weak`` / ``unconstrained`` / ``reference``)
    combined with the images' evidence: a linked camera whose images disagree with the rig's
    becomes ``inconsistent``; every non-``ok`` camera gets a ``reason`` and what would ``help``;
    a reference that sees nobody is named as such on every camera it leaves unconstrained."""
    out = {cid: dict(st) for cid, st in status.items()}
    n = len(ids)
    for c, cid in enumerate(ids):
        entry = out.setdefault(cid, {"status": "unconstrained"})
        ev = evidence.get(c) if evidence is not None else None
        if ev is not None:
            entry["evidence"] = {k: v for k, v in ev.items() if v is not None}
        if entry.get("status") in ("ok", "weak") and ev is not None and is_inconsistent(ev):
            entry["status"] = "inconsistent"
            entry["reason"] = (
                f"its images are misregistered with the others' at its pose: "
                f"{len(ev['pairs_misregistered'])} of its {ev['pairs_scored']} pairs correlate best "
                f"{ev['offset_px']:.1f} px off (band-passed correlation {ev['agreement']:.2f}, the "
                f"rig's usual {ev['rig_agreement']:.2f}): the solve likely ended in a wrong basin"
            )
        elif entry.get("status") in ("ok", "weak") and ev is not None and ev.get("confounded"):
            entry["status"] = "weak"
            entry["reason"] = (
                f"the rig's images are misregistered throughout (by about {ev['rig_offset_px']:.1f} px "
                "in the median pair), more than any camera alone explains (an error the cameras "
                "share: depth not registered to colour, a lens model error, a depth scale, or "
                "several cameras off): its pose is no better than that"
            )
            entry["help"] = "calibrate the cameras' intrinsics and the depth-to-colour registration"
        elif entry.get("status") == "weak" and "reason" not in entry:
            w = entry.get("weakest") or {}
            unit = "deg" if w.get("kind") == "rotation" else "m"
            sigma = w.get("sigma", float("nan"))
            entry["reason"] = f"its {w.get('kind')} has a 1-sigma of {sigma:.3g} {unit}"
        if entry.get("status") in HELP:
            entry.setdefault("help", HELP[entry["status"]])
    alt = isolated_reference(links, reference, n)
    if alt is not None:
        ref = ids[reference]
        out[ref]["reason"] = "the reference camera shares data with no other camera"
        out[ref]["help"] = f"choose camera {ids[alt]} as the reference (it is linked to the others)"
        for c, cid in enumerate(ids):
            if c != reference and out[cid].get("status") == "unconstrained":
                out[cid]["reason"] = (
                    f"the reference camera {ref} shares data with no other camera; this camera's pose "
                    f"relative to the cameras it is linked to is calibrated, not relative to {ref}"
                )
                out[cid]["help"] = f"choose camera {ids[alt]} as the reference, or give {ref} overlap"
    return out
