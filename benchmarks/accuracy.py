"""Accuracy benchmark in the shape of Table III of the GMAC paper, with the worst camera and a scaling table.

For every scene it scores the initial poses (``prior``), four ablations (``No RC``:
``use_reprojection=False``, ``No MC``: ``use_cycle=False``, ``No KP``: ``use_keypoints=False``,
``No photo``: ``use_photo=False``) and the full method (the default ``SolveOptions``) against the
ground truth:

* rotation error (deg) and translation error (mm): the mean over the non-reference cameras (then
  the mean over seeds) and the worst camera (the worst over the non-reference cameras and seeds);
* the solve's seconds (mean over seeds);
* the median |depth disagreement| between the cameras' depth maps (mm) and the band-passed image
  NCC between cameras carried by depth (:func:`gmac_graph.measure.metrics.image_agreement`; 1 is perfect),
  each under the ground-truth poses (``GT``) and under the row's poses (``est``);
* the cameras the solve flagged in ``stats["camera_status"]`` (weak, unconstrained, summed over
  seeds) and its failed stages (``stats["failures"]``);
* on synthetic rigs, the gain over the prior, ``1 - err / prior_err`` (%), from the seed means.

``--rows`` adds ``stream``: the stream engine (``gmac calibrate --stream``, one batch per frame)
from the scene's priors; with it every row's published translation 1-sigma (median over the
cameras) and its worst translation error over its camera's sigma are given.

Scenes (``--only`` takes these names):

* synthetic rigs, 6 cameras x 2 frames at 640x480, structured-light depth noise, priors exactly
  1.1 deg / 50 mm off, seeds 100, 101, ...: ``inward``, ``inward60`` (an inward rig with 60 deg
  between neighbouring cameras: 300 deg around, little overlap), ``bar``, ``outward``, each clean
  and with every sensor artefact of :mod:`gmac_graph.synthetic.artefacts` (``inward+art``, ``inward60+art``,
  ``bar+art``, ``outward100+art``: the outward rig with a 100 deg field of view);
* the three TUM RGB-D fr3/cabinet segments (``seg_a``, ``seg_b``, ``seg_c``) from their own
  scene priors (``calibrate_scene(scene, options, prior="scene")``).

The scaling table (``--scaling``, and part of the default full run) times one full batch solve of
an inward rig of 4 / 8 / 12 / 24 cameras x 2 frames at 640x480 (first seed), with the pairs the
association kept beside the n(n-1) ordered pairs, and the mean / worst errors.

Usage::

    .venv/bin/python benchmarks/accuracy.py [--seeds N] [--rough] [--quick] [--scaling] [--motion]
                                            [--markdown] [--only NAMES] [--frames 2,4,8]
    .venv/bin/python benchmarks/accuracy.py --motion-stream [--stream-steps 200] [--seeds N]

Without ``--quick``, ``--only`` or ``--scaling`` every scene and the scaling table run.
``--quick``: one seed, the prior and full rows, the clean ``inward``, ``bar`` and ``outward`` rigs and
``inward+art`` (a smoke test; with ``--scaling`` the scaling table has 4 and 8 cameras only).
``--scaling`` alone runs the scaling table only; with ``--only`` it runs those scenes as well.

The motion table (``--motion``, and part of the default full run; issue 22) calibrates moving rigs
of :mod:`gmac_graph.synthetic.motion` through ``calibrate_moving_scene`` (what ``gmac calibrate``
does with a scene that says ``rig_motion: "moving"``): 4 cameras facing outward 90 deg apart with a
60 deg field of view (no two share a view at any instant; ``mixed``: two pairs 45 deg apart), 10
steps of 0.2 m and 12 deg of yaw on average, at 320x240; from the scene's priors (1.1 deg / 50 mm
off) and from none (the features prior places no camera of an outward rig: odometry, hand-eye and
keypoints across time do); and on a straight line (degenerate: exit 3, the unobserved directions
named). ``start``: the initial extrinsics' errors; ``exit``: what ``gmac calibrate`` exits with,
per seed; the verdict's counts over cameras and seeds: right (within 0.2 deg / 6 mm, the issue's
worst-camera bound) or wrong, ``ok`` or flagged (``inconsistent`` / ``unconstrained``: exit 3);
``escapes``: the seeds whose solve found cameras inconsistent, and whether the escape left the
wrong basin (``left``) or kept the first solve (``kept``). ``--motion-cases`` picks cases by name
(separated by ``;``).

The stream table (``--motion-stream``, alone; issue 22) feeds an outward moving rig of
``--stream-steps`` steps (default 200) one step at a time through
:class:`gmac_graph.solve.motion_stream.MotionStream` from the scene's priors: per seed the
bootstrap's CPU seconds, each later step's CPU seconds (median, p95, max, and the last 50 steps
against the first 50: a flat cost is 1), the most variables the smoother held, and the errors at
steps 10, 25, 50, 100 and 200.

The frames table (``--frames 2,4,8``; issue 20): every synthetic scene asked for is built with each
number of frames (the rig fixed, fresh objects in every frame; a rig's first frames are the same
for every count) and solved with each row; the table gives per scene, frame count and row the
mean / worst rotation and translation over the seeds' cameras and the solve's CPU seconds
(``stats["cpu_seconds"]``, mean over seeds), after the per-scene tables (``--frames 4``: one
count, its table too).

Progress goes to stderr; the tables and the summary go to stdout (``--markdown`` for the README). The
header names the machine and its load average: timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gmac_graph.geometry import FloatArray
from gmac_graph.io.scene import Calibration, Scene, SceneError, load_scene
from gmac_graph.measure.metrics import depth_disagreement, gain_corrected, image_agreement, pose_errors
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene, calibrate_stream, initial_poses
from gmac_graph.rig import RigBatch, batch_from_scene
from gmac_graph.solve.engine import EngineOptions
from gmac_graph.synthetic.generator import RigKind, SyntheticOptions, make_rig

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))  # the repository root, for tests.data (where the real scenes are)
from tests import data  # noqa: E402

TUM_DIR = data.TUM

TUM_SEGMENTS: tuple[str, ...] = ("seg_a", "seg_b", "seg_c")
FIRST_SEED = 100


@dataclass(frozen=True)
class RigVariant:
    """A synthetic scene kind: a rig kind with its generator options on top of the defaults."""

    name: str
    kind: RigKind
    description: str
    artefacts: tuple[str, ...] = ()
    fov_deg: float | None = None
    spacing_deg: float | None = None
    n_cameras: int = 6
    dist: tuple[float, ...] = ()
    dist_model: str = "radtan"
    depth_gains: tuple[float, ...] = ()
    depth_sensor_m: tuple[float, float, float] | None = None


# real cameras (issue 20): a 90 deg lens with k1 about -0.3, a 150 deg fisheye, depth gains
LENS_90 = (-0.30, 0.12, 0.0006, -0.0004, -0.01)
FISHEYE_150 = (0.02, -0.006, 0.001, -0.0002)
GAINS_5 = (1.0, 1.01, 0.993, 1.0, 0.99)

SYNTHETIC: tuple[RigVariant, ...] = (
    RigVariant("inward", "inward", "inward rig, clean"),
    RigVariant("inward60", "inward", "inward rig, 60 deg between cameras, clean", spacing_deg=60.0),
    RigVariant("bar", "bar", "forward bar, clean"),
    RigVariant("outward", "outward", "outward ring, clean"),
    RigVariant("inward+art", "inward", "inward rig, all artefacts", artefacts=("all",)),
    RigVariant(
        "inward60+art",
        "inward",
        "inward rig, 60 deg between cameras, all artefacts",
        artefacts=("all",),
        spacing_deg=60.0,
    ),
    RigVariant("bar+art", "bar", "forward bar, all artefacts", artefacts=("all",)),
    RigVariant(
        "outward100+art",
        "outward",
        "outward ring, 100 deg FOV, all artefacts",
        artefacts=("all",),
        fov_deg=100.0,
    ),
)
REAL_CAMERAS: tuple[RigVariant, ...] = (
    RigVariant(
        "bar+lens", "bar", "forward bar of 5, 90 deg lens, k1 -0.3", n_cameras=5, fov_deg=90.0, dist=LENS_90
    ),
    RigVariant("inward+lens", "inward", "inward rig of 6, 90 deg lens, k1 -0.3", fov_deg=90.0, dist=LENS_90),
    RigVariant(
        "bar+fisheye",
        "bar",
        "forward bar of 5, 150 deg fisheye (Kannala-Brandt)",
        n_cameras=5,
        fov_deg=150.0,
        dist=FISHEYE_150,
        dist_model="fisheye",
    ),
    RigVariant(
        "bar+gain", "bar", "forward bar of 5, depth gains 0.99-1.01", n_cameras=5, depth_gains=GAINS_5
    ),
    RigVariant(
        "bar+depthcam",
        "bar",
        "forward bar of 5, depth sensor 25 mm beside colour (not registered)",
        n_cameras=5,
        depth_sensor_m=(0.025, 0.0, 0.0),
    ),
    RigVariant(
        "bar+real",
        "bar",
        "forward bar of 5: 90 deg lens, depth gains, unregistered depth",
        n_cameras=5,
        fov_deg=90.0,
        dist=LENS_90,
        depth_gains=GAINS_5,
        depth_sensor_m=(0.025, 0.0, 0.0),
    ),
)
SYNTHETIC = SYNTHETIC + REAL_CAMERAS
SYNTHETIC_BY_NAME = {v.name: v for v in SYNTHETIC}
QUICK_SCENES = ("inward", "bar", "outward", "inward+art")

# (row name, the row's options from the defaults; None: the prior itself, no solve)
VARIANTS: tuple[tuple[str, Callable[[SolveOptions], SolveOptions] | None], ...] = (
    ("prior", None),
    ("No RC", lambda o: replace(o, use_reprojection=False)),
    ("No MC", lambda o: replace(o, use_cycle=False)),
    ("No KP", lambda o: replace(o, use_keypoints=False)),
    ("No photo", lambda o: replace(o, use_photo=False)),
    ("full", lambda o: o),
    ("No gain", lambda o: replace(o, depth_gain=False)),  # --rows only: depth gains held at 1
    ("field", lambda o: replace(o, depth_field=True)),  # --rows only: each camera's depth-scale field
    # --rows only: the stream engine (gmac calibrate --stream) from the scene's priors, one batch per
    # frame; with it the table gives each row's published translation sigma beside its errors
    ("stream", lambda o: o),
)
DEFAULT_ROWS = tuple(name for name, _ in VARIANTS if name not in ("No gain", "field", "stream"))
QUICK_ROWS = ("prior", "full")

PRIOR_ROT_DEG = 1.1
PRIOR_TRANS_M = 0.05
ROUGH_ROT_DEG = 3.0
ROUGH_TRANS_M = 0.15

SCALING_CAMERAS = (4, 8, 12, 24)
QUICK_SCALING_CAMERAS = (4, 8)
SCALING_FRAMES = 2
SYNTHETIC_FRAMES = 2  # frames per synthetic rig (--frames changes it)

# the summary's targets (issue 10)
SYN_MEAN_ROT_DEG = 0.05
SYN_MEAN_TRANS_MM = 2.0
SYN_WORST_ROT_DEG = 0.1
SYN_WORST_TRANS_MM = 4.0
TUM_TRANS_MM = 15.0
SOLVE_SECONDS_6X2 = 1.0  # median full solve of the 6-camera x 2-frame synthetic rigs
SCALING_SECONDS = {12: 3.0, 24: 6.0}


# ------------------------------------------------------------------------------------------------
# measurements


@dataclass(frozen=True)
class Measurement:
    """One row on one scene instance (one seed)."""

    rot_deg: float  # mean over the non-reference cameras
    trans_mm: float
    worst_rot_deg: float  # worst non-reference camera
    worst_trans_mm: float
    seconds: float
    depth_gt_mm: float
    depth_est_mm: float
    ncc_gt: float
    ncc_est: float
    depth_est_gain_mm: float = float("nan")  # depth_est_mm with the calibration's gains applied
    ncc_est_gain: float = float("nan")  # ... and the image agreement carried by that depth
    weak: int = 0
    unconstrained: int = 0
    failed_stages: int = 0
    gain_err: float = float("nan")  # worst |depth gain - truth| over the cameras (rigs with gains)
    gain_z: float = float("nan")  # ... and the worst |error| / sigma
    sigma_trans_mm: float = float("nan")  # the published 1-sigma in translation, median over the cameras
    trans_z: float = float("nan")  # ... and the worst translation error / its camera's sigma
    cpu_seconds: float = float("nan")  # the solve's CPU seconds (stats["cpu_seconds"])


def _finite(vals: Sequence[float]) -> list[float]:
    return [v for v in vals if math.isfinite(v)]


@dataclass
class RowResult:
    """One row aggregated over seeds: means of the means, worst of the worsts, sums of the flags."""

    name: str
    runs: list[Measurement] = field(default_factory=list)
    failures: int = 0  # solves that raised

    def mean(self, attr: str) -> float:
        vals = _finite([getattr(m, attr) for m in self.runs])
        return float(np.mean(vals)) if vals else float("nan")

    def worst(self, attr: str) -> float:
        vals = _finite([getattr(m, attr) for m in self.runs])
        return float(np.max(vals)) if vals else float("nan")

    def total(self, attr: str) -> int:
        return int(sum(getattr(m, attr) for m in self.runs))

    def flags(self) -> str:
        """The cameras flagged and the stages failed over all seeds, '-' when none."""
        parts = []
        for attr, label in (("weak", "weak"), ("unconstrained", "unc."), ("failed_stages", "failed stage")):
            n = self.total(attr)
            if n:
                parts.append(f"{n} {label}")
        return ", ".join(parts) or "-"


@dataclass
class SceneResult:
    name: str
    synthetic: bool
    description: str
    n_cameras: int
    instances: int
    rows: dict[str, RowResult]
    n_frames: int = SYNTHETIC_FRAMES


@dataclass(frozen=True)
class SceneSpec:
    """A benchmark scene: its name and how to build each instance (one per seed)."""

    name: str
    synthetic: bool
    description: str
    seeds: tuple[int, ...]
    build: Callable[[int], Scene]
    n_frames: int = SYNTHETIC_FRAMES  # synthetic: the frames per rig


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _pose_list(scene: Scene, poses: dict[str, FloatArray]) -> list[FloatArray]:
    return [poses.get(cid, np.eye(4)) for cid in scene.camera_ids]


def _status_counts(stats: dict[str, Any]) -> tuple[int, int, int]:
    """(weak, unconstrained, failed stages) from a solve's stats."""
    status = stats.get("camera_status") or {}
    states = [s.get("status") for s in status.values() if isinstance(s, dict)]
    return states.count("weak"), states.count("unconstrained"), len(stats.get("failures") or [])


