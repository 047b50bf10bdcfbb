"""Accuracy benchmark in the shape of Table III of the GMAC paper.

For every scene it scores the initial poses (``prior``), three ablations (``No RC``:
``use_reprojection=False``, ``No MC``: ``use_cycle=False``, ``No KP``: ``use_keypoints=False``) and
the full method (the default ``SolveOptions``) against the ground truth: rotation error (deg) and
translation error (mm), mean over the non-reference cameras (then over seeds), the solve's seconds,
and the median |depth disagreement| between the cameras' depth maps under the ground-truth poses
and under the row's poses (mm). Synthetic rigs add the gain over the prior,
``1 - err / prior_err`` (%), computed from the seed means.

Scenes: the synthetic rigs ``inward``, ``bar`` and ``outward`` (6 cameras x 2 frames at 640x480,
structured-light depth noise, priors exactly 1.1 deg / 50 mm off, seeds 100, 101, ...) and the
three TUM RGB-D fr3/cabinet segments (``seg_a``, ``seg_b``, ``seg_c``) with their own priors.

Usage::

    .venv/bin/python benchmarks/accuracy.py [--seeds N] [--rough] [--quick] [--markdown] [--only NAMES]

Progress goes to stderr; the tables and the summary go to stdout (``--markdown`` for the README).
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

import numpy as np

from gmac_graph.geometry import FloatArray
from gmac_graph.metrics import depth_disagreement, pose_errors
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene, initial_poses
from gmac_graph.scene import Scene, SceneError, load_scene
from gmac_graph.solve import batch_from_scene
from gmac_graph.synthetic import RigKind, SyntheticOptions, make_rig

REPO_ROOT = Path(__file__).resolve().parents[1]
DATA_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data"
TUM_DIR = "tum_fr3_cabinet"

SYNTHETIC_KINDS: tuple[RigKind, ...] = ("inward", "bar", "outward")
TUM_SEGMENTS: tuple[str, ...] = ("seg_a", "seg_b", "seg_c")
FIRST_SEED = 100

# (row name, the row's options from the defaults; None: the prior itself, no solve)
VARIANTS: tuple[tuple[str, Callable[[SolveOptions], SolveOptions] | None], ...] = (
    ("prior", None),
    ("No RC", lambda o: replace(o, use_reprojection=False)),
    ("No MC", lambda o: replace(o, use_cycle=False)),
    ("No KP", lambda o: replace(o, use_keypoints=False)),
    ("full", lambda o: o),
)
QUICK_ROWS = ("prior", "full")

PRIOR_ROT_DEG = 1.1
PRIOR_TRANS_M = 0.05
ROUGH_ROT_DEG = 3.0
ROUGH_TRANS_M = 0.15

# the summary's targets
SYN_ROT_DEG = 0.1
SYN_TRANS_MM = 5.0
TUM_TRANS_MM = 20.0


# ------------------------------------------------------------------------------------------------
# measurements


@dataclass(frozen=True)
class Measurement:
    """One row on one scene instance (one seed)."""

    rot_deg: float
    trans_mm: float
    seconds: float
    depth_gt_mm: float
    depth_est_mm: float


@dataclass
class RowResult:
    """One row aggregated over seeds."""

    name: str
    runs: list[Measurement] = field(default_factory=list)
    failures: int = 0

    def mean(self, attr: str) -> float:
        vals = [getattr(m, attr) for m in self.runs]
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.mean(vals)) if vals else float("nan")

    @property
    def rot_deg(self) -> float:
        return self.mean("rot_deg")

    @property
    def trans_mm(self) -> float:
        return self.mean("trans_mm")

    @property
    def seconds(self) -> float:
        return self.mean("seconds")

    @property
    def depth_gt_mm(self) -> float:
        return self.mean("depth_gt_mm")

    @property
    def depth_est_mm(self) -> float:
        return self.mean("depth_est_mm")


@dataclass
class SceneResult:
    name: str
    synthetic: bool
    instances: int
    rows: dict[str, RowResult]


@dataclass(frozen=True)
class SceneSpec:
    """A benchmark scene: its name and how to build each instance (one per seed)."""

    name: str
    synthetic: bool
    seeds: tuple[int, ...]
    build: Callable[[int], Scene]


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _pose_list(scene: Scene, poses: dict[str, FloatArray]) -> list[FloatArray]:
    return [poses.get(cid, np.eye(4)) for cid in scene.camera_ids]


def measure_scene(scene: Scene, rows: Sequence[str], seed: int, label: str) -> dict[str, Measurement | None]:
    """Score the prior and every solve variant in ``rows`` on one scene (None: the solve failed)."""
    if scene.ground_truth is None:
        raise SceneError(f"{label}: the scene has no ground truth to score against")
    gt = scene.ground_truth
    base = SolveOptions(seed=seed)
    batch = batch_from_scene(scene, base)
    depth_gt_mm = 1000.0 * depth_disagreement(batch.K, batch.depths, _pose_list(scene, gt))
    out: dict[str, Measurement | None] = {}
    for name, change in VARIANTS:
        if name not in rows:
            continue
        seconds = 0.0
        if change is None:
            poses = dict(zip(scene.camera_ids, initial_poses(scene, "scene"), strict=True))
        else:
            try:
                calib = calibrate_scene(scene, change(base), prior="scene")
            except Exception as exc:  # a failed solve is a result, not the end of the benchmark
                _log(f"  {label} {name}: solve failed: {type(exc).__name__}: {exc}")
                out[name] = None
                continue
            poses = calib.poses()
            seconds = float(calib.stats.get("seconds", float("nan")))
        err = pose_errors(gt, poses, scene.reference)
        depth_est_mm = 1000.0 * depth_disagreement(batch.K, batch.depths, _pose_list(scene, poses))
        m = Measurement(err.mean_rot_deg, err.mean_trans_mm, seconds, depth_gt_mm, depth_est_mm)
        out[name] = m
        _log(
            f"  {label} {name:6s} rot {m.rot_deg:7.3f} deg  trans {m.trans_mm:7.2f} mm  "
            f"{m.seconds:6.1f} s  depth gt {depth_gt_mm:5.2f} / est {depth_est_mm:5.2f} mm"
        )
    return out


def run_scene(spec: SceneSpec, rows: Sequence[str]) -> SceneResult:
    result = SceneResult(spec.name, spec.synthetic, 0, {n: RowResult(n) for n, _ in VARIANTS if n in rows})
    for seed in spec.seeds:
        label = f"{spec.name}[seed {seed}]" if spec.synthetic else spec.name
        t0 = time.perf_counter()
        scene = spec.build(seed)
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


def synthetic_spec(kind: RigKind, seeds: tuple[int, ...], rot_deg: float, trans_m: float) -> SceneSpec:
    def build(seed: int) -> Scene:
        return make_rig(
            SyntheticOptions(
                kind=kind, seed=seed, prior_rot_deg=rot_deg, prior_trans_m=trans_m, depth_noise=True
            )
        )

    return SceneSpec(kind, True, seeds, build)


def tum_spec(segment: str, path: Path) -> SceneSpec:
    def build(_seed: int) -> Scene:
        return load_scene(path)

    return SceneSpec(segment, False, (0,), build)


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


def scene_table(res: SceneResult, markdown: bool) -> str:
    headers = ["method", "rot (deg)", "trans (mm)", "time (s)", "depth GT (mm)", "depth est (mm)"]
    if res.synthetic:
        headers += ["rot gain (%)", "trans gain (%)"]
    prior = res.rows.get("prior")
    body = []
    for row in res.rows.values():
        name = row.name if not row.failures else f"{row.name} ({row.failures} failed)"
        cells = [
            name,
            _num(row.rot_deg, 3),
            _num(row.trans_mm, 2),
            _num(row.seconds, 1),
            _num(row.depth_gt_mm, 2),
            _num(row.depth_est_mm, 2),
        ]
        if res.synthetic:
            if prior is None or row.name == "prior":
                cells += ["", ""]
            else:
                cells += [
                    _num(_gain(row.rot_deg, prior.rot_deg), 1),
                    _num(_gain(row.trans_mm, prior.trans_mm), 1),
                ]
        body.append(cells)
    return format_table(headers, body, markdown)


def rough_table(results: Sequence[SceneResult], markdown: bool) -> str:
    headers = [
        "rig",
        "prior rot (deg)",
        "prior trans (mm)",
        "rot (deg)",
        "trans (mm)",
        "time (s)",
        "depth GT (mm)",
        "depth est (mm)",
        "rot gain (%)",
        "trans gain (%)",
    ]
    body = []
    for res in results:
        p, f = res.rows["prior"], res.rows["full"]
        name = res.name if not f.failures else f"{res.name} ({f.failures} failed)"
        errors = [_num(p.rot_deg, 3), _num(p.trans_mm, 2), _num(f.rot_deg, 3), _num(f.trans_mm, 2)]
        depth = [_num(f.seconds, 1), _num(f.depth_gt_mm, 2), _num(f.depth_est_mm, 2)]
        gains = [_num(_gain(f.rot_deg, p.rot_deg), 1), _num(_gain(f.trans_mm, p.trans_mm), 1)]
        body.append([name, *errors, *depth, *gains])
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


def header_line() -> str:
    cpu = platform.processor() or platform.machine()
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    return (
        f"GMAC accuracy benchmark -- {now} -- {cpu} ({platform.machine()}), {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, git {_git_revision()}"
    )


def summary(results: Sequence[SceneResult]) -> list[str]:
    lines = []
    for res in results:
        full = res.rows.get("full")
        if full is None or not full.runs:
            lines.append(f"- {res.name}: no full solve to judge")
            continue
        if res.synthetic:
            ok = full.rot_deg <= SYN_ROT_DEG and full.trans_mm <= SYN_TRANS_MM
            lines.append(
                f"- {res.name}: {'PASS' if ok else 'FAIL'} -- full {_num(full.rot_deg, 3)} deg "
                f"(<= {SYN_ROT_DEG}), {_num(full.trans_mm, 2)} mm (<= {SYN_TRANS_MM:g})"
                + (f", {full.failures} failed solve(s)" if full.failures else "")
            )
        else:
            depth_ok = full.depth_est_mm < full.depth_gt_mm
            trans_ok = full.trans_mm <= TUM_TRANS_MM
            lines.append(
                f"- {res.name}: {'PASS' if depth_ok and trans_ok else 'FAIL'} -- depth disagreement "
                f"{_num(full.depth_est_mm, 2)} mm vs ground truth {_num(full.depth_gt_mm, 2)} mm "
                f"({'below' if depth_ok else 'not below'}), translation {_num(full.trans_mm, 2)} mm "
                f"(<= {TUM_TRANS_MM:g}: {'yes' if trans_ok else 'no'})"
            )
    return lines


# ------------------------------------------------------------------------------------------------
# command line


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--seeds", type=int, default=3, help="synthetic seeds per rig kind (default 3)")
    parser.add_argument("--rough", action="store_true", help="also run the synthetic rigs from rough priors")
    parser.add_argument("--quick", action="store_true", help="one seed, synthetic only, prior and full rows")
    parser.add_argument("--markdown", action="store_true", help="print GitHub-markdown tables")
    parser.add_argument(
        "--only",
        default="",
        help="comma-separated scene names to run (inward, bar, outward, seg_a, seg_b, seg_c)",
    )
    parser.add_argument(
        "--data", type=Path, default=DATA_ROOT, help=f"the shared data folder (default {DATA_ROOT})"
    )
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds: expected at least 1")
    known = set(SYNTHETIC_KINDS) | set(TUM_SEGMENTS)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = [s for s in only if s not in known]
    if unknown:
        parser.error(
            f"--only: unknown scene(s) {', '.join(unknown)} (expected some of {', '.join(sorted(known))})"
        )
    args.only = only
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    n_seeds = 1 if args.quick else args.seeds
    seeds = tuple(range(FIRST_SEED, FIRST_SEED + n_seeds))
    rows = QUICK_ROWS if args.quick else tuple(name for name, _ in VARIANTS)
    # --quick runs the synthetic rigs only, unless --only names scenes explicitly
    wanted = (
        set(args.only) if args.only else set(SYNTHETIC_KINDS) | (set() if args.quick else set(TUM_SEGMENTS))
    )

    print(header_line())
    notes: list[str] = []
    specs = [synthetic_spec(k, seeds, PRIOR_ROT_DEG, PRIOR_TRANS_M) for k in SYNTHETIC_KINDS if k in wanted]
    tum_root = args.data / TUM_DIR
    for seg in TUM_SEGMENTS:
        if seg not in wanted:
            continue
        path = tum_root / seg
        if (path / "scene.json").is_file():
            specs.append(tum_spec(seg, path))
        else:
            notes.append(f"note: {seg} skipped: {path / 'scene.json'} not found")
    if any(s.synthetic for s in specs):
        print(
            f"Synthetic: 6 cameras x 2 frames, 640x480, structured-light depth noise, priors "
            f"{PRIOR_ROT_DEG} deg / {PRIOR_TRANS_M * 1000:g} mm, seeds {seeds[0]}..{seeds[-1]}."
        )
    print(
        "Errors: mean over non-reference cameras, then over seeds; "
        "depth: median |depth disagreement| between cameras."
    )
    for note in notes:
        print(note)

    t_start = time.perf_counter()
    results: list[SceneResult] = []
    for spec in specs:
        res = run_scene(spec, rows)
        results.append(res)
        kind = f"synthetic, {res.instances} seed(s)" if res.synthetic else "TUM RGB-D fr3/cabinet"
        print()
        print(_heading(f"{spec.name} ({kind})", args.markdown))
        print()
        print(scene_table(res, args.markdown))

    rough: list[SceneResult] = []
    if args.rough:
        for kind in SYNTHETIC_KINDS:
            if kind in wanted:
                rough.append(run_scene(synthetic_spec(kind, seeds, ROUGH_ROT_DEG, ROUGH_TRANS_M), QUICK_ROWS))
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

    print()
    print(_heading("summary", args.markdown))
    print()
    for line in summary(results) or ["- nothing was run"]:
        print(line)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
