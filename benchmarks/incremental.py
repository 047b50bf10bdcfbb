"""Incremental-engine benchmark: update cost, memory, accuracy and change detection of the iSAM2 engine.

Three parts, each printed as one table (``--markdown`` for the README):

1. **Still stream** (``--batches``, default 200): a synthetic inward rig (6 cameras, 640x480, one
   frame per batch, seed ``--seed``) that never moves, fed batch after batch to the summarized
   engine (the default ``EngineOptions``). Only ``Engine.add_batch`` is timed (rendering is not):
   batch 0 (the bootstrap), the median of batches 3-12, the median of the last 10 and their ratio
   (flat cost), the median / p90 / max over every update after the bootstrap; the engine's factor
   count at the end, the process RSS after batch 3 and at the end, the final error of every camera
   against the ground truth, the ``camera_moved`` events (all false on a still rig) and the mean
   size of a stored ``BatchRecord``.
2. **Baselines on the same batches** (``--baseline-batches``, default 50): every batch is rendered
   once and fed to every variant in the same loop: iSAM2 without summarization
   (``EngineOptions(summarize=False)``, every batch kept as nonlinear factors), and a full
   Levenberg-Marquardt re-solve of every batch so far (the summarized engine's records rebuilt into
   one graph, started from the summarized engine's estimate, at most 10 iterations, relative
   tolerance 1e-5; timed with the graph building) at steps 1, 2, 5, 10, 20, ... (a step is the
   number of batches so far). The baselines are dropped (and the heap trimmed) once their batches
   are done, so the RSS at the end is the summarized engine's; when they were still alive at
   batch 3, the RSS growth is counted from the batch they were dropped after instead (their
   memory would hide the engine's). ``--baseline-batches 0`` leaves them out entirely.
3. **Moves of every kind** (``--knock-trials`` rigs per scenario, default 3: inward, bar and
   outward in turn, seeds ``--seed`` + trial; ``--knock-batches`` batches, default 20; the move
   before batch ``--knock-at``, default 8): knocks of 0.2 deg / 3 mm, 0.5 deg / 8 mm,
   2 deg / 30 mm and 10 deg / 200 mm of camera c3, a knock of the reference camera c0, c2 and c4
   knocked at once, c3 drifting 0.02 deg + 0.3 mm per batch, and a still run
   (``--still-move-batches``, default 40; fresh objects in new places every batch, i.e. objects
   moving through the view). Per run: the first ``camera_moved`` event of each moved camera (the
   last of them for the double knock) and its delay in batches (0: flagged on the knocked batch),
   false events, camera-batches listed as suspect, batches with a re-solve, the CPU seconds
   (``time.process_time``: the machine may be shared) of the costliest re-solving batch and the
   median / max of the others, the batches after the move until every camera is within
   max(0.1 deg, 1.5x) / max(5 mm, 1.5x) of its error before the move and stays there, and for
   the drift the drifting camera's worst error from the 5th batch of drift on.

A final table says which targets were met. The exit status is 0 whatever the results (this is a
measurement). ``--quick`` runs a short version (30 batches, 10 baseline batches, one rig per move
scenario, 14 batches); explicit options override it.

Usage::

    .venv/bin/python benchmarks/incremental.py [--batches N] [--baseline-batches N] [--knock-trials N]
        [--knock-batches N] [--knock-at K] [--still-move-batches N] [--seed S] [--quick] [--markdown]

Progress goes to stderr; the tables go to stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import datetime
import gc
import importlib.metadata
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from gmac_graph.factors.depth_gain import is_gain_key
from gmac_graph.geometry import FloatArray, pose_from_matrix, rotation_error_deg, translation_error_mm
from gmac_graph.io.scene import Frame, Scene
from gmac_graph.priors.features import FeaturesPrior
from gmac_graph.rig import RigBatch, rig_batch
from gmac_graph.solve.engine import Engine, EngineOptions
from gmac_graph.solve.records import BatchRecord, camera_key
from gmac_graph.synthetic.generator import Knock, RigKind, SyntheticOptions, SyntheticStream

KNOCK_KINDS: tuple[RigKind, ...] = ("inward", "bar", "outward")
KNOCK_CAMERA = "c3"
KNOCK_ROT_DEG = 2.0
KNOCK_TRANS_M = 0.03

DEFAULTS = {
    "batches": 500,
    "baseline_batches": 50,
    "knock_trials": 3,
    "knock_batches": 20,
    "knock_at": 8,
    "still_move_batches": 40,
}
QUICK = {
    "batches": 30,
    "baseline_batches": 10,
    "knock_trials": 1,
    "knock_batches": 14,
    "knock_at": 6,
    "still_move_batches": 14,
}

EARLY_WINDOW = (3, 12)  # batches whose median time is the "early" update cost (inclusive)
LATE_COUNT = 10  # ... and the last this many the "late" one
RSS_AFTER_BATCH = 3

LM_MAX_ITERATIONS = 10
LM_RELATIVE_TOL = 1e-5

# targets
TARGET_RATIO = 1.2
TARGET_MEDIAN_S = 0.1
TARGET_RSS_GROWTH_MB = 50.0
TARGET_ROT_DEG = 0.1
TARGET_TRANS_MM = 5.0
TARGET_SPEEDUP = 10.0
TARGET_SPEEDUP_STEP = 50
TARGET_DETECT_DELAY = 2
TARGET_RECOVERY = 3


# ------------------------------------------------------------------------------------------------
# helpers


def _log(msg: str) -> None:
    """Progress line on stderr."""
    print(msg, file=sys.stderr, flush=True)


def _status_mb(field_name: str) -> float:
    """A memory field of /proc/self/status (``VmRSS``, ``VmHWM``) in MB (NaN where unavailable)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(field_name + ":"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    if field_name == "VmHWM":
        import resource

        return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024.0
    return float("nan")


def rss_mb() -> float:
    """The process's resident set size in MB."""
    return _status_mb("VmRSS")


def trim_heap() -> None:
    """Collect garbage and hand the freed heap back to the OS (glibc ``malloc_trim``; a no-op elsewhere),
    so that RSS measured afterwards reflects what is still alive."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def _median(xs: Sequence[float]) -> float:
    return float(np.median(xs)) if len(xs) else float("nan")


def _percentile(xs: Sequence[float], q: float) -> float:
    return float(np.percentile(xs, q)) if len(xs) else float("nan")


def _ratio(a: float, b: float) -> float:
    return a / b if math.isfinite(a) and math.isfinite(b) and b > 0 else float("nan")


def max_errors(engine: Engine, gt: dict[str, FloatArray]) -> tuple[float, float]:
    """Largest rotation (deg) and translation (mm) error over the cameras of the engine's estimate."""
    est = engine.estimate
    if est is None:
        return float("nan"), float("nan")
    rot = max(rotation_error_deg(gt[cid], est.T_ref_cam[c]) for c, cid in enumerate(engine.camera_ids))
    trans = max(translation_error_mm(gt[cid], est.T_ref_cam[c]) for c, cid in enumerate(engine.camera_ids))
    return rot, trans


def make_engine(scene: Scene, options: EngineOptions | None = None) -> Engine:
    """An engine for a synthetic stream's rig, started from its priors."""
    ids = scene.camera_ids
    assert scene.priors is not None
    return Engine(
        ids,
        [c.K for c in scene.cameras],
        ids.index(scene.reference),
        [scene.priors[cid] for cid in ids],
        options or EngineOptions(),
        FeaturesPrior().estimate,
    )


def to_batch(scene: Scene, frame: Frame) -> RigBatch:
    """One rendered frame as a fresh ``RigBatch`` (each engine gets its own: depth stacks cache work)."""
    ids = scene.camera_ids
    return rig_batch(
        ids,
        [c.K for c in scene.cameras],
        ids.index(scene.reference),
        [frame.depths.get(cid) for cid in ids],
        [frame.images.get(cid) for cid in ids],
    )


def timed_add(engine: Engine, batch: RigBatch) -> tuple[BatchRecord, float]:
    """``engine.add_batch`` and its wall time in seconds."""
    t0 = time.perf_counter()
    rec = engine.add_batch(batch)
    return rec, time.perf_counter() - t0


def full_resolve(
    engine: Engine, records: Sequence[BatchRecord], theta_before: gtsam.Values, sample_s: float
) -> tuple[float, float, int]:
    """What the step would cost without incremental inference: the new batch's sampling and
    association (``sample_s``, the same work the engine did), then one graph of every record's
    priors and plane factors so far, Levenberg-Marquardt from the estimate *before* this batch
    (``theta_before``; new variables at their record's initial value), and the marginal
    covariance of every current camera. Returns (seconds of sampling + graph building, seconds of
    LM + marginals, LM iterations)."""
    t0 = time.perf_counter()
    graph = gtsam.NonlinearFactorGraph()
    keys: set[int] = set()
    init: dict[int, FloatArray] = {}
    for rec in records:
        graph.push_back(engine.priors_of(rec))
        graph.push_back(engine.factors_of(rec))
        keys.update(camera_key(c, e) for c, e in enumerate(rec.epochs))
        for c, e, T in rec.new_values:
            init[camera_key(c, e)] = T
    values = gtsam.Values()
    for key in sorted(keys):
        if theta_before.exists(key):
            values.insert(key, theta_before.atPose3(key))
        else:
            values.insert(key, pose_from_matrix(init[key]))
    # the depth gains the factors read (one per camera, from the bootstrap on), with their priors
    for key in (int(k) for k in graph.keyVector()):
        if is_gain_key(key) and not values.exists(key):
            start = theta_before.atVector(key) if theta_before.exists(key) else np.array([1.0, 0.0])
            values.insert(key, start)
            graph.push_back(engine.kept_prior(key))
    t1 = time.perf_counter()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(LM_MAX_ITERATIONS)
    params.setRelativeErrorTol(LM_RELATIVE_TOL)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    marginals = gtsam.Marginals(graph, result)
    last = records[-1]
    for c, e in enumerate(last.epochs):
        marginals.marginalCovariance(camera_key(c, e))
    return sample_s + t1 - t0, time.perf_counter() - t1, int(optimizer.iterations())


def resolve_steps(n: int) -> list[int]:
    """The steps (batches so far) at which the full re-solve runs: 1, 2, 5, 10, 20, ... up to ``n``
    (and ``n`` itself)."""
    steps = [s for s in (1, 2, 5) if s <= n] + list(range(10, n + 1, 10))
    if n > 0 and n not in steps:
        steps.append(n)
    return steps


# ------------------------------------------------------------------------------------------------
# part 1 and 2: the still stream and its baselines


@dataclass
class BaselineRow:
    """Seconds per update of each variant at one step (number of batches so far)."""

    step: int
    summarized_s: float
    unsummarized_s: float
    resolve_build_s: float
    resolve_lm_s: float
    resolve_iterations: int
    factors_summarized: int
    factors_unsummarized: int

    @property
    def resolve_s(self) -> float:
        return self.resolve_build_s + self.resolve_lm_s

    @property
    def speedup(self) -> float:
        return _ratio(self.resolve_s, self.summarized_s)


@dataclass
class StillResult:
    """What the still stream measured (part 1) and the baselines (part 2)."""

    batches: int
    seconds: list[float] = field(default_factory=list)
    render_seconds: list[float] = field(default_factory=list)
    record_kb: list[float] = field(default_factory=list)
    factors_end: int = 0
    rss_early_mb: float = float("nan")
    rss_freed_mb: float = float("nan")  # just after the baselines were dropped (when they outlived batch 3)
    freed_after: int | None = None  # ... after this batch
    rss_end_mb: float = float("nan")
    peak_mb: float = float("nan")
    rot_deg: float = float("nan")
    trans_mm: float = float("nan")
    events: list[dict[str, object]] = field(default_factory=list)
    baseline_batches: int = 0
    baselines: list[BaselineRow] = field(default_factory=list)

    @property
    def bootstrap_s(self) -> float:
        return self.seconds[0] if self.seconds else float("nan")

    @property
    def early_s(self) -> float:
        lo, hi = EARLY_WINDOW
        return _median(self.seconds[lo : hi + 1])

    @property
    def late_s(self) -> float:
        return _median(self.seconds[1:][-LATE_COUNT:])

    @property
    def updates(self) -> list[float]:
        return self.seconds[1:]

    @property
    def growth_from(self) -> int:
        """The batch after which the RSS growth is counted: batch 3, or where the baselines were
        dropped when they were still alive at batch 3 (their memory would hide the engine's)."""
        if self.freed_after is not None and self.freed_after > RSS_AFTER_BATCH:
            return self.freed_after
        return RSS_AFTER_BATCH

    @property
    def rss_growth_mb(self) -> float:
        start = self.rss_freed_mb if self.growth_from != RSS_AFTER_BATCH else self.rss_early_mb
        return self.rss_end_mb - start


def run_still(batches: int, baseline_batches: int, seed: int) -> StillResult:
    """Stream ``batches`` batches of a still inward rig into the summarized engine; the first
    ``baseline_batches`` also go to the unsummarized engine, and the full re-solve runs at
    :func:`resolve_steps`."""
    stream = SyntheticStream(SyntheticOptions(kind="inward", seed=seed, n_frames=1))
    scene = stream.scene()
    res = StillResult(batches=batches, baseline_batches=min(baseline_batches, batches))
    engine = make_engine(scene)
    plain: Engine | None = (
        make_engine(scene, EngineOptions(summarize=False)) if res.baseline_batches else None
    )
    records: list[BatchRecord] = []
    steps = set(resolve_steps(res.baseline_batches))
    gt = stream.ground_truth()
    try:
        for k in range(batches):
            t0 = time.perf_counter()
            frame, gt = stream.batch(k)
            res.render_seconds.append(time.perf_counter() - t0)
            theta_before = engine.isam.calculateEstimate()
            rec, sec = timed_add(engine, to_batch(scene, frame))
            res.seconds.append(sec)
            res.record_kb.append(len(rec.to_bytes()) / 1024.0)
            line = f"still batch {k:3d}: summarized {sec:6.3f} s, {engine.factor_count} factors"
            if plain is not None:
                records.append(rec)
                _rec_plain, sec_plain = timed_add(plain, to_batch(scene, frame))
                line += f"; unsummarized {sec_plain:6.3f} s, {plain.factor_count} factors"
                step = k + 1
                if step in steps:
                    sample_s = sec - float(rec.stats["seconds_update"])
                    sec_build, sec_lm, iters = full_resolve(engine, records, theta_before, sample_s)
                    line += f"; full re-solve {sec_build:6.3f} + {sec_lm:6.3f} s ({iters} it)"
                    res.baselines.append(
                        BaselineRow(
                            step,
                            sec,
                            sec_plain,
                            sec_build,
                            sec_lm,
                            iters,
                            engine.factor_count,
                            plain.factor_count,
                        )
                    )
                if step >= res.baseline_batches:
                    plain = None
                    records = []
                    trim_heap()
                    res.rss_freed_mb, res.freed_after = rss_mb(), k
            if k == RSS_AFTER_BATCH:
                trim_heap()
                res.rss_early_mb = rss_mb()
            _log(line)
    finally:
        stream.close()
    trim_heap()
    res.rss_end_mb = rss_mb()
    res.peak_mb = _status_mb("VmHWM")
    res.factors_end = engine.factor_count
    res.rot_deg, res.trans_mm = max_errors(engine, gt)
    res.events = list(engine.events)
    return res


# ------------------------------------------------------------------------------------------------
# part 3: moves of every kind


@dataclass(frozen=True)
class Scenario:
    """One kind of move: ``knocks(knock_at, batches, trial)`` gives the stream's knocks; ``cameras``
    the cameras that move (none: a still stream); ``drift``: a move spread over every batch from
    the knock on (tracked, not necessarily flagged)."""

    name: str
    cameras: tuple[str, ...]
    rot_deg: float
    trans_m: float
    drift: bool = False

    def knocks(self, knock_at: int, batches: int, trial: int) -> tuple[Knock, ...]:
        if self.drift:
            return tuple(
                Knock(self.cameras[0], k, self.rot_deg, self.trans_m, seed=100 + trial)
                for k in range(knock_at, batches)
            )
        return tuple(
            Knock(c, knock_at, self.rot_deg, self.trans_m, seed=10 * trial + n)
            for n, c in enumerate(self.cameras)
        )


SCENARIOS: tuple[Scenario, ...] = (
    Scenario("knock 0.2 deg / 3 mm", (KNOCK_CAMERA,), 0.2, 0.003),
    Scenario("knock 0.5 deg / 8 mm", (KNOCK_CAMERA,), 0.5, 0.008),
    Scenario("knock 2 deg / 30 mm", (KNOCK_CAMERA,), KNOCK_ROT_DEG, KNOCK_TRANS_M),
    Scenario("knock 10 deg / 200 mm", (KNOCK_CAMERA,), 10.0, 0.20),
    Scenario("reference knock 1 deg / 20 mm", ("c0",), 1.0, 0.02),
    Scenario("double knock c2+c4 1 deg / 20 mm", ("c2", "c4"), 1.0, 0.02),
    Scenario("drift 0.02 deg + 0.3 mm per batch", (KNOCK_CAMERA,), 0.02, 0.0003, drift=True),
    Scenario("still, objects moving", (), 0.0, 0.0),
)
DRIFT_LAG = 5  # drift: tracked within this many batches' worth of drift
TARGET_EVENT_CPU_S = 1.0
TARGET_NON_EVENT_CPU_S = 0.05


@dataclass
class MoveResult:
    """One scenario on one rig."""

    scenario: Scenario
    kind: str
    seed: int
    knock_at: int
    batches: int
    detected_at: int | None  # the last of the moved cameras' first events (None: one missed)
    false_events: int
    suspect_batches: int  # camera-batches listed as suspect
    resolves: int  # batches with a re-solve
    event_cpu_s: float  # the most CPU seconds of a batch with a re-solve
    non_event_cpu_s: list[float]  # CPU seconds of every other batch after the bootstrap
    recovered_after: int | None  # batches after the knock until within the target, and staying there
    rot_deg: float
    trans_mm: float
    drift_err: tuple[float, float] = (float("nan"), float("nan"))  # worst error after the lag

    @property
    def delay(self) -> int | None:
        return None if self.detected_at is None else self.detected_at - self.knock_at


def run_move(
    scenario: Scenario, trial: int, kind: RigKind, seed: int, batches: int, knock_at: int
) -> MoveResult:
    """Stream ``batches`` batches of a rig moved as ``scenario`` says from batch ``knock_at``.
    CPU seconds (``time.process_time``) of ``Engine.add_batch`` only: the machine may be shared."""
    stream = SyntheticStream(
        SyntheticOptions(kind=kind, seed=seed, n_frames=1), knocks=scenario.knocks(knock_at, batches, trial)
    )
    scene = stream.scene()
    engine = make_engine(scene)
    cpu: list[float] = []
    resolved: list[bool] = []
    errors: list[tuple[float, float]] = []
    cam_errors: list[tuple[float, float]] = []
    suspect = 0
    try:
        for k in range(batches):
            frame, gt = stream.batch(k)
            batch = to_batch(scene, frame)
            t0 = time.process_time()
            rec = engine.add_batch(batch)
            cpu.append(time.process_time() - t0)
            resolved.append("resolve" in rec.stats)
            suspect += len(rec.stats.get("suspect", []))
            errors.append(max_errors(engine, gt))
            if scenario.drift:
                est = engine.estimate
                assert est is not None
                c = engine.camera_ids.index(scenario.cameras[0])
                cid = scenario.cameras[0]
                cam_errors.append(
                    (
                        rotation_error_deg(gt[cid], est.T_ref_cam[c]),
                        translation_error_mm(gt[cid], est.T_ref_cam[c]),
                    )
                )
            ev = ", ".join(f"{e['type']} {e['camera']}" for e in rec.stats.get("events", []))
            sus = rec.stats.get("suspect", [])
            _log(
                f"{scenario.name} ({kind}) batch {k:3d}: {cpu[-1]:6.3f} s CPU, max error "
                f"{errors[-1][0]:6.3f} deg / {errors[-1][1]:7.2f} mm{'  ' + ev if ev else ''}"
                f"{'  suspect ' + ','.join(sus) if sus else ''}"
            )
    finally:
        stream.close()
    moved = [e for e in engine.events if e.get("type") == "camera_moved" and int(e["batch"]) >= knock_at]
    firsts = []
    for cam in scenario.cameras:
        at = [int(e["batch"]) for e in moved if e["camera"] == cam]
        firsts.append(min(at) if at else None)
    detected_at = None if not scenario.cameras or None in firsts else max(f for f in firsts if f is not None)
    if scenario.drift:
        detected_at = None
    true_events = 0 if scenario.drift else sum(1 for f in firsts if f is not None)
    false_events = 0 if scenario.drift else len(engine.events) - true_events
    rot0, trans0 = errors[knock_at - 1]
    lim_rot, lim_trans = max(TARGET_ROT_DEG, 1.5 * rot0), max(TARGET_TRANS_MM, 1.5 * trans0)
    recovered_after: int | None = None
    for k in range(knock_at, batches):
        if all(r <= lim_rot and t <= lim_trans for r, t in errors[k:]):
            recovered_after = k - knock_at
            break
    drift_err = (float("nan"), float("nan"))
    if scenario.drift and len(cam_errors) > knock_at + DRIFT_LAG:
        tail = cam_errors[knock_at + DRIFT_LAG :]
        drift_err = (max(r for r, _ in tail), max(t for _, t in tail))
    non_event = [cpu[k] for k in range(1, batches) if not resolved[k]]
    event = [cpu[k] for k in range(1, batches) if resolved[k]]
    return MoveResult(
        scenario=scenario,
        kind=kind,
        seed=seed,
        knock_at=knock_at,
        batches=batches,
        detected_at=detected_at,
        false_events=false_events,
        suspect_batches=suspect,
        resolves=len(event),
        event_cpu_s=max(event) if event else float("nan"),
        non_event_cpu_s=non_event,
        recovered_after=recovered_after,
        rot_deg=errors[-1][0],
        trans_mm=errors[-1][1],
        drift_err=drift_err,
    )


# ------------------------------------------------------------------------------------------------
# tables


def _num(x: float, digits: int) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}f}"