@dataclass(frozen=True)
class _Truth:
    """What every row of one scene instance is scored against."""

    gt: dict[str, FloatArray]
    batch: RigBatch
    depth_gt_mm: float
    ncc_gt: float


def _truth(scene: Scene, label: str) -> _Truth:
    if scene.ground_truth is None:
        raise SceneError(f"{label}: the scene has no ground truth to score against")
    gt = scene.ground_truth
    batch = batch_from_scene(scene)
    T_gt = _pose_list(scene, gt)
    depth_gt_mm = 1000.0 * depth_disagreement(batch.K, batch.depths, T_gt)
    ncc_gt = image_agreement(batch.K, batch.depths, batch.images, T_gt)
    return _Truth(gt, batch, depth_gt_mm, ncc_gt)


def score(
    scene: Scene,
    truth: _Truth,
    poses: dict[str, FloatArray],
    seconds: float,
    stats: dict[str, Any],
    calib: Calibration | None = None,
) -> Measurement:
    """One set of poses against the truth (``stats``: the solve's, empty for the prior; ``calib``
    for its depth gains, scored where the scene knows the true ones)."""
    err = pose_errors(truth.gt, poses, scene.reference)
    rot = list(err.rot_deg.values())
    trans = list(err.trans_mm.values())
    T = _pose_list(scene, poses)
    b = truth.batch
    weak, unconstrained, failed_stages = _status_counts(stats)
    gain_err = gain_z = float("nan")
    depth_gain_mm = ncc_gain = float("nan")
    if calib is not None:
        gains = [
            (est.depth_gain, est.depth_offset_m or 0.0) if (est := calib.cameras[c]).depth_gain else None
            for c in scene.camera_ids
        ]
        corrected = gain_corrected(b.depths, gains)
        depth_gain_mm = 1000.0 * depth_disagreement(b.K, corrected, T)
        ncc_gain = image_agreement(b.K, corrected, b.images, T)
    truth_gains = scene.extra.get("depth_gains_truth")
    if calib is not None and truth_gains:
        ref_gain = truth_gains[scene.camera_ids.index(scene.reference)]
        errs = [
            (abs(est.depth_gain - g / ref_gain), est.sigma_depth_gain)
            for cid, g in zip(scene.camera_ids, truth_gains, strict=True)
            if (est := calib.cameras[cid]).depth_gain is not None and cid != scene.reference
        ]
        if errs:
            gain_err = max(e for e, _ in errs)
            z = [e / s for e, s in errs if s is not None and math.isfinite(s) and s > 0]  # the held: none
            gain_z = max(z) if z else float("nan")
    sigma_trans_mm = trans_z = float("nan")
    if calib is not None:
        sig = {c: 1000.0 * calib.cameras[c].sigma_trans_m for c in err.trans_mm}
        fin = [v for v in sig.values() if math.isfinite(v) and v > 0]
        sigma_trans_mm = float(np.median(fin)) if fin else float("nan")
        z = [err.trans_mm[c] / sig[c] for c in err.trans_mm if math.isfinite(sig[c]) and sig[c] > 0]
        trans_z = max(z) if z else float("nan")
    return Measurement(
        rot_deg=err.mean_rot_deg,
        trans_mm=err.mean_trans_mm,
        worst_rot_deg=max(rot) if rot else float("nan"),
        worst_trans_mm=max(trans) if trans else float("nan"),
        seconds=seconds,
        depth_gt_mm=truth.depth_gt_mm,
        depth_est_mm=1000.0 * depth_disagreement(b.K, b.depths, T),
        ncc_gt=truth.ncc_gt,
        ncc_est=image_agreement(b.K, b.depths, b.images, T),
        depth_est_gain_mm=depth_gain_mm,
        ncc_est_gain=ncc_gain,
        weak=weak,
        unconstrained=unconstrained,
        failed_stages=failed_stages,
        gain_err=gain_err,
        gain_z=gain_z,
        sigma_trans_mm=sigma_trans_mm,
        trans_z=trans_z,
        cpu_seconds=float(stats.get("cpu_seconds", float("nan"))),
    )


