"""The batch solve of a moving rig: a rig pose per time step and the fixed extrinsics as variables.

Every capture of camera c at step t is a *view* ``v = t * n + c`` whose pose in the frame of the
rig at step 0 is ``T_0_v = X_t E_c``, with ``X_t = T_rig0_rigt`` the rig pose at step t (the rig
frame is the reference camera's; ``X_0`` is the gauge) and ``E_c = T_ref_cam`` camera c's
extrinsics. The views form one :class:`~gmac_graph.rig.RigBatch` of one frame each, so the project's
association (:mod:`gmac_graph.measure.association`: sampled local planes, depth gate, band-passed
images) works on them unchanged: camera i at step t is associated with camera j at step t' where
they see the same surfaces, chosen by covisibility through the current estimate and bounded per
view (``same_camera_pairs`` targets of the same camera at other steps, which carry the rig's motion,
and ``cross_camera_pairs`` of other cameras at any step, which carry the extrinsics). The rows are
bound by :func:`rig_row_factor` to the rig pose and extrinsic variables: the plane and photometric
residuals of :mod:`gmac_graph.factors` are evaluated at the composed poses and their Jacobians
chained (``X Exp(a) E = X E Exp(Ad(E^-1) a)``).

The status of each camera comes from the data alone, as in :mod:`gmac_graph.solve.batch`: the
information of the extrinsics with the rig poses eliminated (a Schur complement). Directions it
leaves unobserved (straight-line motion leaves the translation and the rotation about the direction
of travel; rotation about one axis leaves the translation along it, unless cross-time overlap pins
it) are named per camera, with the motion that would observe them, and make the camera
``unconstrained``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.factors.common import Blocks, source_blocks
from gmac_graph.factors.photo import PhotoMeasurement, photo_residual
from gmac_graph.factors.plane import PlaneMeasurement, plane_residual
from gmac_graph.factors.prior import gauge_prior_factor, pose_prior_factor
from gmac_graph.geometry import invert, matrix_from_pose, pose_from_matrix, rotation_angle_deg, skew
from gmac_graph.measure.association import (
    Association,
    Measured,
    associate,
    covisibility,
    prepare,
    row_factors,
    rows_of,
)
from gmac_graph.measure.features import FeatureCache
from gmac_graph.measure.odometry import (
    Closure,
    DepthAgreement,
    hand_eye,
    motion_residuals,
    pnp_step,
    pnp_views,
    rig_hand_eye,
    rotate_axis,
    search_along,
)
from gmac_graph.measure.pair_graph import reachable
from gmac_graph.options import SolveOptions, Stage
from gmac_graph.rig import RigBatch, pose_key
from gmac_graph.solve.batch import WIDE, _limit_step, _lm, _step_px, camera_status, solve_batch
from gmac_graph.solve.status import (
    HELP,
    PairEvidence,
    _offset,
    camera_evidence,
    misregistered,
    pair_evidence,
    verdict,
)
from gmac_graph.solve.threads import tune_process
from gmac_graph.solve.uncertainty import systematic_floor

FloatArray = NDArray[np.float64]


def rig_key(step: int) -> int:
    """The variable of the rig pose ``X_t = T_rig0_rigt`` at step ``step``."""
    return int(gtsam.symbol("r", step))


@dataclass(frozen=True)
class MotionSolveOptions:
    """The moving-rig solve on top of the batch solve's options."""

    solve: SolveOptions = field(default_factory=SolveOptions)
    same_camera_pairs: int = 2  # per view: targets of the same camera at other steps
    cross_camera_pairs: int = 3  # per view: targets of other cameras (any step)
    points_per_pair: int = 120  # depth rows per ordered view pair
    source_points: int = 400  # sampled points per view
    unobserved_rot_deg: float = 5.0  # a direction whose data-only 1-sigma exceeds this is unobserved
    unobserved_trans_m: float = 0.2
    max_outer_per_stage: int = 4  # associations per level of the schedule (each LM runs longer)
    lm_iterations: int = 4  # LM iterations per association (0: the stage's)
    init_pnp_pairs: int = 4  # initialization: cross-time view pairs registered by keypoints per camera
    init_rig_hand_eye: bool = True  # initialization: the joint hand-eye of all cameras' odometry
    step_scale: float = 3.0  # each stage's trust region (max_step_deg, max_step_m) times this: the
    # rig path ties every camera's pairs across time, and at the batch solve's bounds a 50 mm start
    # took the 0.1 m level's every association (measured in docs/benchmarks.md, issue 22)


@dataclass
class Views:
    """The views of a moving rig: view ``v`` is camera ``cam[v]`` at step ``step[v]``."""

    n_cameras: int
    n_steps: int
    reference: int

    def view(self, step: int, cam: int) -> int:
        return step * self.n_cameras + cam

    def step(self, v: int) -> int:
        return v // self.n_cameras

    def cam(self, v: int) -> int:
        return v % self.n_cameras

    def poses(self, X: list[FloatArray], E: list[FloatArray]) -> list[FloatArray]:
        """``T_0_v = X_t E_c`` of every view."""
        return [X[self.step(v)] @ E[self.cam(v)] for v in range(self.n_cameras * self.n_steps)]


def view_batch(steps: list[RigBatch]) -> tuple[RigBatch, Views]:
    """The views of per-step batches (one frame each, the same cameras) as one batch."""
    first = steps[0]
    n = len(first.camera_ids)
    depths, images, K, ids = [], [], [], []
    for t, b in enumerate(steps):
        if b.camera_ids != first.camera_ids or b.n_frames != 1:
            raise ValueError(f"steps[{t}]: expected one frame of cameras {first.camera_ids}")
        for c in range(n):
            ids.append(f"{b.camera_ids[c]}@{t}")
            K.append(b.K[c])
            depths.append(b.depths[c])
            images.append(b.images[c])
    batch = RigBatch(camera_ids=ids, K=K, reference=first.reference, depths=depths, images=images, n_frames=1)
    return batch, Views(n_cameras=n, n_steps=len(steps), reference=first.reference)


# --------------------------------------------------------------------------------------------
# factors on (rig pose, extrinsics)


@dataclass(frozen=True)
class _Layout:
    """Where a rig factor's views sit: per view (the target first, then the sources) its rig pose
    and extrinsic keys and their places among the factor's keys; per source its rows (a slice
    where they are contiguous, as :func:`gmac_graph.measure.association.row_factors` lays them
    out); the factor's distinct keys."""

    rig: list[int]
    cam: list[int]
    rig_at: list[int]
    cam_at: list[int]
    rows: Blocks
    keys: list[int]