def _opt_int(x: int | None, none: str = "never") -> str:
    return none if x is None else str(x)


def format_table(
    headers: Sequence[str], body: Sequence[Sequence[str]], markdown: bool, left: Sequence[int] = (0,)
) -> str:
    """A GitHub-markdown table, or plain text; columns in ``left`` left-aligned, the rest right-aligned."""
    if markdown:
        lines = [
            "| " + " | ".join(headers) + " |",
            "|" + "|".join(":---" if i in left else "---:" for i in range(len(headers))) + "|",
        ]
        lines += ["| " + " | ".join(row) + " |" for row in body]
        return "\n".join(lines)
    widths = [max(len(r[i]) for r in [headers, *body]) for i in range(len(headers))]

    def line(cells: Sequence[str]) -> str:
        parts = [
            c.ljust(w) if i in left else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ]
        return "  ".join(parts).rstrip()

    return "\n".join([line(headers), "  ".join("-" * w for w in widths), *(line(r) for r in body)])


def _heading(text: str, markdown: bool) -> str:
    return f"### {text}" if markdown else f"== {text} =="


def still_table(res: StillResult, markdown: bool) -> str:
    """Part 1: the summarized engine over the still stream, one row per quantity."""
    lo, hi = EARLY_WINDOW
    hi = min(hi, res.batches - 1)
    late_from = max(1, res.batches - LATE_COUNT)
    ups = res.updates
    rows = [
        ["batch 0 (bootstrap) (s)", _num(res.bootstrap_s, 3)],
        [f"median, batches {lo}-{hi} (s)", _num(res.early_s, 4)],
        [f"median, batches {late_from}-{res.batches - 1} (s)", _num(res.late_s, 4)],
        ["late / early", _num(_ratio(res.late_s, res.early_s), 2)],
        [f"median, batches 1-{res.batches - 1} (s)", _num(_median(ups), 4)],
        ["p90 (s)", _num(_percentile(ups, 90), 4)],
        ["max (s)", _num(max(ups) if ups else float("nan"), 4)],
        ["rendering, median per batch (s, not timed above)", _num(_median(res.render_seconds), 3)],
        ["factors at the end", str(res.factors_end)],
        [
            f"RSS after batch {RSS_AFTER_BATCH}"
            + (", baselines included" if res.growth_from != RSS_AFTER_BATCH else "")
            + " (MB)",
            _num(res.rss_early_mb, 1),
        ],
        *(
            [[f"RSS after batch {res.growth_from}, baselines dropped (MB)", _num(res.rss_freed_mb, 1)]]
            if res.growth_from != RSS_AFTER_BATCH
            else []
        ),
        ["RSS at the end (MB)", _num(res.rss_end_mb, 1)],
        [f"RSS growth after batch {res.growth_from} (MB)", _num(res.rss_growth_mb, 1)],
        ["peak RSS (MB, baselines included)", _num(res.peak_mb, 1)],
        [
            "stored record, mean (KB)",
            _num(float(np.mean(res.record_kb)) if res.record_kb else float("nan"), 1),
        ],
        ["final max rotation error (deg)", _num(res.rot_deg, 4)],
        ["final max translation error (mm)", _num(res.trans_mm, 2)],
        ["camera_moved events (false)", str(len(res.events))],
    ]
    return format_table(["quantity", "value"], rows, markdown)