def _solve(scene: Scene, options: SolveOptions, label: str, stream: bool = False) -> Calibration | None:
    try:
        if stream:
            return calibrate_stream(scene, EngineOptions(solve=options), prior="scene")
        return calibrate_scene(scene, options, prior="scene")
    except Exception as exc:  # a failed solve is a result, not the end of the benchmark
        _log(f"  {label}: solve failed: {type(exc).__name__}: {exc}")
        return None


def _log_measurement(label: str, name: str, m: Measurement) -> None:
    _log(
        f"  {label} {name:8s} rot {m.rot_deg:7.3f} (worst {m.worst_rot_deg:6.3f}) deg  "
        f"trans {m.trans_mm:7.2f} (worst {m.worst_trans_mm:7.2f}) mm  {m.seconds:6.1f} s  "
        f"depth gt {m.depth_gt_mm:5.2f} / est {m.depth_est_mm:5.2f} mm  "
        f"NCC gt {m.ncc_gt:5.3f} / est {m.ncc_est:5.3f}  weak {m.weak} unc {m.unconstrained} "
        f"failed stages {m.failed_stages}"
    )


def measure_scene(scene: Scene, rows: Sequence[str], seed: int, label: str) -> dict[str, Measurement | None]:
    """Score the prior and every solve variant in ``rows`` on one scene (None: the solve failed)."""
    truth = _truth(scene, label)
    base = SolveOptions(seed=seed)
    out: dict[str, Measurement | None] = {}
    for name, change in VARIANTS:
        if name not in rows:
            continue
        if change is None:
            poses = dict(zip(scene.camera_ids, initial_poses(scene, "scene"), strict=True))
            m = score(scene, truth, poses, 0.0, {})
        else:
            calib = _solve(scene, change(base), f"{label} {name}", stream=name == "stream")
            if calib is None:
                out[name] = None
                continue
            seconds = float(calib.stats.get("seconds", float("nan")))
            m = score(scene, truth, calib.poses(), seconds, calib.stats, calib)
        out[name] = m
        _log_measurement(label, name, m)
    return out


def run_scene(spec: SceneSpec, rows: Sequence[str]) -> SceneResult:
    result = SceneResult(
        spec.name,
        spec.synthetic,
        spec.description,
        0,
        0,
        {n: RowResult(n) for n, _ in VARIANTS if n in rows},
        spec.n_frames,
    )
    for seed in spec.seeds:
        label = f"{spec.name}[seed {seed}]" if spec.synthetic else spec.name
        t0 = time.perf_counter()
        scene = spec.build(seed)
        result.n_cameras = len(scene.cameras)
        _log(
            f"{label}: {len(scene.cameras)} cameras x {len(scene.frames)} frames "
            f"(built in {time.perf_counter() - t0:.1f} s)"
        )
        for name, m in measure_scene(scene, rows, seed, label).items():
            if m is None:
                result.rows[name].failures += 1
            else:
                result.rows[name].runs.append(m)
        result.instances += 1
    return result


def _rig_options(
    variant: RigVariant, seed: int, rot_deg: float, trans_m: float, **extra: Any
) -> SyntheticOptions:
    return SyntheticOptions(
        kind=variant.kind,
        seed=seed,
        prior_rot_deg=rot_deg,
        prior_trans_m=trans_m,
        depth_noise=True,
        artefacts=variant.artefacts,
        fov_deg=variant.fov_deg,
        spacing_deg=variant.spacing_deg,
        n_cameras=variant.n_cameras,
        dist=variant.dist,
        dist_model=variant.dist_model,
        depth_gains=variant.depth_gains,
        depth_sensor_m=variant.depth_sensor_m,
        **extra,
    )