def _adjoint_of_inverse(T: FloatArray) -> FloatArray:
    """``Ad(T^-1)`` (6, 6) of a pose matrix ``T``, tangent [rot, trans] as GTSAM's
    ``Pose3.AdjointMap``: ``[[R^T, 0], [[-R^T t]x R^T, R^T]]``."""
    Rt = T[:3, :3].T
    t = -Rt @ T[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = Rt
    out[3:, 3:] = Rt
    out[3:, :3] = skew(t) @ Rt
    return out


def _rig_error(
    residual: Any,
    layout: _Layout,
    m: PlaneMeasurement | PhotoMeasurement,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list[FloatArray] | None,
) -> FloatArray:
    # each key's pose once (a view's rig pose and extrinsics are shared with other views)
    T = {k: values.atPose3(k).matrix() for k in layout.keys}
    parts: list[tuple[FloatArray, FloatArray]] = []
    for rk, ck in zip(layout.rig, layout.cam, strict=True):
        W = T[rk] @ T[ck]  # T_0_view = X_t E_c
        parts.append((W[:3, :3], W[:3, 3]))
    r, J_s, J_t = residual(parts[1:], parts[0], m, H is not None)
    if H is not None:
        assert J_s is not None and J_t is not None
        # d/d xi of X_t in T_0_view = X_t Exp(xi) E_c is J Ad(E_c^-1); of E_c, J itself
        adj = {ck: _adjoint_of_inverse(T[ck]) for ck in set(layout.cam)}
        blocks = [np.zeros((len(r), 6)) for _ in range(len(H))]
        blocks[layout.rig_at[0]] += J_t @ adj[layout.cam[0]]
        blocks[layout.cam_at[0]] += J_t
        for n, sel in enumerate(layout.rows, start=1):
            J = J_s[sel]
            blocks[layout.rig_at[n]][sel] += J @ adj[layout.cam[n]]
            blocks[layout.cam_at[n]][sel] += J
        for a, b in enumerate(blocks):
            H[a] = b
    out: FloatArray = r
    return out


def rig_row_factor(
    views: Views,
    kind: str,
    target: int,
    sources: list[int],
    m: PlaneMeasurement | PhotoMeasurement,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """The grouped plane (``kind`` ``"depth"``) or photometric factor of rows landing in view
    ``target`` from views ``sources``, on the rig poses and extrinsics of those views."""
    order = [target, *sources]
    rig = [rig_key(views.step(v)) for v in order]
    cam = [pose_key(views.cam(v)) for v in order]
    keys = sorted(set(rig) | set(cam))
    index = {k: a for a, k in enumerate(keys)}
    layout = _Layout(
        rig=rig,
        cam=cam,
        rig_at=[index[k] for k in rig],
        cam_at=[index[k] for k in cam],
        rows=source_blocks(np.asarray(m.source), len(sources)),
        keys=keys,
    )
    residual = plane_residual if kind == "depth" else photo_residual
    return gtsam.CustomFactor(noise, keys, partial(_rig_error, residual, layout, m))


# --------------------------------------------------------------------------------------------
# association over views


def select_view_pairs(
    cov: dict[tuple[int, int], float], views: Views, opt: MotionSolveOptions
) -> list[tuple[int, int]]:
    """Per view its best-overlapping views of the same camera at other steps and of other cameras,
    each bounded, plus the reverse of every chosen pair: linear in the views."""
    min_overlap = opt.solve.association.min_overlap
    chosen: set[tuple[int, int]] = set()
    for v in range(views.n_cameras * views.n_steps):
        same: list[tuple[float, int]] = []
        other: list[tuple[float, int]] = []
        for (a, u), c in cov.items():
            if a != v or c < min_overlap:
                continue
            (same if views.cam(u) == views.cam(v) else other).append((c, u))
        for group, bound in ((same, opt.same_camera_pairs), (other, opt.cross_camera_pairs)):
            for _c, u in sorted(group, reverse=True)[:bound]:
                chosen.add((v, u))
    for a, b in list(chosen):
        if cov.get((b, a), 0.0) >= min_overlap:
            chosen.add((b, a))
    return sorted(chosen)


@dataclass
class _Problem:
    batch: RigBatch
    views: Views
    measured: Measured
    opt: MotionSolveOptions

    def associate(
        self, W: list[FloatArray], stage: Stage, pairs: list[tuple[int, int]] | None = None
    ) -> Association:
        """Associate the views at ``W``: the view pairs chosen by covisibility (or ``pairs``, a
        stage's choice kept over its re-associations)."""
        a = self.measured.opts
        cov: dict[tuple[int, int], float] = {}
        if pairs is None:
            cov = covisibility(self.batch, self.measured, W, replace(a, gate_m=max(stage.gate_m, a.gate_m)))
            pairs = select_view_pairs(cov, self.views, self.opt)
        photo = stage.photo if a.photo else "off"
        assoc = associate(
            self.batch, self.measured, W, a, self.opt.solve.noise, stage.gate_m, photo, pairs=pairs
        )
        assoc.overlap = cov
        return assoc

    def data_graph(
        self, stage: Stage, assoc: Association
    ) -> tuple[gtsam.NonlinearFactorGraph, dict[str, Any]]:
        """The data factors on ``assoc``: one per target view over the rows of all its source views
        (each row keeps its own robust kernel, so the objective is that of one factor per view
        pair; measured: a sixth of the callbacks, and fewer than one per target and source
        camera, whose sparser blocks save less in the elimination than the extra callbacks cost)."""
        so = self.opt.solve
        g = gtsam.NonlinearFactorGraph()
        bind = partial(_bind, self.views)
        info: dict[str, Any] = {"depth": 0, "photo": 0, "points": 0, "photo_points": 0}
        rows = rows_of(assoc, "depth")
        if len(rows):
            scales = [c.scale for c in assoc.depth.values() if c.points is not None]
            k = so.noise.huber_k * (float(np.median(scales)) if scales else 1.0)
            g.push_back(row_factors(rows, pose_key, self.batch.K, stage.kernel, k, bind=bind))
            info["depth"], info["points"] = len(np.unique(rows.target)), len(rows)
        photo = rows_of(assoc, "photo")
        if stage.photo != "off" and len(photo):
            weight = so.photo_weight * stage.photo_scale
            g.push_back(
                row_factors(photo, pose_key, self.batch.K, "huber", so.noise.huber_k, weight, bind=bind)
            )
            info["photo"], info["photo_points"] = len(np.unique(photo.target)), len(photo)
        info["view_pairs"] = _view_pairs(rows)
        return g, info


def _bind(
    views: Views, kind: str, target: int, sources: list[int], m: Any, noise: gtsam.noiseModel.Base
) -> Any:
    return rig_row_factor(views, kind, target, sources, m, noise)


def _view_pairs(rows: Any) -> set[tuple[int, int]]:
    if not len(rows):
        return set()
    both = np.unique(np.stack([rows.source, rows.target], axis=1).astype(np.int64), axis=0)
    return {(int(a), int(b)) for a, b in both}


def _values(X: list[FloatArray], E: list[FloatArray]) -> gtsam.Values:
    values = gtsam.Values()
    for t, T in enumerate(X):
        values.insert(rig_key(t), pose_from_matrix(T))
    for c, T in enumerate(E):
        values.insert(pose_key(c), pose_from_matrix(T))
    return values


def _depth_median(assoc: Association, W: list[FloatArray]) -> float | None:
    rows = rows_of(assoc, "depth")
    if not len(rows):
        return None
    out = []
    for (i, j), chk in assoc.depth.items():
        if chk.points is None:
            continue
        T_j_i = invert(W[j]) @ W[i]
        p = chk.points.X @ T_j_i[:3, :3].T + T_j_i[:3, 3]
        out.append(p[:, 2] - chk.points.z0)
    return float(np.median(np.abs(np.concatenate(out)))) if out else None


# --------------------------------------------------------------------------------------------
# what the data observes


def with_floor(
    covs: list[FloatArray], sources: list[Any], reference: int, relative: float
) -> list[FloatArray]:
    """Each non-reference camera's finite covariance plus the systematic floor
    (:func:`~gmac_graph.solve.uncertainty.systematic_floor`) at the median depth of its view's
    source points ``sources[c]`` (2 m without any)."""
    out = list(covs)
    for c, s in enumerate(sources):
        depth = float(np.median(s.X[:, 2])) if s is not None and len(s.X) else 2.0
        if c != reference and np.all(np.isfinite(out[c])):
            out[c] = out[c] + systematic_floor(depth, relative)
    return out


def motion_kind(X: list[FloatArray], min_rot_deg: float = 1.0, min_trans_m: float = 0.02) -> dict[str, Any]:
    """How the rig moved over ``X`` (``T_rig0_rigt`` per step): ``still``, ``translation only``
    (with its direction when it is one line), ``rotation about one axis`` (with the axis, in the
    rig frame) or ``general``: the classical hand-eye cases."""
    rots, trans = [], []
    for a in range(len(X)):
        for b in range(a + 1, len(X)):
            D = invert(X[a]) @ X[b]
            ang = rotation_angle_deg(D[:3, :3])
            if ang > min_rot_deg:
                w, v = np.linalg.eig(D[:3, :3])
                axis = np.real(v[:, int(np.argmin(np.abs(w - 1.0)))])
                rots.append(X[a][:3, :3] @ axis)
            if np.linalg.norm(D[:3, 3]) > min_trans_m:
                trans.append(X[a][:3, :3] @ D[:3, 3] / np.linalg.norm(D[:3, 3]))
    if not rots and not trans:
        return {"kind": "still"}
    if not rots:
        T = np.array(trans)
        _, s, vt = np.linalg.svd(T)
        line = len(s) < 2 or s[1] < 0.1 * s[0]
        out: dict[str, Any] = {"kind": "translation only", "line": bool(line)}
        if line:
            out["direction"] = vt[0].tolist()
        return out
    A = np.array(rots)
    A = A * np.sign(A @ A[0])[:, None]
    _, s, vt = np.linalg.svd(A)
    if len(s) < 2 or s[1] < 0.05 * s[0]:
        return {"kind": "rotation about one axis", "axis": vt[0].tolist()}
    return {"kind": "general"}


def _advice(kind: dict[str, Any]) -> str:
    if kind["kind"] == "still":
        return "move the rig: rotate it about its vertical axis by 90 deg while driving, then tilt it"
    if kind["kind"] == "translation only":
        return (
            "turn the rig: rotate it about its vertical axis by 90 deg, and about a second axis "
            "by 10 deg or more"
        )
    if kind["kind"] == "rotation about one axis":
        axis = np.round(np.asarray(kind["axis"]), 2).tolist()
        return f"tilt the rig: rotate it by 10 deg or more about an axis perpendicular to {axis}"
    return "more motion with larger rotations about different axes"


def extrinsic_information(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    views: Views,
    eliminate: list[int] | None = None,
    linear: gtsam.GaussianFactorGraph | None = None,
) -> FloatArray:
    """The (6n, 6n) data information of the extrinsics with the rig poses ``eliminate`` (default
    every one but the gauge ``X_0``) eliminated (rows of the reference camera held: the gauge, and
    of any rig pose not eliminated); ``linear``: ``graph`` already linearized at ``values``."""
    n, T = views.n_cameras, views.n_steps
    H = np.zeros((6 * n, 6 * n))
    if graph.size() == 0:
        return H
    present = sorted({int(k) for f in range(graph.size()) for k in graph.at(f).keys()})  # noqa: SIM118
    ordering = gtsam.Ordering()
    for key in present:
        ordering.push_back(key)
    Hp, _ = (linear if linear is not None else graph.linearize(values)).hessian(ordering)
    pos = {k: a for a, k in enumerate(present)}
    e_idx = [(c, pos[pose_key(c)]) for c in range(n) if c != views.reference and pose_key(c) in pos]
    rig_keys = [rig_key(t) for t in range(1, T)] if eliminate is None else eliminate
    x_idx = [pos[k] for k in rig_keys if k in pos]
    ie = np.concatenate([np.arange(6 * a, 6 * a + 6) for _, a in e_idx]) if e_idx else np.zeros(0, int)
    ix = np.concatenate([np.arange(6 * a, 6 * a + 6) for a in x_idx]) if x_idx else np.zeros(0, int)
    Hee = Hp[np.ix_(ie, ie)]
    if len(ix):
        Hxx = Hp[np.ix_(ix, ix)]
        Hex = Hp[np.ix_(ie, ix)]
        Hee = Hee - Hex @ np.linalg.pinv(Hxx, rcond=1e-12, hermitian=True) @ Hex.T
    for a, (c, _) in enumerate(e_idx):
        for b, (d, _) in enumerate(e_idx):
            H[6 * c : 6 * c + 6, 6 * d : 6 * d + 6] = Hee[6 * a : 6 * a + 6, 6 * b : 6 * b + 6]
    return H


def unobserved_directions(
    H: FloatArray, E: list[FloatArray], reference: int, opt: MotionSolveOptions
) -> dict[int, list[dict[str, Any]]]:
    """Per camera the directions (rotation axes, translation directions, in the rig frame) whose
    data-only 1-sigma exceeds ``unobserved_rot_deg`` / ``unobserved_trans_m``."""
    n = len(E)
    free = [c for c in range(n) if c != reference]
    if not free:
        return {}
    idx = np.concatenate([np.arange(6 * c, 6 * c + 6) for c in free])
    Hf = H[np.ix_(idx, idx)]
    scale = max(float(np.max(np.abs(np.diag(Hf)))), 1e-300)
    C = np.linalg.inv(Hf + 1e-12 * scale * np.eye(len(idx)))
    out: dict[int, list[dict[str, Any]]] = {}
    for a, c in enumerate(free):
        Cc = C[6 * a : 6 * a + 6, 6 * a : 6 * a + 6]
        R = E[c][:3, :3]
        found = []
        for kind, block, bound, unit in (
            ("rotation", Cc[:3, :3], np.radians(opt.unobserved_rot_deg), np.degrees(1.0)),
            ("translation", Cc[3:, 3:], opt.unobserved_trans_m, 1.0),
        ):
            w, v = np.linalg.eigh(0.5 * (block + block.T))
            for k in range(3):
                sigma = float(np.sqrt(max(w[k], 0.0)))
                if sigma > bound:
                    found.append(
                        {"kind": kind, "axis": np.round(R @ v[:, k], 3).tolist(), "sigma": sigma * unit}
                    )
        out[c] = found
    return out


def hold_unobserved(E_start: FloatArray, E_end: FloatArray, unobserved: list[dict[str, Any]]) -> FloatArray:
    """``E_end`` with its step from ``E_start`` along the ``unobserved`` directions (rig-frame axes,
    as :func:`unobserved_directions` names them) taken back: where the data says nothing, the
    estimate stays where it started instead of drifting on noise."""
    xi = np.asarray(gtsam.Pose3.Logmap(pose_from_matrix(E_start).inverse().compose(pose_from_matrix(E_end))))
    R = E_start[:3, :3]
    for u in unobserved:
        a = R.T @ np.asarray(u["axis"], dtype=np.float64)  # into the camera's tangent axes
        a /= max(float(np.linalg.norm(a)), 1e-12)
        part = slice(0, 3) if u["kind"] == "rotation" else slice(3, 6)
        xi[part] -= (xi[part] @ a) * a
    return matrix_from_pose(pose_from_matrix(E_start).compose(gtsam.Pose3.Expmap(xi)))


def camera_pairs_evidence(
    views: Views, pairs: dict[tuple[int, int], PairEvidence]
) -> dict[tuple[int, int], PairEvidence]:
    """The images' evidence of ordered view pairs (:func:`gmac_graph.solve.status.pair_evidence`
    at the views' poses) folded per ordered pair of different cameras: the median view pair,
    ranked by (misregistered, peak offset), so that a camera pair is misregistered where most of
    its scored view pairs are (a camera in a wrong basin misregisters all of them; a right one
    the odd pair whose depth or texture misleads). Pairs of views of one camera carry the rig's
    motion, not the extrinsics between cameras: left out."""
    per: dict[tuple[int, int], list[PairEvidence]] = {}
    for (a, b), e in pairs.items():
        ca, cb = views.cam(a), views.cam(b)
        if ca != cb and np.isfinite(e.peak):
            per.setdefault((ca, cb), []).append(e)
    out: dict[tuple[int, int], PairEvidence] = {}
    for key, es in per.items():
        ranked = sorted(es, key=lambda e: (misregistered(e), _offset(e), -e.ncc))
        out[key] = ranked[(len(ranked) - 1) // 2]
    return out


def motion_evidence(
    batch: RigBatch,
    views: Views,
    W: list[FloatArray],
    view_pairs: set[tuple[int, int]],
    ids: list[str],
) -> tuple[dict[int, dict[str, Any]], dict[str, Any]]:
    """Each camera's evidence from the images, not from the objective the solve minimises: the
    band-passed correlation of the associated view pairs of different cameras (across time, and
    within a step where they overlap) at the view poses ``W``, folded per camera pair
    (:func:`camera_pairs_evidence`) and judged as the batch solve judges its pairs
    (:func:`gmac_graph.solve.status.camera_evidence`). Also returns the counts per camera pair."""
    only = {(min(a, b), max(a, b)) for a, b in view_pairs if views.cam(a) != views.cam(b)}
    pe = pair_evidence(batch.K, batch.depths, batch.images, W, only=only) if only else {}
    folded = camera_pairs_evidence(views, pe)
    counts: dict[str, Any] = {}
    for (a, b), e in pe.items():
        if np.isfinite(e.peak) and views.cam(a) != views.cam(b):
            name = f"{ids[views.cam(a)]}>{ids[views.cam(b)]}"
            scored, bad = counts.get(name, (0, 0))
            counts[name] = (scored + 1, bad + int(misregistered(e)))
    summary = {k: {"view_pairs": v[0], "misregistered": v[1]} for k, v in sorted(counts.items())}
    return camera_evidence(folded, views.n_cameras, ids, views.reference), summary


def _describe(u: dict[str, Any]) -> str:
    what = "rotation about" if u["kind"] == "rotation" else "translation along"
    return f"{what} {u['axis']}"


def camera_links(overlap: set[tuple[int, int]], moving: set[int], reference: int) -> list[tuple[int, int]]:
    """The camera-level links of a moving rig: the camera pairs that share rows (``overlap``), and
    every camera with rows between its own views (``moving``) to the reference, when the
    reference has such rows too (both saw the rig's motion)."""
    motion = {(c, reference) for c in moving if c != reference} if reference in moving else set()
    return sorted(overlap | motion)


def motion_status(
    status: dict[str, dict[str, Any]],
    H: FloatArray,
    E: list[FloatArray],
    E_start: list[FloatArray],
    overlap: set[tuple[int, int]],
    moving: set[int],
    kind: dict[str, Any],
    reference: int,
    ids: list[str],
    opt: MotionSolveOptions,
) -> list[FloatArray]:
    """``status`` (:func:`gmac_graph.solve.batch.camera_status`, in place) completed with what the
    motion observes: per camera what links it (``linked_by``: ``overlap`` where a chain of camera
    pairs that share views at some steps joins it to the reference, ``motion only`` where only
    the rig's motion can, or ``nothing``), and
    the directions the information ``H`` leaves unobserved (:func:`unobserved_directions`), which
    make it ``unconstrained`` with the motion that would observe them (``advice``). ``overlap``:
    the camera pairs that share rows; ``moving``: the cameras with rows between their own views.
    Returns ``E`` with each camera's unobserved directions held at ``E_start``."""
    unobserved = unobserved_directions(H, E, reference, opt)
    out = list(E)
    by_overlap = reachable(sorted(overlap), reference, len(ids))
    for c, cid in enumerate(ids):
        entry = status[cid]
        if c == reference:
            continue
        partners = {d for a, d in overlap if a == c} | {a for a, d in overlap if d == c}
        if c in by_overlap:
            entry["linked_by"] = "overlap"
        else:
            entry["linked_by"] = "motion only" if partners or c in moving else "nothing"
        if unobserved.get(c) and entry["status"] != "unconstrained":
            entry["status"] = "unconstrained"
            entry["reason"] = f"the rig's motion ({kind['kind']}) leaves unobserved: " + "; ".join(
                _describe(u) for u in unobserved[c]
            )
        if entry["linked_by"] == "motion only" and kind["kind"] == "still":
            entry["status"] = "unconstrained"
            entry["reason"] = (
                "no chain of shared views joins it to the reference camera: only the rig's "
                "motion can link it, and the rig has stood still"
            )
        if entry["status"] == "unconstrained":
            entry["unobserved"] = unobserved.get(c, [])
            entry["advice"] = _advice(kind)
        if unobserved.get(c):
            out[c] = hold_unobserved(E_start[c], E[c], unobserved[c])
    return out


# --------------------------------------------------------------------------------------------
# the solve


@dataclass
class MotionResult:
    T_ref_cam: list[FloatArray]
    T_world_rig: list[FloatArray]  # T_rig0_rigt per step
    cov: list[FloatArray]
    stats: dict[str, Any] = field(default_factory=dict)


def solve_motion(
    steps: list[RigBatch],
    E_init: list[FloatArray],
    X_init: list[FloatArray],
    options: MotionSolveOptions | None = None,
    E_prior: list[FloatArray] | None = None,
    prior_scale: list[float] | None = None,
) -> MotionResult:
    """Refine every camera's extrinsics ``T_ref_cam`` and the rig pose of every step from
    ``E_init`` (per camera) and ``X_init`` (``T_rig0_rigt`` per step; the first is the gauge and is
    held at the identity). ``steps``: one single-frame batch per step. ``E_prior`` (default
    ``E_init``) anchors the weak extrinsic priors; ``prior_scale`` (per camera, default 1) scales
    their sigmas (below 1 holds a camera whose extrinsics are known). Stats as the batch solve's, with
    ``camera_status`` from the motion's information and ``motion`` (how the rig moved)."""
    opt = options or MotionSolveOptions()
    so = opt.solve
    tune_process()  # one BLAS thread, as the batch solve (see threads.py)
    t0, c0 = time.perf_counter(), time.process_time()
    batch, views = view_batch(steps)
    n, T_n, ref = views.n_cameras, views.n_steps, views.reference
    if len(E_init) != n or len(X_init) != T_n:
        raise ValueError(f"E_init, X_init: expected {n} extrinsics and {T_n} rig poses")
    if T_n < 2:
        raise ValueError("steps: a moving rig needs at least 2 steps")
    E = [invert(E_init[ref]) @ Ec for Ec in E_init]
    X0 = invert(X_init[0])
    X = [X0 @ Xt for Xt in X_init]
    E_start = list(E)
    prior = [invert((E_prior or E_init)[ref]) @ P for P in (E_prior or E_init)]
    a_opt = replace(
        so.effective_association, points_per_pair=opt.points_per_pair, source_points=opt.source_points
    )
    measured = prepare(batch, a_opt, so.noise, np.random.default_rng(so.seed))
    problem = _Problem(batch=batch, views=views, measured=measured, opt=opt)
    timing = {"setup": time.perf_counter() - t0, "associate": 0.0, "optimize": 0.0, "status": 0.0}
    t_a = time.perf_counter()
    wide = problem.associate(views.poses(X, E), WIDE)
    start_median = _depth_median(wide, views.poses(X, E))
    timing["associate"] += time.perf_counter() - t_a
    levels = list(so.stages)
    if so.schedule == "fine":
        stages = levels[-1:]
    elif so.schedule == "coarse" or start_median is None or start_median > so.rough_median_m:
        stages = levels
    else:
        stages = levels[1:]
    priors = gtsam.NonlinearFactorGraph()
    priors.add(gauge_prior_factor(rig_key(0), so.noise))
    priors.add(gauge_prior_factor(pose_key(ref), so.noise))
    for c in range(n):
        if c != ref:
            scale = prior_scale[c] if prior_scale is not None else 1.0
            priors.add(pose_prior_factor(pose_key(c), pose_from_matrix(prior[c]), so.noise, scale))
    iterations = outer = 0
    failures: list[str] = []
    assoc = wide
    built: tuple[Stage, Association, gtsam.NonlinearFactorGraph, dict[str, Any]] | None = None
    for stage in stages:
        chosen: list[tuple[int, int]] | None = None
        for _ in range(min(stage.outer_iterations, opt.max_outer_per_stage)):
            outer += 1
            t_a = time.perf_counter()
            assoc = problem.associate(views.poses(X, E), stage, chosen)
            chosen = assoc.pairs
            data, info = problem.data_graph(stage, assoc)
            built = (stage, assoc, data, info)
            graph = gtsam.NonlinearFactorGraph()
            graph.push_back(data)
            graph.push_back(priors)
            timing["associate"] += time.perf_counter() - t_a
            t_o = time.perf_counter()
            optimizer = _lm(graph, _values(X, E), so, max(stage.lm_iterations, opt.lm_iterations))
            try:
                result = optimizer.optimize()
            except RuntimeError as exc:
                failures.append(f"stage gate {stage.gate_m} m: {str(exc).splitlines()[0]}")
                break
            timing["optimize"] += time.perf_counter() - t_o
            iterations += optimizer.iterations()
            X_new = [matrix_from_pose(result.atPose3(rig_key(t))) for t in range(T_n)]
            E_new = [matrix_from_pose(result.atPose3(pose_key(c))) for c in range(n)]
            if stage.max_step_deg > 0:
                bound = (opt.step_scale * stage.max_step_deg, opt.step_scale * stage.max_step_m)
                X_new = [_limit_step(a, b, *bound) for a, b in zip(X, X_new, strict=True)]
                E_new = [_limit_step(a, b, *bound) for a, b in zip(E, E_new, strict=True)]
            steps_px = [_step_px(a, b) for a, b in zip(X + E, X_new + E_new, strict=True)]
            X, E = X_new, E_new
            tol = stage.tolerance_scale  # the coarse levels end at a multiple of the bounds
            if (
                max(s[0] for s in steps_px) < tol * so.convergence_rot_deg
                and max(s[1] for s in steps_px) < tol * so.convergence_trans_m
            ):
                break
    t_s = time.perf_counter()
    # the status on the last association (its rows frozen, as LM saw them) at the final estimate
    W = views.poses(X, E)
    if built is not None and built[0] is stages[-1] and built[1] is assoc:
        data, info = built[2], built[3]  # the graph LM last solved on: the same rows and factors
    else:
        data, info = problem.data_graph(stages[-1], assoc)
    values = _values(X, E)
    linear = data.linearize(values)  # once, for the status and the marginals
    H = extrinsic_information(data, values, views, linear=linear)
    # camera-level links: overlap between different cameras (at any steps), and motion (each
    # camera's own views over several steps, as the reference's are)
    view_pairs = info["view_pairs"]
    overlap = {(views.cam(a), views.cam(b)) for a, b in view_pairs if views.cam(a) != views.cam(b)}
    moving = {views.cam(a) for a, b in view_pairs if views.cam(a) == views.cam(b)}
    links = camera_links(overlap, moving, ref)
    points: dict[int, int] = {}
    for (i, j), chk in assoc.depth.items():
        if chk.points is not None:
            for v in (i, j):
                points[views.cam(v)] = points.get(views.cam(v), 0) + len(chk.points.X)
    ids = steps[0].camera_ids
    status = camera_status(H, E, links, ref, ids, so, points)
    t_v = time.perf_counter()
    evidence_pairs: dict[str, Any] = {}
    if so.verdict and n > 1:
        evidence, evidence_pairs = motion_evidence(batch, views, W, view_pairs, ids)
        status = verdict(status, evidence, ids, ref, links)
    timing["verdict"] = time.perf_counter() - t_v
    kind = motion_kind(X)
    E = motion_status(status, H, E, E_start, overlap, moving, kind, ref, ids, opt)
    full = gtsam.GaussianFactorGraph()
    full.push_back(linear)
    full.push_back(priors.linearize(values))
    covs = []
    try:
        marg = gtsam.Marginals(full, values)
        covs = [np.asarray(marg.marginalCovariance(pose_key(c))) for c in range(n)]
    except RuntimeError:
        covs = [np.full((6, 6), np.nan) for _ in range(n)]
    covs = with_floor(
        covs, [measured.sources[views.view(0, c)] for c in range(n)], ref, so.noise.systematic_relative
    )
    timing["status"] = time.perf_counter() - t_s
    after = _depth_median(assoc, W)
    if not len(rows_of(assoc, "depth")):
        failures.append("no depth point was associated between any two views")
    cross = sorted({(a, b) for a, b in view_pairs if views.cam(a) != views.cam(b)})
    stats: dict[str, Any] = {
        "batches": 1,
        "frames": T_n,
        "steps": T_n,
        "factors": {k: info.get(k, 0) for k in ("depth", "photo", "points", "photo_points")},
        "view_pairs": len(view_pairs),
        "cross_camera_view_pairs": [f"{batch.camera_ids[a]}-{batch.camera_ids[b]}" for a, b in cross],
        "pairs": sorted({f"{ids[a]}-{ids[b]}" for a, b in overlap}),
        "iterations": iterations,
        "outer_iterations": outer,
        "stages": [f"{s.gate_m:g} m/{s.photo}" for s in stages],
        "start_median_depth_m": start_median,
        "final_error": float(data.error(values)),
        "seconds": time.perf_counter() - t0,
        "cpu_seconds": time.process_time() - c0,
        "seconds_by_phase": timing,
        "residual_medians_before": {"depth_m": start_median},
        "residual_medians_after": {"depth_m": after},
        "camera_status": status,
        "unconstrained": [cid for cid, s in status.items() if s["status"] == "unconstrained"],
        "weak": [cid for cid, s in status.items() if s["status"] == "weak"],
        "inconsistent": [cid for cid, s in status.items() if s["status"] == "inconsistent"],
        "evidence_view_pairs": evidence_pairs,
        "motion": kind,
        "rig_path": [Xt.tolist() for Xt in X],
        "failures": failures,
        "notes": [],
    }
    return MotionResult(T_ref_cam=E, T_world_rig=X, cov=covs, stats=stats)


# --------------------------------------------------------------------------------------------
# out of a wrong basin


HELD_PRIOR_SCALE = 0.01  # prior sigma scale of the cameras held at their solution in an escape


def _cameras(steps: list[RigBatch], keep: list[int]) -> list[RigBatch]:
    """``steps`` with only the cameras ``keep`` (the reference among them)."""
    return [
        RigBatch(
            camera_ids=[b.camera_ids[c] for c in keep],
            K=[b.K[c] for c in keep],
            reference=keep.index(b.reference),
            depths=[b.depths[c] for c in keep],
            images=[b.images[c] for c in keep],
            n_frames=b.n_frames,
        )
        for b in steps
    ]


def _inconsistent(res: MotionResult) -> list[str]:
    return [cid for cid, st in res.stats["camera_status"].items() if st["status"] == "inconsistent"]


def solve_motion_checked(
    steps: list[RigBatch],
    E_init: list[FloatArray],
    X_init: list[FloatArray],
    options: MotionSolveOptions | None = None,
) -> MotionResult:
    """:func:`solve_motion`, then, where the images find cameras ``inconsistent`` (a wrong basin:
    one camera's poor start drags the rig, the others' cross-time pairs still agreeing), an
    escape: the rig solved without them from the first solve's result (the others' extrinsics and
    the rig path: their start is the first solve's, a few outer iterations from its end;
    a camera found inconsistent there joins them, and the rest is solved again), then they are
    re-solved with the others held there, from their solved extrinsics and then from their
    start; the first result whose every camera the images agree with is kept, else the first
    solve's, with every camera found inconsistent on the way named so. ``stats.escape`` says
    what each try gave."""
    opt = options or MotionSolveOptions()
    res = solve_motion(steps, E_init, X_init, opt)
    ids = steps[0].camera_ids
    n, ref = len(ids), steps[0].reference
    first = _inconsistent(res)
    if not first or not opt.solve.verdict:
        return res
    t0, c0 = time.perf_counter(), time.process_time()
    bad = [ids.index(cid) for cid in first]
    tries: list[dict[str, Any]] = []
    out = res
    rest: MotionResult | None = None
    while True:
        keep = [c for c in range(n) if c not in bad]
        try:
            rest = solve_motion(_cameras(steps, keep), [res.T_ref_cam[c] for c in keep], res.T_world_rig, opt)
        except (RuntimeError, ValueError) as exc:
            tries.append({"without": [ids[c] for c in bad], "failed": str(exc).splitlines()[0]})
            rest = None
            break
        more = _inconsistent(rest)
        tries.append({"without": [ids[c] for c in bad], "inconsistent": more})
        if not more:
            break
        bad += [ids.index(cid) for cid in more]
    if rest is not None:
        held = {c: rest.T_ref_cam[k] for k, c in enumerate(keep)}
        scale = [HELD_PRIOR_SCALE if c in held and c != ref else 1.0 for c in range(n)]
        for name, start in (("solved", res.T_ref_cam), ("start", E_init)):
            E0 = [held[c] if c in held else start[c] for c in range(n)]
            try:
                again = solve_motion(steps, E0, rest.T_world_rig, opt, prior_scale=scale)
            except (RuntimeError, ValueError) as exc:
                tries.append({"start": name, "failed": str(exc).splitlines()[0]})
                continue
            left = _inconsistent(again)
            shift = {
                ids[c]: [
                    rotation_angle_deg(res.T_ref_cam[c][:3, :3].T @ again.T_ref_cam[c][:3, :3]),
                    1e3 * float(np.linalg.norm(res.T_ref_cam[c][:3, 3] - again.T_ref_cam[c][:3, 3])),
                ]
                for c in bad
            }
            tries.append({"start": name, "inconsistent": left, "shift_deg_mm": shift})
            if not left and not again.stats["failures"]:
                # the held cameras' covariance from the solve that placed them (the hold's prior
                # would shrink it)
                for k, c in enumerate(keep):
                    again.cov[c] = rest.cov[k]
                out = again
                break
    if out is res:
        for c in bad:
            entry = res.stats["camera_status"][ids[c]]
            if entry["status"] in ("ok", "weak"):
                entry["status"] = "inconsistent"
                entry["reason"] = (
                    f"its images are misregistered with the others' once {', '.join(first)} "
                    "is solved apart: the solve likely ended in a wrong basin"
                )
                entry["help"] = HELP["inconsistent"]
        res.stats["inconsistent"] = _inconsistent(res)
    out.stats["escape"] = {
        "inconsistent": [ids[c] for c in bad],
        "tries": tries,
        "escaped": out is not res,
        "first_solve_seconds": res.stats["seconds"],
        "first_solve_cpu_seconds": res.stats["cpu_seconds"],
        # the escape's solves, the kept one among them
        "seconds": time.perf_counter() - t0,
        "cpu_seconds": time.process_time() - c0,
    }
    return out


# --------------------------------------------------------------------------------------------
# initialization from the cameras' own motion


GIVEN_MOTION_BOUND = (5.0, 0.15)  # deg, m: the motion residual of a given placement that rejects it
# (a placement 180 deg off leaves 0.3-1.5 m; priors 1.1 deg / 50 mm off about 0.03 m)
CLOSURE_AGREEMENT = (1.0, 0.05)  # deg, m: a cross-time alignment this close to the placement kept
# is a loop closure of the rig path (the alignments of one camera spread 10-30 mm around it)
CLOSING_AGREEMENT = (1.0, 0.1)  # deg, m: ... and one closing a chain of placements, off by what
# the chain accumulated
CLOSING_MIN_POINTS = 60  # a closing view pair's probe points that agree, both ways (of 400)


def _one_camera(steps: list[RigBatch], c: int) -> list[RigBatch]:
    return [
        RigBatch(
            camera_ids=[b.camera_ids[c]],
            K=[b.K[c]],
            reference=0,
            depths=[b.depths[c]],
            images=[b.images[c]],
            n_frames=1,
        )
        for b in steps
    ]


def camera_trajectory(
    steps: list[RigBatch],
    c: int,
    options: MotionSolveOptions | None = None,
    cache: FeatureCache | None = None,
) -> tuple[list[FloatArray], dict[str, Any]]:
    """Camera ``c``'s own poses ``T_c0_ct`` over the steps: PnP between consecutive steps,
    chained, then refined by the depth + photometric alignment of all its steps together
    (``cache``: the captures' features, detected once for the initialization)."""
    opt = options or MotionSolveOptions()
    P, failed = pnp_chain(steps, c, opt, cache)
    res = solve_motion(_one_camera(steps, c), [np.eye(4)], P, opt)
    return res.T_world_rig, {"pnp_failed_steps": failed, "seconds": res.stats["seconds"]}


def pnp_chain(
    steps: list[RigBatch], c: int, opt: MotionSolveOptions, cache: FeatureCache | None = None
) -> tuple[list[FloatArray], list[int]]:
    """Camera ``c``'s poses ``T_c0_ct`` by PnP between consecutive steps, chained (a failed step
    keeps the last step's motion), and the steps that failed."""
    P = [np.eye(4)]
    failed = []
    for t in range(1, len(steps)):
        D = pnp_step(steps[t - 1], steps[t], c, opt.solve.noise, cache=cache)
        if D is None:
            failed.append(t)
            D = np.eye(4) if len(P) < 2 else invert(P[-2]) @ P[-1]  # keep the last step's motion
        P.append(P[-1] @ D)
    return P, failed


def initialize_motion(
    steps: list[RigBatch],
    options: MotionSolveOptions | None = None,
    E_given: list[FloatArray | None] | None = None,
    verify_given: bool = False,
) -> tuple[list[FloatArray], list[FloatArray], dict[str, Any]]:
    """Initial extrinsics and rig path from the cameras' own motion: every camera's trajectory
    (:func:`camera_trajectory`), hand-eye for every camera that ``E_given`` does not place, then
    the joint hand-eye of every camera's odometry for the extrinsics and the rig path (where every
    camera is given: the others' PnP chains, for the rig path alone); where the motion was a
    rotation about one axis only, the translation along it that agrees most with the cameras
    already placed (cross-time overlap); each such camera placed across time
    (:func:`_place_across_time`) and the joint hand-eye solved again with the alignments as loop
    closures (:func:`_closing_pairs` closes the ring).
    With ``verify_given`` (placements estimated from the first step's images), a given camera
    whose own motion contradicts its placement by more than ``GIVEN_MOTION_BOUND`` (median over
    the pairs of steps) is placed from the motion instead (``stats.rejected_given``).
    Returns ``(E, X, stats)``."""
    opt = options or MotionSolveOptions()
    tune_process()
    t0, c0 = time.perf_counter(), time.process_time()
    batch0 = steps[0]
    n, ref = len(batch0.camera_ids), batch0.reference
    given = list(E_given or [None] * n)
    trajectories, traj_stats = [], {}
    cache = FeatureCache()  # each capture's keypoints, for the odometry and the matches across time
    for c in range(n):
        own = given[c] is None or c == ref or verify_given
        P, st = camera_trajectory(steps, c, opt, cache) if own else ([], {})
        trajectories.append(P)
        traj_stats[batch0.camera_ids[c]] = st
    X = trajectories[ref]
    rejected: dict[str, Any] = {}
    for c in range(n):
        T_given = given[c]
        if c == ref or T_given is None or not verify_given:
            continue
        rot, trans = motion_residuals(X, trajectories[c], T_given)
        if rot > GIVEN_MOTION_BOUND[0] or trans > GIVEN_MOTION_BOUND[1]:
            # the camera's own motion contradicts where the first step's images put it (a wall
            # registered to the opposite one): placed from the motion instead
            rejected[batch0.camera_ids[c]] = {"rot_residual_deg": rot, "trans_residual_m": trans}
            given[c] = None
        else:
            trajectories[c] = []  # placed: the joint hand-eye leaves it out, as without the check
    E: list[FloatArray | None] = [np.eye(4) if c == ref else given[c] for c in range(n)]
    handeye: dict[str, Any] = {}
    joint_stats: dict[str, Any] = {}
    loop_stats: dict[str, Any] = {}
    axes: dict[int, FloatArray] = {}
    for c in range(n):
        if E[c] is not None:
            continue
        he = hand_eye(X, trajectories[c])
        E[c] = he.T_ref_cam
        handeye[batch0.camera_ids[c]] = {
            "rot_residual_deg": he.rot_residual_deg,
            "trans_residual_m": he.trans_residual_m,
            "planar_axis": None if he.planar_axis is None else he.planar_axis.tolist(),
        }
        if he.planar_axis is not None:
            axes[c] = he.planar_axis
    if not handeye and opt.init_rig_hand_eye and n > 1:
        # every camera given: the rig path from all the cameras' motion all the same, the others'
        # PnP chains beside the reference's refined trajectory, the given extrinsics the start
        # (and kept): one poor step of the reference's odometry is outvoted (measured: seed 107's
        # step 4, 0.58 deg / 36 mm, left the rig solve in a wrong basin from 1.1 deg / 50 mm priors)
        chains = {c: trajectories[c] or pnp_chain(steps, c, opt, cache)[0] for c in range(n)}
        joint = rig_hand_eye(chains, ref, {c: E[c] for c in range(n) if c != ref})  # type: ignore[misc]
        X = joint.T_rig0_rigt
        joint_stats = {batch0.camera_ids[int(c)]: st for c, st in joint.stats.items()}
    if handeye and opt.init_rig_hand_eye:
        moved = {c: trajectories[c] for c in range(n) if trajectories[c]}
        joint = rig_hand_eye(moved, ref, {c: E[c] for c in moved if c != ref})  # type: ignore[misc]
        X = joint.T_rig0_rigt
        for c, T in joint.T_ref_cam.items():
            E[c] = T
        joint_stats = {batch0.camera_ids[int(c)]: st for c, st in joint.stats.items()}
    todo = {c for c in range(n) if given[c] is None and c != ref}
    if todo:
        batch, views = view_batch(steps)
        a_opt = replace(opt.solve.effective_association, source_points=opt.source_points)
        measured = prepare(batch, a_opt, opt.solve.noise, np.random.default_rng(opt.solve.seed))
        placed = set(range(n)) - todo
        by_motion = sorted(todo)
        closures: list[Closure] = []
        while todo:
            best: tuple[int, float, list[tuple[int, int]]] | None = None
            for c in sorted(todo):
                pairs = [
                    (views.view(u, d), views.view(t, c))
                    for t in range(views.n_steps)
                    for u in range(views.n_steps)
                    for d in sorted(placed)
                ]

                def poses(h: float, c: int = c) -> list[FloatArray]:
                    Ec = [rotate_axis(E[d], axes[c], h) if d == c else E[d] for d in range(n)]  # type: ignore[arg-type]
                    return views.poses(X, Ec)  # type: ignore[arg-type]

                h = 0.0
                if c in axes:  # planar motion: first the offset along the axis that agrees most
                    h, _ = search_along(batch, measured, poses, axes[c], pairs + [(b, a) for a, b in pairs])
                W = poses(h)
                # each pair's points both ways: one pass over the pairs and their reverses
                both_ways = DepthAgreement(batch, measured, pairs + [p[::-1] for p in pairs]).counts(W, 0.3)
                scored = sorted(
                    ((int(both_ways[k] + both_ways[k + len(pairs)]), p) for k, p in enumerate(pairs)),
                    reverse=True,
                )
                score = float(scored[0][0]) if scored else 0.0
                if best is None or score > best[1]:
                    k = opt.init_pnp_pairs
                    # the pairs that agree most, then those that look the same way from nearby
                    # (a rotation is usually better known than a translation)
                    cand = [p for sc, p in scored[:k] if sc > 0]
                    cand += [p for p in _facing_pairs(W, pairs) if p not in cand][:k]
                    best = (c, score, cand)
                if c in axes:
                    E[c] = rotate_axis(E[c], axes[c], h)  # type: ignore[arg-type]
                    handeye[batch0.camera_ids[c]]["along_axis_m"] = h
            assert best is not None
            c, _score, cand = best
            known = [e if e is not None else np.eye(4) for e in E]
            info_c = handeye[batch0.camera_ids[c]]
            E[c], found = _place_across_time(
                steps, batch, measured, views, X, known, c, cand, opt, info_c, cache
            )
            closures += found
            placed.add(c)
            todo.discard(c)
        known = [e if e is not None else np.eye(4) for e in E]  # every camera placed by now
        closing = _closing_pairs(steps, batch, measured, views, X, known, by_motion, closures, opt)
        closures += closing
        moved = {c: trajectories[c] for c in range(n) if trajectories[c]}
        if closures and opt.init_rig_hand_eye and len(moved) > 1:
            # the rig path and the placed extrinsics again, the cross-time alignments as loop
            # closures: the odometry's drift over the steps between two views is what their
            # placement inherits (measured: 15-35 mm on outward rigs), and the closures tie it
            held = {c: known[c] for c in range(n) if c not in moved}
            again = rig_hand_eye(
                moved, ref, {c: known[c] for c in moved if c != ref}, closures=closures, held=held
            )
            X = again.T_rig0_rigt
            for c, T in again.T_ref_cam.items():
                E[c] = T
            loop_stats = {"closures": again.closures, "closing_pairs": len(closing)}
    stats = {
        "trajectories": traj_stats,
        "hand_eye": handeye,
        "rig_hand_eye": joint_stats,
        "loop_closure": loop_stats,
        "rejected_given": rejected,
        "seconds": time.perf_counter() - t0,
        "cpu_seconds": time.process_time() - c0,
    }
    return [e if e is not None else np.eye(4) for e in E], X, stats


def _place_across_time(
    steps: list[RigBatch],
    batch: RigBatch,
    measured: Measured,
    views: Views,
    X: list[FloatArray],
    E: list[FloatArray],
    c: int,
    candidates: list[tuple[int, int]],
    opt: MotionSolveOptions,
    info: dict[str, Any],
    cache: FeatureCache | None = None,
) -> tuple[FloatArray, list[Closure]]:
    """Camera ``c``'s extrinsics from keypoints matched across time: for the best-overlapping
    candidate view pairs (a view of a placed camera d at step u, a view of c at step t) PnP gives
    c's view in the other's frame, so ``E_c = X_t^-1 X_u E_d T``. The hand-eye estimate (on the
    first candidate pair) and the keypoint estimates that agree most are each aligned by the
    depth + photometric solve on their own pair, and the aligned one on which most points of c's
    views land on the placed cameras' depth within 3 cm across the candidate pairs is kept (where
    no alignment converges, the estimate that agrees most as it is). Returns it with the
    alignments that agree with it (``CLOSURE_AGREEMENT``) as loop closures of the rig path."""
    found: list[tuple[FloatArray, int]] = []
    source: dict[int, tuple[int, int]] = {}
    for a, b in candidates:
        d, u, t = views.cam(a), views.step(a), views.step(b)
        out = pnp_views(steps[u], d, steps[t], c, opt.solve.noise, cache=cache)
        if out is not None:
            T_a_b, inliers = out
            found.append((invert(X[t]) @ X[u] @ E[d] @ T_a_b, inliers))
            source[id(found[-1][0])] = (a, b)
    both = DepthAgreement(batch, measured, candidates + [(b, a) for a, b in candidates])

    def score(Ec: FloatArray) -> int:
        return int(both.counts(views.poses(X, [Ec if k == c else E[k] for k in range(len(E))]), 0.03).sum())

    scored = sorted(((score(T), k, T) for T, k in found), key=lambda x: (-x[0], -x[1]))
    own = score(E[c])
    info["cross_time_pnp"] = [[k, sc] for sc, k, _ in scored]
    info["hand_eye_agreeing_points"] = own
    # every estimate (the hand-eye on the pair that agrees most with it, each keypoint estimate on
    # its own pair) refined by the depth + photometric alignment, and the one that agrees most
    # after its refinement kept: a keypoint estimate from a far pair can be 100 mm off and still
    # land within a few centimetres once aligned, where its raw score put it behind a closer one
    tries = [(candidates[0], E[c], "hand-eye")] if candidates else []
    tries += [(source[id(T)], T, "keypoints across time") for _, _, T in scored[: opt.init_pnp_pairs]]
    done: dict[tuple[int, int], tuple[int, FloatArray]] = {}  # each pair's best alignment
    best, best_score, best_name = E[c], -1, ""
    for pair, start, name in tries:
        refined = _refine_pair(steps, views, X, E, c, pair, start, opt)
        if refined is None:
            continue
        sc = score(refined)
        if pair not in done or sc > done[pair][0]:
            done[pair] = (sc, refined)
        if sc > best_score:
            best, best_score, best_name = refined, sc, name
    if best_score >= 0:
        info["placed_by"] = f"{best_name}, refined by the depth + photometric alignment"
        # the alignments that agree with the one kept: loop closures of the rig path
        closures = [
            _closure(views, X, E, c, pair, T)
            for pair, (_, T) in done.items()
            if views.step(pair[0]) != views.step(pair[1])
            and all(x < bound for x, bound in zip(_apart(best, T), CLOSURE_AGREEMENT, strict=True))
        ]
        return best, closures
    # no alignment converged: the estimate that agrees most as it is
    if not scored or scored[0][0] <= own:
        info["placed_by"] = "hand-eye"
        return E[c], []
    info["placed_by"] = "keypoints across time"
    return scored[0][2], []


def _apart(T_a: FloatArray, T_b: FloatArray) -> tuple[float, float]:
    """Rotation (deg) and translation (m) between two extrinsics of one camera."""
    return rotation_angle_deg(T_a[:3, :3].T @ T_b[:3, :3]), float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))


def _closure(
    views: Views, X: list[FloatArray], E: list[FloatArray], c: int, pair: tuple[int, int], T: FloatArray
) -> Closure:
    """The loop closure of camera ``c``'s extrinsics ``T`` aligned on the cross-time view pair
    ``pair`` (another camera's view ``a``, one of ``c``'s ``b``): ``b`` registered in ``a``."""
    a, b = pair
    d, u, t = views.cam(a), views.step(a), views.step(b)
    return Closure(d, u, c, t, invert(X[u] @ E[d]) @ X[t] @ T)


def _closing_pairs(
    steps: list[RigBatch],
    batch: RigBatch,
    measured: Measured,
    views: Views,
    X: list[FloatArray],
    E: list[FloatArray],
    cameras: list[int],
    closures: list[Closure],
    opt: MotionSolveOptions,
) -> list[Closure]:
    """More loop closures once every camera is placed: each camera of ``cameras`` (placed across
    time, each against the cameras placed before it) aligned on its best cross-time view pair with
    every other camera it has no closure with yet (where at least ``CLOSING_MIN_POINTS`` of the
    pair's probe points agree both ways within 30 cm), kept where the alignment lands within
    ``CLOSING_AGREEMENT`` of its placement. A ring placed camera by camera is a chain until its
    last camera is tied to the first: what the chain accumulated (measured: 47 mm at its end,
    held-out seed 144) is what this closure shows."""
    linked = {(cl.cam_a, cl.cam_b) for cl in closures} | {(cl.cam_b, cl.cam_a) for cl in closures}
    out: list[Closure] = []
    W = views.poses(X, E)
    for c in cameras:
        for d in range(views.n_cameras):
            if d == c or (d, c) in linked:
                continue
            pairs = [
                (views.view(u, d), views.view(t, c))
                for t in range(views.n_steps)
                for u in range(views.n_steps)
                if u != t
            ]
            both = DepthAgreement(batch, measured, pairs + [p[::-1] for p in pairs]).counts(W, 0.3)
            k = int(np.argmax(both[: len(pairs)] + both[len(pairs) :]))
            if both[k] + both[k + len(pairs)] < CLOSING_MIN_POINTS:
                continue
            a, b = pairs[k]
            refined = _refine_pair(steps, views, X, E, c, (a, b), E[c], opt)
            if refined is None or any(
                x > bound for x, bound in zip(_apart(E[c], refined), CLOSING_AGREEMENT, strict=True)
            ):
                continue
            out.append(_closure(views, X, E, c, (a, b), refined))
            linked |= {(c, d), (d, c)}
    return out


def _refine_pair(
    steps: list[RigBatch],
    views: Views,
    X: list[FloatArray],
    E: list[FloatArray],
    c: int,
    pair_ab: tuple[int, int],
    top: FloatArray,
    opt: MotionSolveOptions,
) -> FloatArray | None:
    """``top`` (camera c's extrinsics from the cross-time view pair ``pair_ab``) refined by the
    batch solve on that view pair alone (the other camera's view held as the reference)."""
    a, b = pair_ab
    d, u, t = views.cam(a), views.step(a), views.step(b)
    pair = RigBatch(
        camera_ids=["a", "b"],
        K=[steps[u].K[d], steps[t].K[c]],
        reference=0,
        depths=[steps[u].depths[d], steps[t].depths[c]],
        images=[steps[u].images[d], steps[t].images[c]],
        n_frames=1,
    )
    T_a_b = invert(X[u] @ E[d]) @ X[t] @ top
    try:
        # its pose alone is used: no pattern check (a second solve that changes no pose)
        res = solve_batch(pair, [np.eye(4), T_a_b], replace(opt.solve, pattern_check=False))
    except (RuntimeError, ValueError):
        return None
    if res.stats["failures"]:
        return None
    out: FloatArray = invert(X[t]) @ X[u] @ E[d] @ res.T_ref_cam[1]
    return out


def _facing_pairs(W: list[FloatArray], pairs: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """``pairs`` of views ranked by how alike they look: the angle between their optical axes
    plus 10 deg per metre between them."""

    def cost(p: tuple[int, int]) -> float:
        a, b = W[p[0]], W[p[1]]
        ang = float(np.degrees(np.arccos(np.clip(a[:3, 2] @ b[:3, 2], -1.0, 1.0))))
        return ang + 10.0 * float(np.linalg.norm(a[:3, 3] - b[:3, 3]))

    return sorted(pairs, key=cost)