def baseline_table(res: StillResult, markdown: bool) -> str:
    """Part 2: seconds per update of the three variants at the re-solve steps."""
    headers = [
        "batches so far",
        "iSAM2 summarized (s)",
        "iSAM2 unsummarized (s)",
        "full re-solve (s)",
        "of which LM (s)",
        "LM iterations",
        "speed-up vs re-solve",
        "factors (summ.)",
        "factors (unsumm.)",
    ]
    body = [
        [
            str(r.step) + (" (bootstrap)" if r.step == 1 else ""),
            _num(r.summarized_s, 4),
            _num(r.unsummarized_s, 4),
            _num(r.resolve_s, 4),
            _num(r.resolve_lm_s, 4),
            str(r.resolve_iterations),
            _num(r.speedup, 1) + "x",
            str(r.factors_summarized),
            str(r.factors_unsummarized),
        ]
        for r in res.baselines
    ]
    return format_table(headers, body, markdown)


def move_table(results: Sequence[MoveResult], markdown: bool) -> str:
    """Part 3: one row per scenario and rig."""
    headers = [
        "scenario",
        "rig",
        "moved at",
        "flagged at",
        "delay (batches)",
        "false events",
        "suspect (camera-batches)",
        "re-solves",
        "event batch (CPU s)",
        "other batches, median / max (CPU s)",
        "recovered after (batches)",
        "drift: worst error after 5 batches",
        "final rot (deg)",
        "final trans (mm)",
    ]
    body = []
    for r in results:
        sc = r.scenario
        top = max(r.non_event_cpu_s) if r.non_event_cpu_s else float("nan")
        body.append(
            [
                sc.name,
                f"{r.kind} (seed {r.seed})",
                str(r.knock_at) if sc.cameras else "-",
                "-" if not sc.cameras or sc.drift else _opt_int(r.detected_at),
                "-" if not sc.cameras or sc.drift else _opt_int(r.delay, "n/a"),
                str(r.false_events),
                str(r.suspect_batches),
                str(r.resolves),
                _num(r.event_cpu_s, 3),
                f"{_num(_median(r.non_event_cpu_s), 3)} / {_num(top, 3)}",
                _opt_int(r.recovered_after) if sc.cameras else "-",
                f"{_num(r.drift_err[0], 3)} deg / {_num(r.drift_err[1], 2)} mm" if sc.drift else "-",
                _num(r.rot_deg, 4),
                _num(r.trans_mm, 2),
            ]
        )
    return format_table(headers, body, markdown, left=(0, 1))