def synthetic_spec(
    variant: RigVariant,
    seeds: tuple[int, ...],
    rot_deg: float,
    trans_m: float,
    n_frames: int = SYNTHETIC_FRAMES,
) -> SceneSpec:
    def build(seed: int) -> Scene:
        return make_rig(_rig_options(variant, seed, rot_deg, trans_m, n_frames=n_frames))

    return SceneSpec(variant.name, True, variant.description, seeds, build, n_frames)


def tum_spec(segment: str, path: Path) -> SceneSpec:
    def build(_seed: int) -> Scene:
        return load_scene(path)

    return SceneSpec(segment, False, "TUM RGB-D fr3/cabinet, scene priors", (0,), build)


# ------------------------------------------------------------------------------------------------
# scaling


@dataclass(frozen=True)
class ScalingResult:
    n_cameras: int
    pairs: int  # ordered pairs the association kept
    points: int
    measurement: Measurement | None  # None: the solve failed
    phases: dict[str, float]


def run_scaling(sizes: Sequence[int], seed: int) -> list[ScalingResult]:
    """One full batch solve per rig size: an inward rig of ``n`` cameras x 2 frames."""
    inward = SYNTHETIC_BY_NAME["inward"]
    out = []
    for n in sizes:
        label = f"scaling {n} cameras"
        t0 = time.perf_counter()
        scene = make_rig(
            _rig_options(
                replace(inward, n_cameras=n), seed, PRIOR_ROT_DEG, PRIOR_TRANS_M, n_frames=SCALING_FRAMES
            )
        )
        _log(f"{label}: {n} cameras x {len(scene.frames)} frames (built in {time.perf_counter() - t0:.1f} s)")
        truth = _truth(scene, label)
        calib = _solve(scene, SolveOptions(seed=seed), label)
        if calib is None:
            out.append(ScalingResult(n, 0, 0, None, {}))
            continue
        st = calib.stats
        m = score(scene, truth, calib.poses(), float(st.get("seconds", float("nan"))), st)
        _log_measurement(label, "full", m)
        phases = {k: float(v) for k, v in (st.get("seconds_by_phase") or {}).items()}
        points = int((st.get("factors") or {}).get("points", 0))
        out.append(ScalingResult(n, len(st.get("pairs") or []), points, m, phases))
    return out


# ------------------------------------------------------------------------------------------------
# tables


def _num(x: float, digits: int) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}f}"


def _gain(err: float, prior_err: float) -> float:
    if not (math.isfinite(err) and math.isfinite(prior_err)) or prior_err <= 0:
        return float("nan")
    return 100.0 * (1.0 - err / prior_err)


