"""Speed benchmark (issue 19): the batch solve per phase and per camera count, the whole
``gmac calibrate`` command, the stream's per-batch update and a knock's re-solve, each beside the
accuracy it reached.

Four parts, each printed as one table (``--markdown`` for docs/benchmarks.md):

1. **Batch solve** per camera count (``--cameras``, default 4, 6, 8, 12, 24): an inward rig of n
   cameras x 2 frames at 640x480 with structured-light depth noise and priors 1.1 deg / 50 mm off
   (the accuracy benchmark's rigs), solved by ``calibrate_scene(scene, SolveOptions(seed), "scene")``
   once per seed (``--runs``, default 3: seeds 100, 101, ...). Per count: the median over the runs
   of the solve's CPU seconds (``stats.cpu_seconds``, ``time.process_time``) and wall seconds
   (``stats.seconds``), of each phase's CPU seconds (setup / associate / optimize / marginals), the
   outer iterations, and the mean and worst rotation and translation error over the runs.
2. **The whole command**: ``gmac calibrate SCENE --prior scene --out FILE`` on the 6-camera rigs
   written to disk, as a subprocess: its wall seconds and CPU seconds (user + system of the child),
   median over the runs; run in this environment as it is, and again with Python's compiled
   modules cached (``compiled``: ``PYTHONPYCACHEPREFIX`` in a temporary folder, warmed by one
   untimed run; ``PYTHONDONTWRITEBYTECODE`` unset). An installed ``gmac`` runs from compiled
   modules (pip compiles them at install, Python caches them on first use); a development
   environment that sets ``PYTHONDONTWRITEBYTECODE`` compiles every one of GMAC's modules on
   every command (0.13 s of CPU on the development machine).
3. **The stream** (``--stream-batches``, default 200): a still inward rig of 6 cameras, one frame
   per batch, fed to the default engine (``benchmarks/incremental.py``'s harness). Per batch after
   the bootstrap, the CPU and wall seconds of ``Engine.add_batch`` (rendering is not timed): median,
   p95 and max, the median of the first and the last tenth of the batches and their ratio (flat
   cost), and the worst camera's error at the end.
4. **A knock** (``--knock-batches``, default 14, knocked before batch 8): c3 of an inward rig knocked
   2 deg / 30 mm; the CPU seconds of the costliest re-solving batch, the batches until the
   ``camera_moved`` event, and the worst error at the end.

A last table compares the figures with the issue's targets. Progress goes to stderr; the tables to
stdout. The header names the machine and its load average at the start and at the end: wall
seconds on a shared machine are inflated by the load, the CPU seconds are the figures to read.
It also gives the CPU seconds of a fixed reference workload at the start and at the end
(:func:`reference_cpu_s`): on a shared VM the machine's own speed swings (the development VM ran
the same loop in 0.31 and 0.66 s a minute apart, nothing else running), and every CPU figure with
it. A change is measured against its parent in the same session, alternating, and the work it
saves is counted where the swing would hide it (instructions, under ``valgrind --tool=callgrind``).

Usage::

    .venv/bin/python benchmarks/speed.py [--cameras 4,6,8,12,24] [--runs 3] [--stream-batches 200]
        [--knock-batches 14] [--quick] [--markdown]

``--quick``: 4 and 6 cameras, 2 runs, 30 stream batches, no knock (a smoke test).
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gmac_graph.io.scene import write_scene
from gmac_graph.measure.metrics import pose_errors
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene
from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream, make_rig

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy  # the accuracy benchmark's rigs (beside this file)
import incremental  # the stream harness

CAMERAS = (4, 6, 8, 12, 24)
PHASES = ("setup", "associate", "optimize", "marginals")
FIRST_SEED = 100
KNOCK_AT = 8

# the targets (CPU seconds, the median of the runs)
TARGET_SOLVE_6_S = 1.0
TARGET_COMMAND_6_S = 2.0
TARGET_SOLVE_S = {12: 3.0, 24: 6.0}
TARGET_STREAM_MEDIAN_S = 0.05
TARGET_STREAM_P95_S = 0.1
TARGET_FLAT_RATIO = 1.2
TARGET_KNOCK_S = 1.0


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _median(xs: Sequence[float]) -> float:
    return float(np.median(xs)) if len(xs) else float("nan")


def _num(x: float, digits: int) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}f}"


# ------------------------------------------------------------------------------------------------
# part 1 and 2: the batch solve and the command


@dataclass
class SolveRun:
    cpu_s: float
    wall_s: float
    phases_cpu: dict[str, float]
    outer: int
    rot_deg: float  # mean over the non-reference cameras
    trans_mm: float
    worst_rot_deg: float
    worst_trans_mm: float


@dataclass
class CountResult:
    n_cameras: int
    runs: list[SolveRun] = field(default_factory=list)
    command_wall_s: list[float] = field(default_factory=list)
    command_cpu_s: list[float] = field(default_factory=list)
    compiled_wall_s: list[float] = field(default_factory=list)  # the command, modules compiled once
    compiled_cpu_s: list[float] = field(default_factory=list)


def _rig(n: int, seed: int) -> Any:
    inward = accuracy.SYNTHETIC_BY_NAME["inward"]
    opts = accuracy._rig_options(inward, seed, accuracy.PRIOR_ROT_DEG, accuracy.PRIOR_TRANS_M)
    return make_rig(replace(opts, n_cameras=n, n_frames=2))


def _gmac() -> list[str]:
    """The ``gmac`` command of this interpreter's environment."""
    exe = Path(sys.executable).with_name("gmac")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "service.cli"]