def _verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("met" if ok else "not met")


def _check(value: float, ok: bool) -> bool | None:
    return None if not math.isfinite(value) else ok


def targets_table(res: StillResult, moves: Sequence[MoveResult], markdown: bool) -> str:
    """Every target with the measured value and met / not met (n/a: not measured)."""
    rows: list[list[str]] = []

    def add(name: str, value: str, ok: bool | None, note: str = "") -> None:
        rows.append([name, value, _verdict(ok), note])

    ratio = _ratio(res.late_s, res.early_s)
    short = res.batches < EARLY_WINDOW[1] + 1 + LATE_COUNT
    add(
        f"late / early update time <= {TARGET_RATIO}x",
        _num(ratio, 2),
        _check(ratio, ratio <= TARGET_RATIO),
        "windows overlap (short run)" if short else "",
    )
    med = _median(res.updates)
    add(f"median update <= {TARGET_MEDIAN_S} s", _num(med, 4), _check(med, med <= TARGET_MEDIAN_S))
    growth = res.rss_growth_mb
    add(
        f"RSS growth < {TARGET_RSS_GROWTH_MB:g} MB",
        _num(growth, 1),
        _check(growth, growth < TARGET_RSS_GROWTH_MB),
        f"from batch {res.growth_from} to {res.batches - 1}",
    )
    add(
        f"still: final rotation <= {TARGET_ROT_DEG} deg",
        _num(res.rot_deg, 4),
        _check(res.rot_deg, res.rot_deg <= TARGET_ROT_DEG),
    )
    add(
        f"still: final translation <= {TARGET_TRANS_MM:g} mm",
        _num(res.trans_mm, 2),
        _check(res.trans_mm, res.trans_mm <= TARGET_TRANS_MM),
    )
    add("still: no camera_moved event", str(len(res.events)), len(res.events) == 0)
    if res.baselines:
        last = res.baselines[-1]
        note = f"at step {last.step}"
        if last.step < TARGET_SPEEDUP_STEP:
            note += f" (the target is for step {TARGET_SPEEDUP_STEP})"
        add(
            f"speed-up vs full re-solve >= {TARGET_SPEEDUP:g}x",
            _num(last.speedup, 1) + "x",
            _check(last.speedup, last.speedup >= TARGET_SPEEDUP),
            note,
        )
    else:
        add(f"speed-up vs full re-solve >= {TARGET_SPEEDUP:g}x", "n/a", None, "no baselines run")
    knocks = [r for r in moves if r.scenario.cameras and not r.scenario.drift]
    drifts = [r for r in moves if r.scenario.drift]
    stills = [r for r in moves if not r.scenario.cameras]
    if knocks:
        delays = [r.delay for r in knocks]
        add(
            f"every knock flagged within {TARGET_DETECT_DELAY} batches",
            ", ".join(_opt_int(d, "never") for d in delays),
            all(d is not None and d <= TARGET_DETECT_DELAY for d in delays),
            f"{len(knocks)} runs (0.2 deg / 3 mm to 10 deg / 200 mm, reference, double)",
        )
        false = [r.false_events for r in knocks]
        add("knocks: no false event", ", ".join(map(str, false)), all(f == 0 for f in false))
        rec = [r.recovered_after for r in knocks]
        add(
            f"knocks: back within max({TARGET_ROT_DEG} deg, 1.5x) / max({TARGET_TRANS_MM:g} mm, 1.5x) of the "
            f"pre-knock error within {TARGET_RECOVERY} batches",
            ", ".join(_opt_int(x) for x in rec),
            all(x is not None and x <= TARGET_RECOVERY for x in rec),
        )
        ev = [r.event_cpu_s for r in knocks if math.isfinite(r.event_cpu_s)]
        worst_ev = max(ev) if ev else float("nan")
        add(
            f"event batches <= {TARGET_EVENT_CPU_S:g} s CPU",
            _num(worst_ev, 3),
            _check(worst_ev, worst_ev <= TARGET_EVENT_CPU_S),
            "worst",
        )
    if drifts:
        worst = max(r.drift_err[0] for r in drifts)
        lim = DRIFT_LAG * drifts[0].scenario.rot_deg
        add(
            f"drift tracked within {DRIFT_LAG} batches (rotation error <= {lim:g} deg)",
            _num(worst, 3),
            _check(worst, worst <= lim),
            "the drifting camera, from the 5th batch of drift on",
        )
    if stills:
        false = sum(r.false_events for r in stills)
        add(
            "still with moving objects: no event",
            str(false),
            false == 0,
            f"{sum(r.batches for r in stills)} batches",
        )
    still_false = len(res.events)
    add(f"still stream of {res.batches} batches: no event", str(still_false), still_false == 0, "part 1")
    all_other = [x for r in moves for x in r.non_event_cpu_s]
    if all_other:
        med, top = _median(all_other), max(all_other)
        add(
            f"non-event batches <= {TARGET_NON_EVENT_CPU_S:g} s CPU",
            f"median {_num(med, 3)}, max {_num(top, 3)}",
            _check(top, top <= TARGET_NON_EVENT_CPU_S),
            "every batch without a re-solve in part 3",
        )
    if not moves:
        add("moves", "n/a", None, "none run")
    return format_table(["target", "measured", "status", "note"], rows, markdown, left=(0, 2, 3))