def format_table(headers: Sequence[str], body: Sequence[Sequence[str]], markdown: bool) -> str:
    """A GitHub-markdown table, or plain text with the first column left- and the rest right-aligned."""
    if markdown:
        lines = [
            "| " + " | ".join(headers) + " |",
            "|" + "|".join([":---"] + ["---:"] * (len(headers) - 1)) + "|",
        ]
        lines += ["| " + " | ".join(row) + " |" for row in body]
        return "\n".join(lines)
    widths = [max(len(r[i]) for r in [headers, *body]) for i in range(len(headers))]

    def line(cells: Sequence[str]) -> str:
        parts = [cells[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
        return "  ".join(parts).rstrip()

    return "\n".join([line(headers), "  ".join("-" * w for w in widths), *(line(r) for r in body)])


ERROR_HEADERS = ["rot (deg)", "worst rot (deg)", "trans (mm)", "worst trans (mm)"]
AGREEMENT_HEADERS = [
    "depth GT (mm)",
    "depth est (mm)",
    "NCC GT",
    "NCC est",
    "depth est+gain (mm)",
    "NCC est+gain",
]


def _error_cells(row: RowResult) -> list[str]:
    return [
        _num(row.mean("rot_deg"), 3),
        _num(row.worst("worst_rot_deg"), 3),
        _num(row.mean("trans_mm"), 2),
        _num(row.worst("worst_trans_mm"), 2),
    ]


def _agreement_cells(row: RowResult) -> list[str]:
    return [
        _num(row.mean("depth_gt_mm"), 2),
        _num(row.mean("depth_est_mm"), 2),
        _num(row.mean("ncc_gt"), 3),
        _num(row.mean("ncc_est"), 3),
        _num(row.mean("depth_est_gain_mm"), 2),
        _num(row.mean("ncc_est_gain"), 3),
    ]


def _gain_cells(row: RowResult, prior: RowResult | None) -> list[str]:
    if prior is None or row.name == "prior":
        return ["", ""]
    return [
        _num(_gain(row.mean("rot_deg"), prior.mean("rot_deg")), 1),
        _num(_gain(row.mean("trans_mm"), prior.mean("trans_mm")), 1),
    ]


def _row_name(row: RowResult) -> str:
    return row.name if not row.failures else f"{row.name} ({row.failures} failed)"


def scene_table(res: SceneResult, markdown: bool) -> str:
    headers = ["method", *ERROR_HEADERS, "time (s)", *AGREEMENT_HEADERS, "flagged"]
    if res.synthetic:
        headers += ["rot gain (%)", "trans gain (%)"]
    gains = any(math.isfinite(m.gain_err) for row in res.rows.values() for m in row.runs)
    if gains:
        headers += ["depth gain err (worst)", "err / sigma (worst)"]
    sigmas = "stream" in res.rows
    if sigmas:
        headers += ["sigma trans (mm, median)", "trans err / sigma (worst)"]
    prior = res.rows.get("prior")
    body = []
    for row in res.rows.values():
        cells = [
            _row_name(row),
            *_error_cells(row),
            _num(row.mean("seconds"), 1),
            *_agreement_cells(row),
            row.flags() if row.name != "prior" else "",
        ]
        if res.synthetic:
            cells += _gain_cells(row, prior)
        if gains:
            cells += [_num(row.worst("gain_err"), 4), _num(row.worst("gain_z"), 1)]
        if sigmas:
            cells += [_num(row.mean("sigma_trans_mm"), 2), _num(row.worst("trans_z"), 1)]
        body.append(cells)
    return format_table(headers, body, markdown)


def rough_table(results: Sequence[SceneResult], markdown: bool) -> str:
    headers = [
        "rig",
        "prior rot (deg)",
        "prior trans (mm)",
        *ERROR_HEADERS,
        "time (s)",
        *AGREEMENT_HEADERS,
        "flagged",
        "rot gain (%)",
        "trans gain (%)",
    ]
    body = []
    for res in results:
        p, f = res.rows["prior"], res.rows["full"]
        name = res.name if not f.failures else f"{res.name} ({f.failures} failed)"
        prior_cells = [_num(p.mean("rot_deg"), 3), _num(p.mean("trans_mm"), 2)]
        body.append(
            [
                name,
                *prior_cells,
                *_error_cells(f),
                _num(f.mean("seconds"), 1),
                *_agreement_cells(f),
                f.flags(),
                *_gain_cells(f, p),
            ]
        )
    return format_table(headers, body, markdown)


def frames_table(results: Sequence[SceneResult], rows: Sequence[str], markdown: bool) -> str:
    """Per synthetic scene and frame count, each solved row's mean / worst errors and CPU seconds."""
    solved = [r for r in rows if r != "prior"]
    headers = ["scene", "frames"]
    for r in solved:
        headers += [f"{r}: rot mean / worst (deg)", f"{r}: trans mean / worst (mm)", f"{r}: CPU (s)"]
    body = []
    for res in (r for r in results if r.synthetic):  # in run order: scene, then frame count
        cells = [res.name, str(res.n_frames)]
        for r in solved:
            row = res.rows[r]
            fail = f" ({row.failures} failed)" if row.failures else ""
            cells += [
                f"{_num(row.mean('rot_deg'), 3)} / {_num(row.worst('worst_rot_deg'), 3)}{fail}",
                f"{_num(row.mean('trans_mm'), 2)} / {_num(row.worst('worst_trans_mm'), 2)}",
                _num(row.mean("cpu_seconds"), 1),
            ]
        body.append(cells)
    return format_table(headers, body, markdown)


def scaling_table(results: Sequence[ScalingResult], markdown: bool) -> str:
    headers = [
        "cameras",
        "ordered pairs",
        "pairs kept",
        "points",
        "time (s)",
        "s / camera",
        "setup / assoc / optimize / marginals (s)",
        *ERROR_HEADERS,
        "NCC GT",
        "NCC est",
        "flagged",
    ]
    body = []
    for r in results:
        m = r.measurement
        if m is None:
            n_na = len(headers) - 3
            body.append(
                [str(r.n_cameras), str(r.n_cameras * (r.n_cameras - 1)), *["n/a"] * n_na, "solve failed"]
            )
            continue
        row = RowResult("full", [m])
        phases = " / ".join(
            _num(r.phases.get(k, float("nan")), 1) for k in ("setup", "associate", "optimize", "marginals")
        )
        body.append(
            [
                str(r.n_cameras),
                str(r.n_cameras * (r.n_cameras - 1)),
                str(r.pairs),
                str(r.points),
                _num(m.seconds, 1),
                _num(m.seconds / r.n_cameras, 2),
                phases,
                *_error_cells(row),
                _num(m.ncc_gt, 3),
                _num(m.ncc_est, 3),
                row.flags(),
            ]
        )
    return format_table(headers, body, markdown)


# ------------------------------------------------------------------------------------------------
# the motion table (issue 22): cameras that never share a view, calibrated from the rig's motion

MOTION_SIZE = (320, 240)


@dataclass(frozen=True)
class MotionCase:
    name: str
    kind: str  # the synthetic motion rig kind
    path: str
    prior: str  # "scene": the scene's priors (1.1 deg / 50 mm off); "features": none for outward rigs


MOTION_CASES: tuple[MotionCase, ...] = (
    MotionCase("outward, priors", "outward", "arc", "scene"),
    MotionCase("outward, no priors", "outward", "arc", "features"),
    MotionCase("mixed, priors", "mixed", "arc", "scene"),
    MotionCase("straight line, priors", "outward", "line", "scene"),
)


@dataclass
class MotionRow:
    case: MotionCase
    start: list[FloatArray] = field(default_factory=list)  # per seed: (cameras, 2) rot deg, trans mm
    final: list[FloatArray] = field(default_factory=list)
    exits: list[int] = field(default_factory=list)
    solve_s: list[float] = field(default_factory=list)
    solve_cpu_s: list[float] = field(default_factory=list)
    init_cpu_s: list[float] = field(default_factory=list)
    unobserved: list[str] = field(default_factory=list)
    # per camera: right (within the worst bound of the issue) or wrong, flagged (exit 3) or ok
    judged: list[str] = field(default_factory=list)
    escaped: list[str] = field(default_factory=list)  # per seed: what the escape did ("-": none)
    escape_cpu_s: list[float] = field(default_factory=list)
    cameras: int = 0  # non-reference cameras over all seeds
    # "seed cam rot/trans" of each start out of the bound (from no priors: the start bound)
    start_out: list[str] = field(default_factory=list)


# a camera's result is "right" within the worst-camera bound
RIGHT_DEG, RIGHT_MM = 0.2, 6.0
# the bound on each camera's start (before refinement) from no priors
START_DEG, START_MM = 1.0, 30.0


def _errors_of(scene: Scene, poses: dict[str, FloatArray]) -> FloatArray:
    assert scene.ground_truth is not None
    from gmac_graph.geometry import rotation_error_deg, translation_error_mm

    return np.array(
        [
            [
                rotation_error_deg(scene.ground_truth[c], poses[c]),
                translation_error_mm(scene.ground_truth[c], poses[c]),
            ]
            for c in scene.camera_ids
            if c != scene.reference
        ]
    )


def run_motion(seeds: Sequence[int], cases: Sequence[MotionCase] = MOTION_CASES) -> list[MotionRow]:
    """Each case on every seed through ``calibrate_moving_scene`` (the path of ``gmac calibrate``
    on a scene with ``rig_motion: "moving"``): 4 cameras, 60 deg field of view, 10 steps of
    0.2 m and 12 deg of yaw on average (straight line: 0.2 m, no turn)."""
    from gmac_graph.pipeline_motion import calibrate_moving_scene
    from gmac_graph.synthetic.motion import MotionOptions, make_moving_rig

    rows = []
    for case in cases:
        row = MotionRow(case)
        for seed in seeds:
            w, h = MOTION_SIZE
            rig = make_moving_rig(MotionOptions(kind=case.kind, path=case.path, seed=seed, width=w, height=h))  # type: ignore[arg-type]
            scene = rig.scene
            t0 = time.process_time()
            calib = calibrate_moving_scene(scene, prior=case.prior)
            st = calib.stats
            init = st["initialization"]["T_ref_cam"]
            row.start.append(_errors_of(scene, {c: np.array(T) for c, T in init.items()}))
            row.final.append(_errors_of(scene, calib.poses()))
            others = [c for c in scene.camera_ids if c != scene.reference]
            row.cameras += len(others)
            for cid, (rot, trans) in zip(others, row.start[-1], strict=True):
                if case.prior != "scene" and (rot > START_DEG or trans > START_MM):
                    row.start_out.append(f"{seed} {cid} {rot:.2f}/{trans:.1f}")
            status = st["camera_status"]
            flagged = {c for c, s in status.items() if s["status"] in ("unconstrained", "inconsistent")}
            row.exits.append(3 if flagged or st["failures"] else 0)
            for cid, (rot, trans) in zip(others, row.final[-1], strict=True):
                right = rot <= RIGHT_DEG and trans <= RIGHT_MM
                row.judged.append(("right" if right else "wrong") + ("-flagged" if cid in flagged else "-ok"))
            esc = st.get("escape")
            row.escaped.append(
                "-"
                if esc is None
                else f"{','.join(esc['inconsistent'])}: {'left' if esc['escaped'] else 'kept'}"
            )
            # the solve's CPU: the first solve, plus the escape's solves where it ran
            solve_cpu, solve_wall = float(st["cpu_seconds"]), float(st["seconds"])
            if esc is not None:
                solve_cpu = float(esc["first_solve_cpu_seconds"]) + float(esc["cpu_seconds"])
                solve_wall = float(esc["first_solve_seconds"]) + float(esc["seconds"])
            row.solve_s.append(solve_wall)
            row.solve_cpu_s.append(solve_cpu)
            row.escape_cpu_s.append(0.0 if esc is None else float(esc["cpu_seconds"]))
            row.init_cpu_s.append(time.process_time() - t0 - solve_cpu)
            for cid, s in status.items():
                for u in s.get("unobserved", []):
                    row.unobserved.append(f"{cid}:{u['kind'][0]}")
            _log(
                f"motion {case.name} seed {seed}: start {row.start[-1].mean(0).round(3).tolist()} final "
                f"{row.final[-1].mean(0).round(3).tolist()} exit {row.exits[-1]} "
                f"solve {st['cpu_seconds']:.1f} s cpu"
            )
        rows.append(row)
    return rows


def motion_table(rows: Sequence[MotionRow], markdown: bool) -> str:
    headers = [
        "case",
        "start rot (deg)",
        "start trans (mm)",
        f"start out of {START_DEG:g} deg / {START_MM:g} mm (seed cam deg/mm)",
        "rot (deg)",
        "worst rot (deg)",
        "trans (mm)",
        "worst trans (mm)",
        "exit",
        "unobserved named",
        "right ok / wrong flagged / wrong ok / right flagged",
        "escapes",
        "solve s (cpu)",
        "of which escape s (cpu, max)",
        "solve s (wall)",
        "init s (cpu)",
    ]
    body = []
    for r in rows:
        start = np.stack([e.mean(0) for e in r.start]).mean(0)
        mean = np.stack([e.mean(0) for e in r.final]).mean(0)
        worst = np.stack([e.max(0) for e in r.final]).max(0)
        n_t = sum(1 for u in r.unobserved if u.endswith(":t"))
        n_r = sum(1 for u in r.unobserved if u.endswith(":r"))
        body.append(
            [
                r.case.name,
                _num(float(start[0]), 3),
                _num(float(start[1]), 1),
                "-"  # the scene's priors: 1.1 deg / 50 mm by construction
                if r.case.prior == "scene"
                else f"{len(r.start_out)} of {r.cameras}"
                + (": " + "; ".join(r.start_out) if r.start_out else ""),
                _num(float(mean[0]), 3),
                _num(float(worst[0]), 3),
                _num(float(mean[1]), 2),
                _num(float(worst[1]), 2),
                "/".join(str(x) for x in r.exits),
                f"{n_t} trans, {n_r} rot" if r.unobserved else "-",
                "/".join(
                    str(r.judged.count(k)) for k in ("right-ok", "wrong-flagged", "wrong-ok", "right-flagged")
                ),
                "; ".join(e for e in r.escaped if e != "-") or "-",
                _num(float(np.mean(r.solve_cpu_s)), 1),
                _num(float(np.max(r.escape_cpu_s)), 1),
                _num(float(np.mean(r.solve_s)), 1),
                _num(float(np.mean(r.init_cpu_s)), 1),
            ]
        )
    return format_table(headers, body, markdown)


# --------------------------------------------------------------------------------------------
# the stream of a moving rig (issue 22): a flat cost per step over a long drive

STREAM_CHECKPOINTS = (10, 25, 50, 100, 200)


@dataclass
class StreamRow:
    seed: int
    steps: int
    bootstrap_cpu_s: float
    step_cpu_s: list[float]  # the steps after the bootstrap
    errors: dict[int, FloatArray]  # at each checkpoint step: per non-reference camera (rot, trans)
    variables: int
    status: str


def run_motion_stream(
    seeds: Sequence[int], steps: int, window: int, bootstrap: int, prior: str = "scene"
) -> list[StreamRow]:
    """Each seed's outward rig (4 cameras 90 deg apart, 60 deg field of view, ``steps`` steps of
    0.2 m / 12 deg yaw on average, 320x240) fed one step at a time through
    :class:`gmac_graph.solve.motion_stream.MotionStream` from ``prior`` (``scene``: the scene's
    priors, 1.1 deg / 50 mm off; ``features``: which places no camera of this rig, so every camera
    starts from the motion at the bootstrap): the CPU seconds of each step and the errors at the
    checkpoints."""
    from gmac_graph.geometry import rotation_error_deg, translation_error_mm
    from gmac_graph.pipeline import initial_estimate
    from gmac_graph.solve.motion_stream import MotionStream, MotionStreamOptions
    from gmac_graph.synthetic.motion import MotionOptions, make_moving_rig

    out = []
    for seed in seeds:
        w, h = MOTION_SIZE
        rig = make_moving_rig(MotionOptions(seed=seed, n_steps=steps, width=w, height=h))
        scene = rig.scene
        assert scene.priors is not None and scene.ground_truth is not None
        ids, gt = scene.camera_ids, scene.ground_truth
        est = initial_estimate(scene, batch_from_scene(scene, frames=[0]), prior, None, "cpu")
        stream = MotionStream(
            ids,
            0,
            est.T_ref_cam,
            MotionStreamOptions(window_steps=window, bootstrap_steps=bootstrap),
            placed=list(est.placed),
        )
        row = StreamRow(seed, steps, 0.0, [], {}, 0, "")
        for t in range(steps):
            step = stream.add_step(batch_from_scene(scene, frames=[t]))
            if step.stats["phase"] == "bootstrap":
                row.bootstrap_cpu_s = step.stats["cpu_seconds"]
            elif step.stats["phase"] == "stream":
                row.step_cpu_s.append(step.stats["cpu_seconds"])
            row.variables = max(row.variables, step.stats["variables"])
            if t + 1 in STREAM_CHECKPOINTS or t + 1 == steps:
                E = step.T_ref_cam
                row.errors[t + 1] = np.array(
                    [
                        [rotation_error_deg(gt[c], E[k]), translation_error_mm(gt[c], E[k])]
                        for k, c in enumerate(ids)
                        if k
                    ]
                )
                e = row.errors[t + 1]
                cpu = step.stats["cpu_seconds"]
                print(
                    f"stream seed {seed} step {t + 1}: mean {e[:, 0].mean():.3f} deg "
                    f"{e[:, 1].mean():.2f} mm, worst {e[:, 0].max():.3f} deg {e[:, 1].max():.2f} mm; "
                    f"step cpu {cpu:.2f} s",
                    file=sys.stderr,
                    flush=True,
                )
        row.status = ", ".join(f"{c}: {st['status']}" for c, st in step.camera_status.items() if c != ids[0])
        out.append(row)
    return out


def motion_stream_table(rows: Sequence[StreamRow], markdown: bool) -> str:
    headers = [
        "seed",
        "steps",
        "bootstrap s (cpu)",
        "step s median",
        "step s p95",
        "step s max",
        "last 50 / first 50 (median)",
        "last 50 / first 50 (mean)",
        "max variables",
    ]
    headers += [f"step {k}: rot mean / worst (deg), trans mean / worst (mm)" for k in sorted(rows[0].errors)]
    headers.append("status at the end")
    body = []
    for r in rows:
        s = np.asarray(r.step_cpu_s)
        first, last = s[:50], s[-50:]
        line = [
            str(r.seed),
            str(r.steps),
            _num(r.bootstrap_cpu_s, 2),
            _num(float(np.median(s)), 3),
            _num(float(np.percentile(s, 95)), 3),
            _num(float(s.max()), 3),
            _num(float(np.median(last) / np.median(first)), 2),
            _num(float(last.mean() / first.mean()), 2),
            str(r.variables),
        ]
        for k in sorted(r.errors):
            e = r.errors[k]
            line.append(
                f"{e[:, 0].mean():.3f} / {e[:, 0].max():.3f}, {e[:, 1].mean():.2f} / {e[:, 1].max():.2f}"
            )
        line.append(r.status)
        body.append(line)
    return format_table(headers, body, markdown)


def _heading(text: str, markdown: bool) -> str:
    return f"### {text}" if markdown else f"== {text} =="


def _git_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "describe", "--always", "--dirty"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def _load_average() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def header_line(argv: Sequence[str]) -> str:
    cpu = _cpu_model()
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    return (
        f"GMAC accuracy benchmark -- {now} -- {platform.node()}: {cpu} ({platform.machine()}), "
        f"{os.cpu_count()} CPUs, load average {_load_average()} (1/5/15 min), "
        f"Python {platform.python_version()}, git {_git_revision()} -- command: "
        f"{' '.join(['accuracy.py', *argv])}"
    )


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def summary(results: Sequence[SceneResult], scaling: Sequence[ScalingResult]) -> list[str]:
    lines = []
    six_by_two: list[float] = []
    for res in results:
        full = res.rows.get("full")
        if full is None or not full.runs:
            lines.append(f"- {res.name}: no full solve to judge")
            continue
        flagged = f", flagged: {full.flags()}" if full.flags() != "-" else ""
        failed = f", {full.failures} failed solve(s)" if full.failures else ""
        if res.synthetic:
            if res.n_cameras == 6 and res.n_frames == 2:
                six_by_two += _finite([m.seconds for m in full.runs])
            mean_ok = full.mean("rot_deg") <= SYN_MEAN_ROT_DEG and full.mean("trans_mm") <= SYN_MEAN_TRANS_MM
            worst_ok = (
                full.worst("worst_rot_deg") <= SYN_WORST_ROT_DEG
                and full.worst("worst_trans_mm") <= SYN_WORST_TRANS_MM
            )
            plural = "s" if res.n_frames != 1 else ""
            frames = f" ({res.n_frames} frame{plural})" if res.n_frames != SYNTHETIC_FRAMES else ""
            lines.append(
                f"- {res.name}{frames}: {_verdict(mean_ok and worst_ok and not full.failures)} -- mean "
                f"{_num(full.mean('rot_deg'), 3)} deg / {_num(full.mean('trans_mm'), 2)} mm "
                f"(<= {SYN_MEAN_ROT_DEG:g} / {SYN_MEAN_TRANS_MM:g}), worst camera "
                f"{_num(full.worst('worst_rot_deg'), 3)} deg / {_num(full.worst('worst_trans_mm'), 2)} mm "
                f"(<= {SYN_WORST_ROT_DEG:g} / {SYN_WORST_TRANS_MM:g}){failed}{flagged}"
            )
        else:
            d_est, d_gt = full.mean("depth_est_mm"), full.mean("depth_gt_mm")
            c_est, c_gt = full.mean("ncc_est"), full.mean("ncc_gt")
            trans = full.mean("trans_mm")
            depth_ok, ncc_ok, trans_ok = d_est < d_gt, c_est > c_gt, trans <= TUM_TRANS_MM
            lines.append(
                f"- {res.name}: {_verdict(depth_ok and ncc_ok and trans_ok)} -- depth disagreement "
                f"{_num(d_est, 2)} mm vs ground truth {_num(d_gt, 2)} mm "
                f"({'below' if depth_ok else 'not below'}; with the estimated gains applied "
                f"{_num(full.mean('depth_est_gain_mm'), 2)} mm), image NCC {_num(c_est, 3)} vs ground truth "
                f"{_num(c_gt, 3)} ({'above' if ncc_ok else 'not above'}), translation {_num(trans, 2)} mm "
                f"(<= {TUM_TRANS_MM:g}: {'yes' if trans_ok else 'no'}), worst camera "
                f"{_num(full.worst('worst_rot_deg'), 3)} deg / {_num(full.worst('worst_trans_mm'), 2)} mm"
                f"{failed}{flagged}"
            )
    if six_by_two:
        med = float(np.median(six_by_two))
        lines.append(
            f"- one batch solve, 6 cameras x 2 frames at 640x480: {_verdict(med <= SOLVE_SECONDS_6X2)} -- "
            f"median {med:.2f} s over {len(six_by_two)} full solves (<= {SOLVE_SECONDS_6X2:g} s; "
            f"range {min(six_by_two):.2f}-{max(six_by_two):.2f} s)"
        )
    by_n = {r.n_cameras: r for r in scaling if r.measurement is not None}
    for n, limit in SCALING_SECONDS.items():
        r = by_n.get(n)
        if r is None or r.measurement is None:
            continue
        m = r.measurement
        lines.append(
            f"- scaling, {n} cameras x {SCALING_FRAMES} frames: {_verdict(m.seconds <= limit)} -- "
            f"{m.seconds:.1f} s (<= {limit:g} s), {r.pairs} of {n * (n - 1)} ordered pairs kept, "
            f"worst camera {_num(m.worst_rot_deg, 3)} deg / {_num(m.worst_trans_mm, 2)} mm"
        )
    if len(by_n) >= 2:
        lo, hi = min(by_n), max(by_n)
        t_lo, t_hi = by_n[lo].measurement, by_n[hi].measurement
        assert t_lo is not None and t_hi is not None
        if t_lo.seconds > 0:
            lines.append(
                f"- scaling {lo} -> {hi} cameras: time x{t_hi.seconds / t_lo.seconds:.1f}, cameras "
                f"x{hi / lo:g}, ordered pairs x{hi * (hi - 1) / (lo * (lo - 1)):.1f}, pairs kept "
                f"x{by_n[hi].pairs / max(by_n[lo].pairs, 1):.1f}"
            )
    return lines


# ------------------------------------------------------------------------------------------------
# command line


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--seeds", type=int, default=3, help="synthetic seeds per scene kind (default 3)")
    parser.add_argument("--rough", action="store_true", help="also run the synthetic rigs from rough priors")
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"one seed, prior and full rows, synthetic {', '.join(QUICK_SCENES)} only",
    )
    parser.add_argument(
        "--scaling",
        action="store_true",
        help="the scaling table (alone, or with the scenes --only names); the full run includes it",
    )
    parser.add_argument(
        "--motion",
        action="store_true",
        help="the motion table (issue 22; alone, or with the scenes --only names); the full run includes it",
    )
    parser.add_argument(
        "--motion-stream",
        action="store_true",
        help="alone: a moving rig's stream over --stream-steps steps (issue 22; per-step CPU time, accuracy)",
    )
    parser.add_argument("--stream-steps", type=int, default=200, help="steps of the --motion-stream drive")
    parser.add_argument(
        "--stream-prior",
        choices=("scene", "features"),
        default="scene",
        help="--motion-stream: the start (scene: its priors, 1.1 deg / 50 mm off; features: from the motion)",
    )
    parser.add_argument(
        "--stream-window", type=int, default=8, help="--motion-stream: rig poses in the window"
    )
    parser.add_argument(
        "--stream-bootstrap", type=int, default=6, help="--motion-stream: steps of the bootstrap"
    )
    parser.add_argument(
        "--motion-cases",
        default="",
        help=f"motion cases separated by ';' ({'; '.join(c.name for c in MOTION_CASES)}; default all)",
    )
    parser.add_argument("--markdown", action="store_true", help="print GitHub-markdown tables")
    parser.add_argument(
        "--rows",
        default="",
        help=f"comma-separated rows ({', '.join(n for n, _ in VARIANTS)}; default all but No gain, field)",
    )
    parser.add_argument(
        "--first-seed", type=int, default=FIRST_SEED, help=f"the first synthetic seed (default {FIRST_SEED})"
    )
    parser.add_argument(
        "--frames",
        default="",
        help=f"frames per synthetic rig, comma-separated (default {SYNTHETIC_FRAMES}; several: frames table)",
    )
    known = [v.name for v in SYNTHETIC] + list(TUM_SEGMENTS)
    parser.add_argument("--only", default="", help=f"comma-separated scene names to run ({', '.join(known)})")
    parser.add_argument(
        "--data",
        type=Path,
        default=data.data_root(),
        help=f"the folder holding {TUM_DIR}/seg_a ... (default: ${data.ENV}; seg_a also ships in data/)",
    )
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds: expected at least 1")
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = [s for s in only if s not in known]
    if unknown:
        parser.error(f"--only: unknown scene(s) {', '.join(unknown)} (expected some of {', '.join(known)})")
    args.only = only
    args.motion_cases = [s.strip() for s in args.motion_cases.split(";") if s.strip()]
    bad_cases = [c for c in args.motion_cases if c not in {m.name for m in MOTION_CASES}]
    if bad_cases:
        parser.error(f"--motion-cases: unknown case(s) {', '.join(bad_cases)}")
    try:
        args.frames = [int(s) for s in args.frames.split(",") if s.strip()] or [SYNTHETIC_FRAMES]
    except ValueError:
        parser.error(f"--frames: expected comma-separated whole numbers, got {args.frames!r}")
    if min(args.frames) < 1:
        parser.error("--frames: expected at least 1 frame")
    args.frames = list(dict.fromkeys(args.frames))
    args.rows = [s.strip() for s in args.rows.split(",") if s.strip()]
    bad_rows = [r for r in args.rows if r not in {n for n, _ in VARIANTS}]
    if bad_rows:
        parser.error(f"--rows: unknown row(s) {', '.join(bad_rows)}")
    return args


def _wanted_scenes(args: argparse.Namespace) -> set[str]:
    if args.only:
        return set(args.only)
    if args.scaling or args.motion:
        return set()
    if args.quick:
        return set(QUICK_SCENES)
    return {v.name for v in SYNTHETIC} | set(TUM_SEGMENTS)


def _print_scene(res: SceneResult, markdown: bool) -> None:
    what = (
        f"synthetic, {res.n_cameras} cameras x {res.n_frames} frames, {res.instances} seed(s)"
        if res.synthetic
        else f"{res.n_cameras} cameras"
    )
    print()
    print(_heading(f"{res.name}: {res.description} ({what})", markdown))
    print()
    print(scene_table(res, markdown))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    n_seeds = 1 if args.quick else args.seeds
    seeds = tuple(range(args.first_seed, args.first_seed + n_seeds))
    rows = QUICK_ROWS if args.quick else DEFAULT_ROWS
    if args.rows:
        rows = tuple(args.rows)
    wanted = _wanted_scenes(args)
    run_scaling_table = args.scaling or not (args.quick or args.only or args.motion)
    run_motion_table = args.motion or not (args.quick or args.only or args.scaling)
    sizes = QUICK_SCALING_CAMERAS if args.quick else SCALING_CAMERAS

    print(header_line(sys.argv[1:] if argv is None else argv))
    if args.motion_stream:
        t0 = time.perf_counter()
        rows_s = run_motion_stream(
            seeds, args.stream_steps, args.stream_window, args.stream_bootstrap, args.stream_prior
        )
        w, h = MOTION_SIZE
        print()
        print(
            _heading(
                f"motion stream (issue 22): outward rig, 4 cameras 90 deg apart, 60 deg field of view, "
                f"{args.stream_steps} steps of 0.2 m / 12 deg yaw, {w}x{h}, prior {args.stream_prior}, "
                f"window {args.stream_window} steps, bootstrap {args.stream_bootstrap} steps; step s: CPU "
                f"seconds of each step after the bootstrap; load average {_load_average()}",
                args.markdown,
            )
        )
        print()
        print(motion_stream_table(rows_s, args.markdown))
        print(f"\ntotal {time.perf_counter() - t0:.0f} s, load average at the end {_load_average()}")
        return 0
    notes: list[str] = []
    specs = [
        synthetic_spec(v, seeds, PRIOR_ROT_DEG, PRIOR_TRANS_M, n)
        for v in SYNTHETIC
        if v.name in wanted
        for n in args.frames
    ]
    for seg in TUM_SEGMENTS:
        if seg not in wanted:
            continue
        path = args.data / TUM_DIR / seg if args.data is not None else data.tum(seg)
        if path is not None and (path / "scene.json").is_file():
            specs.append(tum_spec(seg, path))
        else:
            notes.append(f"note: {seg} skipped: {data.missing_reason(f'{TUM_DIR}/{seg}')}")
    if any(s.synthetic for s in specs):
        print(
            f"Synthetic: 6 cameras x {'/'.join(map(str, args.frames))} frames, 640x480, structured-light "
            "depth noise, priors "
            f"{PRIOR_ROT_DEG} deg / {PRIOR_TRANS_M * 1000:g} mm, seeds {seeds[0]}..{seeds[-1]}; "
            "'+art': every artefact of gmac_graph.synthetic.artefacts. TUM: the scenes' own priors."
        )
    print(
        "Errors: mean over non-reference cameras, then over seeds; worst: the worst non-reference camera "
        "over all seeds. Depth: median |depth disagreement| between cameras; NCC: median band-passed "
        "image NCC between cameras carried by depth (image_agreement); GT: under the ground truth, est: "
        "under the row's poses (means over seeds). Flagged: weak / unconstrained cameras and failed "
        "stages in the solves' stats, summed over seeds. Time: the batch solve's own seconds."
    )
    for note in notes:
        print(note)

    t_start = time.perf_counter()
    results: list[SceneResult] = []
    for spec in specs:
        res = run_scene(spec, rows)
        results.append(res)
        _print_scene(res, args.markdown)

    if args.frames != [SYNTHETIC_FRAMES] and any(r.synthetic for r in results):
        print()
        print(
            _heading(
                f"frames (issue 20): the synthetic rigs with {', '.join(map(str, args.frames))} frames, "
                f"seeds {seeds[0]}..{seeds[-1]}; rot / trans: mean over the non-reference cameras and "
                f"seeds / the worst camera; CPU: the solve's CPU seconds, mean over seeds; load average "
                f"{_load_average()}",
                args.markdown,
            )
        )
        print()
        print(frames_table(results, rows, args.markdown))

    if args.rough:
        rough = [
            run_scene(synthetic_spec(v, seeds, ROUGH_ROT_DEG, ROUGH_TRANS_M, args.frames[0]), QUICK_ROWS)
            for v in SYNTHETIC
            if v.name in wanted
        ]
        if rough:
            print()
            print(
                _heading(
                    f"rough priors ({ROUGH_ROT_DEG:g} deg / {ROUGH_TRANS_M * 1000:g} mm), full method, "
                    f"{n_seeds} seed(s)",
                    args.markdown,
                )
            )
            print()
            print(rough_table(rough, args.markdown))

    scaling: list[ScalingResult] = []
    if run_scaling_table:
        scaling = run_scaling(sizes, FIRST_SEED)
        print()
        print(
            _heading(
                f"scaling: inward rig, n cameras x {SCALING_FRAMES} frames at 640x480, full method, "
                f"seed {FIRST_SEED}, load average {_load_average()}",
                args.markdown,
            )
        )
        print()
        print(scaling_table(scaling, args.markdown))

    if run_motion_table:
        cases = [m for m in MOTION_CASES if not args.motion_cases or m.name in args.motion_cases]
        motion = run_motion(seeds, cases)
        w, h = MOTION_SIZE
        print()
        print(
            _heading(
                f"motion (issue 22): 4 cameras 90 deg apart (mixed: pairs 45 deg apart), 60 deg field of "
                f"view, 10 steps of 0.2 m / 12 deg yaw, {w}x{h}, seeds {seeds[0]}..{seeds[-1]}, "
                f"load average {_load_average()}",
                args.markdown,
            )
        )
        print()
        print(motion_table(motion, args.markdown))

    print()
    print(_heading("summary", args.markdown))
    print()
    for line in summary(results, scaling) or ["- nothing was run"]:
        print(line)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s, load average at the end {_load_average()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