def run_command(scene_dir: Path, out: Path, bytecode_cache: Path | None = None) -> tuple[float, float]:
    """``gmac calibrate scene_dir --prior scene --out out``: (wall s, CPU s of the child); with
    ``bytecode_cache``, the child writes and reads its compiled modules there."""
    env = None
    if bytecode_cache is not None:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = str(bytecode_cache)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(
        [*_gmac(), "calibrate", str(scene_dir), "--prior", "scene", "--out", str(out)],
        check=True,
        stdout=subprocess.DEVNULL,
        env=env,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def run_count(n: int, runs: int, command: bool) -> CountResult:
    res = CountResult(n)
    compiled_dir = tempfile.TemporaryDirectory()  # the command's compiled modules, kept over the runs
    compiled = Path(compiled_dir.name)
    for r in range(runs):
        seed = FIRST_SEED + r
        t0 = time.perf_counter()
        scene = _rig(n, seed)
        _log(f"{n} cameras, seed {seed}: rig built in {time.perf_counter() - t0:.1f} s")
        c0 = time.process_time()
        calib = calibrate_scene(scene, SolveOptions(seed=seed), prior="scene")
        cpu = time.process_time() - c0  # the prior's placement included (the scene's: none)
        st = calib.stats
        err = pose_errors(scene.ground_truth or {}, calib.poses(), scene.reference)
        run = SolveRun(
            cpu_s=float(st.get("cpu_seconds", cpu)),
            wall_s=float(st["seconds"]),
            phases_cpu={k: float(v) for k, v in (st.get("cpu_seconds_by_phase") or {}).items()},
            outer=int(st["outer_iterations"]),
            rot_deg=err.mean_rot_deg,
            trans_mm=err.mean_trans_mm,
            worst_rot_deg=max(err.rot_deg.values()),
            worst_trans_mm=max(err.trans_mm.values()),
        )
        res.runs.append(run)
        _log(
            f"  solve {run.cpu_s:.2f} s CPU / {run.wall_s:.2f} s wall, {run.outer} outer iterations, "
            f"rot {run.rot_deg:.3f} (worst {run.worst_rot_deg:.3f}) deg, trans {run.trans_mm:.2f} "
            f"(worst {run.worst_trans_mm:.2f}) mm"
        )
        if command:
            with tempfile.TemporaryDirectory() as tmp:
                scene_dir = Path(tmp) / "scene"
                write_scene(scene, scene_dir)
                wall, cpu = run_command(scene_dir, Path(tmp) / "calibration.json")
                if r == 0:  # compile once, untimed
                    run_command(scene_dir, Path(tmp) / "calibration.json", compiled)
                wall_c, cpu_c = run_command(scene_dir, Path(tmp) / "calibration.json", compiled)
            res.command_wall_s.append(wall)
            res.command_cpu_s.append(cpu)
            res.compiled_wall_s.append(wall_c)
            res.compiled_cpu_s.append(cpu_c)
            _log(
                f"  gmac calibrate: {cpu:.2f} s CPU / {wall:.2f} s wall; modules compiled: "
                f"{cpu_c:.2f} s CPU / {wall_c:.2f} s wall"
            )
    compiled_dir.cleanup()
    return res


# ------------------------------------------------------------------------------------------------
# part 3 and 4: the stream and a knock


@dataclass
class StreamResult:
    batches: int
    bootstrap_cpu_s: float
    cpu_s: list[float]  # per batch after the bootstrap
    wall_s: list[float]
    rot_deg: float  # the worst camera at the end
    trans_mm: float

    def tenth(self, last: bool) -> float:
        k = max(1, len(self.cpu_s) // 10)
        return _median(self.cpu_s[-k:] if last else self.cpu_s[:k])


def run_stream(batches: int, seed: int = FIRST_SEED) -> StreamResult:
    stream = SyntheticStream(SyntheticOptions(kind="inward", seed=seed, n_frames=1))
    scene = stream.scene()
    engine = incremental.make_engine(scene)
    cpu: list[float] = []
    wall: list[float] = []
    gt = stream.ground_truth()
    try:
        for k in range(batches):
            frame, gt = stream.batch(k)
            batch = incremental.to_batch(scene, frame)
            c0, t0 = time.process_time(), time.perf_counter()
            engine.add_batch(batch)
            cpu.append(time.process_time() - c0)
            wall.append(time.perf_counter() - t0)
            if k % 25 == 0 or k == batches - 1:
                _log(f"stream batch {k:4d}: {cpu[-1]:.3f} s CPU / {wall[-1]:.3f} s wall")
    finally:
        stream.close()
    rot, trans = incremental.max_errors(engine, gt)
    return StreamResult(batches, cpu[0], cpu[1:], wall[1:], rot, trans)


def run_knock(batches: int, seed: int = FIRST_SEED) -> incremental.MoveResult:
    scenario = next(s for s in incremental.SCENARIOS if s.name.startswith("knock 2 deg"))
    return incremental.run_move(scenario, 0, "inward", seed, batches, KNOCK_AT)


# ------------------------------------------------------------------------------------------------
# tables


def format_table(headers: Sequence[str], body: Sequence[Sequence[str]], markdown: bool) -> str:
    if markdown:
        lines = ["| " + " | ".join(headers) + " |", "|:---|" + "---:|" * (len(headers) - 1)]
        lines += ["| " + " | ".join(row) + " |" for row in body]
        return "\n".join(lines)
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(headers)]
    out = ["  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))]
    out += ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in body]
    return "\n".join(out)


def solve_table(results: Sequence[CountResult], markdown: bool) -> str:
    headers = [
        "cameras",
        "runs",
        "solve CPU (s)",
        "solve wall (s)",
        "setup / assoc / optimize / marginals CPU (s)",
        "outer its",
        "command CPU (s)",
        "command wall (s)",
        "command CPU, compiled (s)",
        "rot (deg)",
        "worst rot (deg)",
        "trans (mm)",
        "worst trans (mm)",
    ]
    body = []
    for r in results:
        phases = " / ".join(
            _num(_median([x.phases_cpu.get(p, float("nan")) for x in r.runs]), 2) for p in PHASES
        )
        body.append(
            [
                str(r.n_cameras),
                str(len(r.runs)),
                _num(_median([x.cpu_s for x in r.runs]), 2),
                _num(_median([x.wall_s for x in r.runs]), 2),
                phases,
                _num(_median([float(x.outer) for x in r.runs]), 0),
                _num(_median(r.command_cpu_s), 2) if r.command_cpu_s else "-",
                _num(_median(r.command_wall_s), 2) if r.command_wall_s else "-",
                _num(_median(r.compiled_cpu_s), 2) if r.compiled_cpu_s else "-",
                _num(float(np.mean([x.rot_deg for x in r.runs])), 3),
                _num(max(x.worst_rot_deg for x in r.runs), 3),
                _num(float(np.mean([x.trans_mm for x in r.runs])), 2),
                _num(max(x.worst_trans_mm for x in r.runs), 2),
            ]
        )
    return format_table(headers, body, markdown)


def stream_table(s: StreamResult, knock: incremental.MoveResult | None, markdown: bool) -> str:
    headers = ["what", "CPU (s)", "wall (s)", "worst error at the end"]
    err = f"{s.rot_deg:.3f} deg / {s.trans_mm:.2f} mm"
    body = [
        ["bootstrap (batch 0)", _num(s.bootstrap_cpu_s, 3), "", ""],
        [f"per batch, median of {len(s.cpu_s)}", _num(_median(s.cpu_s), 3), _num(_median(s.wall_s), 3), err],
        [
            "per batch, p95",
            _num(float(np.percentile(s.cpu_s, 95)), 3),
            _num(float(np.percentile(s.wall_s, 95)), 3),
            "",
        ],
        ["per batch, max", _num(max(s.cpu_s), 3), _num(max(s.wall_s), 3), ""],
        [
            "median of the first / last tenth",
            f"{_num(s.tenth(False), 3)} / {_num(s.tenth(True), 3)}",
            "",
            f"ratio {_num(s.tenth(True) / s.tenth(False), 2)}",
        ],
    ]
    if knock is not None:
        delay = "never" if knock.delay is None else f"{knock.delay} batch(es)"
        body.append(
            [
                "knock 2 deg / 30 mm: costliest re-solving batch",
                _num(knock.event_cpu_s, 3),
                "",
                f"moved event after {delay}; {knock.rot_deg:.3f} deg / {knock.trans_mm:.2f} mm at the end",
            ]
        )
    return format_table(headers, body, markdown)


def targets_table(
    results: Sequence[CountResult],
    s: StreamResult | None,
    knock: incremental.MoveResult | None,
    markdown: bool,
) -> str:
    rows: list[list[str]] = []

    def add(name: str, value: float, limit: float) -> None:
        ok = math.isfinite(value) and value <= limit
        rows.append([name, f"<= {limit:g}", _num(value, 3), "met" if ok else "MISSED"])

    by_n = {r.n_cameras: r for r in results}
    if 6 in by_n:
        add("6 cameras: solve CPU s (median)", _median([x.cpu_s for x in by_n[6].runs]), TARGET_SOLVE_6_S)
        add("6 cameras: solve wall s (median)", _median([x.wall_s for x in by_n[6].runs]), TARGET_SOLVE_6_S)
        if by_n[6].command_cpu_s:
            add("6 cameras: gmac calibrate CPU s", _median(by_n[6].command_cpu_s), TARGET_COMMAND_6_S)
            add("6 cameras: gmac calibrate wall s", _median(by_n[6].command_wall_s), TARGET_COMMAND_6_S)
        if by_n[6].compiled_cpu_s:
            add(
                "6 cameras: gmac calibrate CPU s, modules compiled",
                _median(by_n[6].compiled_cpu_s),
                TARGET_COMMAND_6_S,
            )
    for n, limit in TARGET_SOLVE_S.items():
        if n in by_n:
            add(f"{n} cameras: solve CPU s (median)", _median([x.cpu_s for x in by_n[n].runs]), limit)
    if s is not None:
        add("stream: per-batch CPU s, median", _median(s.cpu_s), TARGET_STREAM_MEDIAN_S)
        add("stream: per-batch CPU s, p95", float(np.percentile(s.cpu_s, 95)), TARGET_STREAM_P95_S)
        add("stream: last / first tenth", s.tenth(True) / s.tenth(False), TARGET_FLAT_RATIO)
    if knock is not None:
        add("knock: re-solving batch CPU s", knock.event_cpu_s, TARGET_KNOCK_S)
    return format_table(["target", "limit", "measured", "verdict"], rows, markdown)


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def reference_cpu_s() -> float:
    """CPU seconds of a fixed workload (a Python loop and small array operations, like a solve's
    mix): the machine's speed at that moment. On a shared VM it swings (the development VM: 0.31
    to 0.66 s within a minute, nothing else running), and every CPU figure with it; the figures of
    one run compare with each other, another run's only beside its own reference."""
    c0 = time.process_time()
    total = 0
    for k in range(2_000_000):
        total += k
    x = np.arange(400.0)
    for _ in range(40_000):
        x = np.sqrt(x * x + 1.0) - 1.0
    return time.process_time() - c0


def header_line(argv: Sequence[str]) -> str:
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    return (
        f"GMAC speed benchmark -- {now} -- {accuracy._cpu_model()} ({platform.machine()}), "
        f"{os.cpu_count()} CPUs, load average {_load()} (1/5/15 min), Python {platform.python_version()}, "
        f"git {accuracy._git_revision()} -- command: speed.py {' '.join(argv)}"
    )


# ------------------------------------------------------------------------------------------------
# command line


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--cameras", default=None, help="comma-separated camera counts (default 4,6,8,12,24)")
    parser.add_argument("--runs", type=int, default=None, help="seeds per camera count (default 3)")
    parser.add_argument("--stream-batches", type=int, default=None, help="stream batches (default 200)")
    parser.add_argument("--knock-batches", type=int, default=None, help="knock batches (default 14; 0: none)")
    parser.add_argument("--no-command", action="store_true", help="leave out the gmac calibrate subprocess")
    parser.add_argument("--quick", action="store_true", help="a smoke test (see the module docstring)")
    parser.add_argument("--markdown", action="store_true", help="print GitHub-markdown tables")
    args = parser.parse_args(argv)
    quick = args.quick
    if args.cameras is None:
        args.cameras = "4,6" if quick else ",".join(str(n) for n in CAMERAS)
    if args.runs is None:
        args.runs = 2 if quick else 3
    if args.stream_batches is None:
        args.stream_batches = 30 if quick else 200
    if args.knock_batches is None:
        args.knock_batches = 0 if quick else 14
    try:
        args.camera_counts = [int(x) for x in args.cameras.split(",") if x]
    except ValueError:
        parser.error(f"--cameras: expected comma-separated integers, got {args.cameras!r}")
    if any(n < 2 for n in args.camera_counts) or args.runs < 1:
        parser.error("--cameras: at least 2 cameras each; --runs: at least 1")
    if 0 < args.knock_batches <= KNOCK_AT:
        parser.error(f"--knock-batches: the knock comes before batch {KNOCK_AT}: expected more batches")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    header = header_line(argv_list)
    ref_start = reference_cpu_s()
    t0 = time.perf_counter()
    results = [run_count(n, args.runs, not args.no_command and n == 6) for n in args.camera_counts]
    stream = run_stream(args.stream_batches) if args.stream_batches > 1 else None
    knock = run_knock(args.knock_batches) if args.knock_batches > 0 else None
    print(header)
    print(
        f"load average at the end {_load()}; {time.perf_counter() - t0:.0f} s in all; reference workload "
        f"{ref_start:.3f} s CPU at the start, {reference_cpu_s():.3f} s at the end (the machine's speed)"
    )
    print()
    print(
        "Batch solve: inward rig, n cameras x 2 frames at 640x480, priors 1.1 deg / 50 mm, median of the runs"
    )
    print(solve_table(results, args.markdown))
    if stream is not None:
        print()
        print(f"Stream: still inward rig, 6 cameras, one frame per batch, {stream.batches} batches")
        print(stream_table(stream, knock, args.markdown))
    print()
    print("Targets of issue 19")
    print(targets_table(results, stream, knock, args.markdown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