def _version(package: str) -> str:
    """An installed package's version ("?" where unknown)."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def header_line() -> str:
    """The machine, the time and the command line."""
    cpu = platform.processor() or platform.machine()
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    return (
        f"GMAC incremental benchmark -- {now} -- {cpu} ({platform.machine()}), {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, gtsam {_version('gtsam')} -- command: "
        f"{shlex.join(['python', *sys.argv])}"
    )


# ------------------------------------------------------------------------------------------------
# command line


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Options; those not given take the ``--quick`` values, or else the defaults."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--batches", type=int, help=f"still-stream batches (default {DEFAULTS['batches']})")
    parser.add_argument(
        "--baseline-batches",
        type=int,
        help=f"batches also fed to the baselines (default {DEFAULTS['baseline_batches']}; 0: none)",
    )
    parser.add_argument(
        "--knock-trials",
        type=int,
        help=f"rigs per move scenario, inward, bar, outward in turn (default {DEFAULTS['knock_trials']})",
    )
    parser.add_argument(
        "--knock-batches", type=int, help=f"batches per move run (default {DEFAULTS['knock_batches']})"
    )
    parser.add_argument(
        "--knock-at", type=int, help=f"the batch the moves start before (default {DEFAULTS['knock_at']})"
    )
    parser.add_argument(
        "--still-move-batches",
        type=int,
        help=f"batches of the still run of part 3 (default {DEFAULTS['still_move_batches']})",
    )
    parser.add_argument("--seed", type=int, default=100, help="synthetic rig seed (default 100)")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="short run: " + ", ".join(f"{k.replace('_', '-')} {v}" for k, v in QUICK.items()),
    )
    parser.add_argument("--markdown", action="store_true", help="print GitHub-markdown tables")
    args = parser.parse_args(argv)
    base = QUICK if args.quick else DEFAULTS
    for name, value in base.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.batches < 1:
        parser.error("--batches: expected at least 1")
    if args.baseline_batches < 0 or args.knock_trials < 0:
        parser.error("--baseline-batches, --knock-trials: expected non-negative numbers")
    if args.knock_at < 1:
        parser.error("--knock-at: expected at least 1 (batch 0 bootstraps)")
    if args.knock_trials and args.knock_batches <= args.knock_at:
        parser.error(f"--knock-batches: expected more than --knock-at ({args.knock_at})")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the three parts and print their tables and the targets; always returns 0."""
    args = parse_args(argv)
    md = args.markdown
    t_start = time.perf_counter()
    print(header_line())
    print(
        f"Still stream: inward rig, 6 cameras x 1 frame per batch at 640x480, seed {args.seed}, "
        f"{args.batches} batches; baselines on the first {min(args.baseline_batches, args.batches)}."
    )

    still = run_still(args.batches, args.baseline_batches, args.seed)
    print()
    print(_heading(f"summarized iSAM2 over a still stream ({still.batches} batches)", md))
    print()
    print(still_table(still, md))
    if still.baselines:
        print()
        print(
            _heading(
                f"seconds per update vs baselines (first {still.baseline_batches} batches; "
                f"full re-solve: LM, <= {LM_MAX_ITERATIONS} iterations, rel. tol {LM_RELATIVE_TOL:g})",
                md,
            )
        )
        print()
        print(baseline_table(still, md))

    moves: list[MoveResult] = []
    for scenario in SCENARIOS:
        for trial in range(args.knock_trials):
            kind = KNOCK_KINDS[trial % len(KNOCK_KINDS)]
            batches = args.still_move_batches if not scenario.cameras else args.knock_batches
            moves.append(run_move(scenario, trial, kind, args.seed + trial, batches, args.knock_at))
    if moves:
        print()
        print(
            _heading(
                f"moves: {args.knock_batches} batches per run, moved before batch {args.knock_at} (the still "
                f"runs {args.still_move_batches}); one frame per batch at 640x480; CPU seconds of add_batch",
                md,
            )
        )
        print()
        print(move_table(moves, md))

    print(_heading("targets", md))
    print()
    print(targets_table(still, moves, md))
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
