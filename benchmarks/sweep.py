"""Trust sweep (issue 18): is the calibration ever wrong while it says it is right, and do its sigmas
match its errors?

Many small synthetic rigs (320x240, 2 frames, structured-light depth noise, priors exactly 1.1 deg /
50 mm off): every rig kind of the generator (``inward``; ``inward60``: 60 deg between neighbouring
cameras, little overlap; ``bar``; ``outward``: the ring at the default 63 deg field of view, 20-40 %
overlap between neighbours; ``outward100``: 100 deg) x artefacts (none, ``speckle``, ``correlated``,
``all``) x 4-12 cameras, each from its own seed, calibrated as ``gmac calibrate --prior scene`` does
(:func:`gmac_graph.pipeline.calibrate_scene`). Per rig and camera it records the error against the
ground truth, the published status and the NEES of the error under the published covariance.

A camera is *right* within 0.2 deg and 8 mm of the truth and *wrong* beyond 0.5 deg or 20 mm (in
between: neither, counted apart). Per run (one row per rig kind and artefact) the table gives the
cameras right, right but flagged (a false alarm: any status but ``ok``), wrong and flagged (caught),
wrong and ``ok`` (silent), the rigs that exit 3 (a camera ``inconsistent`` or ``unconstrained``, or a
failure) with all their cameras right, and per rig kind the NEES distribution: the share of cameras
inside the 6-dof 95 % bound (12.59) and the median.

Usage::

    .venv/bin/python benchmarks/sweep.py [--rigs N] [--first-seed S] [--log FILE] [--markdown]
    .venv/bin/python benchmarks/sweep.py --table FILE [--markdown]   # the tables of a log

Each rig's record is appended to ``--log`` (JSON lines) as it finishes, so that a long sweep can be
tabulated while it runs or after it was stopped (``--table``). Progress goes to stderr.

``--stream B``: the same rigs as a still stream of ``B`` batches of one frame each (fresh objects
and noise per batch, the artefacts' fixed patterns the same), fed to the default stream engine
(:class:`gmac_graph.solve.engine.Engine`, as ``gmac calibrate --stream`` does; ``--option`` sets
its ``solve`` options) from the scene's priors; the error, status and NEES are those of the last
version, and each record carries the NEES of every version from the third on (``nees_versions``).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from gmac_graph.geometry import pose_from_matrix
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene
from gmac_graph.priors.features import FeaturesPrior
from gmac_graph.rig import batch_from_scene, rig_batch
from gmac_graph.solve.engine import Engine, EngineOptions
from gmac_graph.solve.status import camera_evidence, pair_evidence
from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream, make_rig

RIGHT_DEG, RIGHT_MM = 0.2, 8.0
WRONG_DEG, WRONG_MM = 0.5, 20.0
CHI2_95_6DOF = 12.592
ARTEFACTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("clean", ()),
    ("speckle", ("speckle",)),
    ("correlated", ("correlated",)),
    ("all", ("all",)),
)
# (name, generator kind, camera counts, extra SyntheticOptions)
KINDS: tuple[tuple[str, str, tuple[int, ...], dict[str, Any]], ...] = (
    ("inward", "inward", (4, 6, 8, 12), {}),
    ("inward60", "inward", (4, 5, 6), {"spacing_deg": 60.0}),
    ("bar", "bar", (4, 6, 8), {}),
    ("outward", "outward", (4, 6, 8), {}),
    ("outward100", "outward", (4, 6, 8), {"fov_deg": 100.0}),
)


def plan(rigs: int, first_seed: int) -> list[dict[str, Any]]:
    """``rigs`` runs cycling over kind x artefact, the camera count cycling per kind."""
    out = []
    k = 0
    while len(out) < rigs:
        for kname, kind, counts, extra in KINDS:
            for aname, arts in ARTEFACTS:
                if len(out) >= rigs:
                    break
                n = counts[(k + len(out)) % len(counts)]
                out.append(
                    {
                        "kind": kname,
                        "gen_kind": kind,
                        "artefacts": aname,
                        "arts": list(arts),
                        "n": n,
                        "seed": first_seed + len(out),
                        "extra": extra,
                    }
                )
        k += 1
    return out


def _tangent_error(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """[rot, trans] of ``T_est^-1 T_gt`` in the estimate's tangent (the marginals' convention)."""
    d = pose_from_matrix(T_est).between(pose_from_matrix(T_gt))
    return np.asarray(gtsam.Pose3.Logmap(d))


def solve_options(pairs: Sequence[str]) -> SolveOptions:
    """``SolveOptions()`` with ``name=value`` overrides (``--option depth_field=true``), each value
    read as the field's own type."""
    base = SolveOptions()
    changes: dict[str, Any] = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or not hasattr(base, name):
            raise SystemExit(f"--option: expected NAME=VALUE with NAME a SolveOptions field, got {pair!r}")
        old = getattr(base, name)
        if isinstance(old, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"--option {name}: expected true or false, got {text!r}")
            changes[name] = text.lower() in ("true", "1")
        else:
            changes[name] = type(old)(text)
    return dataclasses.replace(base, **changes)


def _options(spec: dict[str, Any], n_frames: int) -> SyntheticOptions:
    return SyntheticOptions(
        kind=spec["gen_kind"],
        n_cameras=spec["n"],
        n_frames=n_frames,
        width=320,
        height=240,
        fx=262.5,
        seed=spec["seed"],
        artefacts=tuple(spec["arts"]),
        prior_rot_deg=1.1,
        prior_trans_m=0.05,
        **spec["extra"],
    )


def _nees(T_est: np.ndarray, T_gt: np.ndarray, cov: np.ndarray | None) -> float:
    if cov is None or not np.all(np.isfinite(cov)):
        return float("nan")
    e = _tangent_error(T_est, T_gt)
    return float(e @ np.linalg.solve(cov, e))


def run_rig_stream(
    spec: dict[str, Any], batches: int, options: EngineOptions | None = None
) -> dict[str, Any]:
    """The rig of ``spec`` as a still stream of ``batches`` one-frame batches through the engine
    (``options``: the default engine's)."""
    stream = SyntheticStream(_options(spec, 1))
    scene = stream.scene()
    assert scene.priors is not None
    ids = scene.camera_ids
    K = [c.K for c in scene.cameras]
    ref = ids.index(scene.reference)
    engine = Engine(ids, K, ref, [scene.priors[c] for c in ids], options, FeaturesPrior().estimate)
    cpu: list[float] = []
    nees_versions: list[list[float]] = []
    gt: dict[str, np.ndarray] = {}
    t0 = time.perf_counter()
    try:
        for k in range(batches):
            frame, gt = stream.batch(k)
            batch = rig_batch(
                ids, K, ref, [frame.depths.get(c) for c in ids], [frame.images.get(c) for c in ids]
            )
            c0 = time.process_time()
            engine.add_batch(batch)
            cpu.append(time.process_time() - c0)
            est = engine.estimate
            assert est is not None
            if k >= 2:
                nees_versions.append(
                    [_nees(est.T_ref_cam[c], gt[cid], est.cov[c]) for c, cid in enumerate(ids) if c != ref]
                )
    finally:
        stream.close()
    seconds = time.perf_counter() - t0
    est = engine.estimate
    assert est is not None
    cams = []
    for c, cid in enumerate(ids):
        T_e, T_g = est.T_ref_cam[c], gt[cid]
        st = engine.camera_status.get(cid) or {}
        ev = st.get("evidence") or {}
        s_rot, s_trans = est.sigmas(c)
        cams.append(
            {
                "id": cid,
                "reference": c == ref,
                "rot_deg": float(np.degrees(np.linalg.norm(_tangent_error(T_e, T_g)[:3]))),
                "trans_mm": float(1000.0 * np.linalg.norm(T_e[:3, 3] - T_g[:3, 3])),
                "status": st.get("status", "unknown"),
                "reason": st.get("reason"),
                "nees": float("nan") if c == ref else _nees(T_e, T_g, est.cov[c]),
                "sigma_rot_deg": s_rot,
                "sigma_trans_mm": 1000.0 * s_trans,
                "agreement": ev.get("agreement", float("nan")),
                "ratio": ev.get("ratio", float("nan")),
                "err6": [float(x) for x in _tangent_error(T_e, T_g)],
                "cov": np.asarray(est.cov[c]).tolist(),
            }
        )
    return {
        **spec,
        "stream_batches": batches,
        "seconds": seconds,
        "cpu_seconds": float(sum(cpu)),
        "cpu_per_batch": cpu,
        "cameras": cams,
        "nees_versions": nees_versions,
        "events": list(engine.events),
        "failures": [],
        "exit3": any(c["status"] in ("inconsistent", "unconstrained") for c in cams),
    }


def run_rig(spec: dict[str, Any], options: SolveOptions | None = None) -> dict[str, Any]:
    scene = make_rig(_options(spec, 2))
    assert scene.ground_truth is not None
    ids = scene.camera_ids
    t0, c0 = time.perf_counter(), time.process_time()
    calib = calibrate_scene(scene, options or SolveOptions(), prior="scene")
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    gt_ref = np.linalg.inv(scene.ground_truth[scene.reference])
    T_gt = [gt_ref @ scene.ground_truth[c] for c in ids]
    est_ref = np.linalg.inv(calib.cameras[scene.reference].T_ref_cam)
    T_est = [est_ref @ calib.cameras[c].T_ref_cam for c in ids]
    batch = batch_from_scene(scene)
    ev_est = camera_evidence(
        pair_evidence(batch.K, batch.depths, batch.images, T_est), len(ids), ids, ids.index(scene.reference)
    )
    ev_gt = camera_evidence(
        pair_evidence(batch.K, batch.depths, batch.images, T_gt), len(ids), ids, ids.index(scene.reference)
    )
    status = calib.stats.get("camera_status") or {}
    cams = []
    for c, cid in enumerate(ids):
        e = _tangent_error(T_est[c], T_gt[c])
        cov = calib.cameras[cid].cov
        nees = float("nan")
        if c != ids.index(scene.reference) and cov is not None and np.all(np.isfinite(cov)):
            nees = float(e @ np.linalg.solve(cov, e))
        st = status.get(cid) or {}
        cams.append(
            {
                "id": cid,
                "reference": cid == scene.reference,
                "rot_deg": float(np.degrees(np.linalg.norm(e[:3]))),
                "trans_mm": float(1000.0 * np.linalg.norm(T_est[c][:3, 3] - T_gt[c][:3, 3])),
                "status": st.get("status", "unknown"),
                "reason": st.get("reason"),
                "nees": nees,
                "sigma_rot_deg": calib.cameras[cid].sigma_rot_deg,
                "sigma_trans_mm": 1000.0 * calib.cameras[cid].sigma_trans_m,
                "agreement": ev_est[c]["agreement"],
                "ratio": ev_est[c]["ratio"],
                "agreement_gt": ev_gt[c]["agreement"],
                "ratio_gt": ev_gt[c]["ratio"],
                "inlier_share": ev_est[c]["depth_inlier_share"],
                "evidence": st.get("evidence"),
                "err6": [float(x) for x in e],
                "cov": None if cov is None else np.asarray(cov).tolist(),
                "fx": float(scene.cameras[c].K[0][0]),
                "parts": ((calib.stats.get("uncertainty") or {}).get("parts") or {}).get(cid),
                "pattern_moved": ((calib.stats.get("pattern_check") or {}).get("moved") or {}).get(cid),
                "depth_pattern": (
                    (calib.stats.get("uncertainty") or {}).get("depth_pattern_per_camera") or {}
                ).get(cid),
            }
        )
    failures = calib.stats.get("failures") or []
    exit3 = bool(failures) or any(c["status"] in ("inconsistent", "unconstrained") for c in cams)
    return {
        **spec,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "cameras": cams,
        "failures": failures,
        "exit3": exit3,
    }


def classify(cam: dict[str, Any]) -> str:
    """right / wrong / between by the camera's error."""
    if cam["rot_deg"] <= RIGHT_DEG and cam["trans_mm"] <= RIGHT_MM:
        return "right"
    if cam["rot_deg"] > WRONG_DEG or cam["trans_mm"] > WRONG_MM:
        return "wrong"
    return "between"


def tables(records: Sequence[dict[str, Any]], markdown: bool) -> str:
    rows: dict[tuple[str, str], dict[str, Any]] = defaultdict(lambda: defaultdict(int))
    nees_by_kind: dict[str, list[float]] = defaultdict(list)
    silent: list[str] = []
    for r in records:
        row = rows[(r["kind"], r["artefacts"])]
        row["rigs"] += 1
        row["seconds"] += r["seconds"]
        all_right = True
        for cam in r["cameras"]:
            if cam["reference"]:
                continue
            cls = classify(cam)
            flagged = cam["status"] != "ok"
            row["cameras"] += 1
            row[cls] += 1
            if cls == "right" and flagged:
                row["false_alarm"] += 1
            if cls == "wrong":
                row["caught" if flagged else "silent"] += 1
                if not flagged:
                    silent.append(
                        f"{r['kind']}+{r['artefacts']} n={r['n']} seed {r['seed']} {cam['id']}: "
                        f"{cam['rot_deg']:.2f} deg / {cam['trans_mm']:.1f} mm, agreement "
                        f"{cam['agreement']:.2f} (ratio {cam['ratio']:.2f})"
                    )
            all_right &= cls == "right"
            if np.isfinite(cam["nees"]):
                nees_by_kind[r["kind"]].append(cam["nees"])
        if all_right:
            row["all_right"] += 1
            row["all_right_exit3"] += int(r["exit3"])
    head = [
        "kind",
        "artefacts",
        "rigs",
        "cameras",
        "right",
        "between",
        "wrong",
        "right, flagged",
        "wrong, flagged",
        "wrong, ok (silent)",
        "all-right rigs exiting 3",
        "s / rig",
    ]
    body = []
    tot: dict[str, float] = defaultdict(float)
    for (kind, arts), row in sorted(rows.items()):
        body.append(
            [
                kind,
                arts,
                str(row["rigs"]),
                str(row["cameras"]),
                str(row["right"]),
                str(row["between"]),
                str(row["wrong"]),
                str(row["false_alarm"]),
                str(row["caught"]),
                str(row["silent"]),
                f"{row['all_right_exit3']} / {row['all_right']}",
                f"{row['seconds'] / max(row['rigs'], 1):.1f}",
            ]
        )
        for k in ("rigs", "cameras", "right", "between", "wrong", "false_alarm", "caught", "silent"):
            tot[k] += row[k]
        tot["all_right"] += row["all_right"]
        tot["all_right_exit3"] += row["all_right_exit3"]
        tot["seconds"] += row["seconds"]
    body.append(
        [
            "all",
            "",
            *(
                str(int(tot[k]))
                for k in ("rigs", "cameras", "right", "between", "wrong", "false_alarm", "caught", "silent")
            ),
            f"{int(tot['all_right_exit3'])} / {int(tot['all_right'])}",
            f"{tot['seconds'] / max(tot['rigs'], 1):.1f}",
        ]
    )
    out = [_format(head, body, markdown)]
    fa = tot["false_alarm"] / max(tot["right"], 1)
    out.append(
        f"\nsilent wrong cameras: {int(tot['silent'])} over {int(tot['rigs'])} rigs; false alarms "
        f"{int(tot['false_alarm'])} / {int(tot['right'])} right cameras ({100 * fa:.1f} %)"
    )
    out.extend(f"  silent: {s}" for s in silent)
    nh = ["kind", "cameras", "inside 95 % bound", "NEES p10", "median", "p90"]
    nb = []
    everything: list[float] = []
    for kind, vals in sorted(nees_by_kind.items()):
        v = np.array(vals)
        everything.extend(vals)
        nb.append(_nees_row(kind, v))
    if everything:
        nb.append(_nees_row("all", np.array(everything)))
    out.append("\n" + _format(nh, nb, markdown))
    return "\n".join(out)


def _nees_row(name: str, v: np.ndarray) -> list[str]:
    return [
        name,
        str(len(v)),
        f"{100 * float(np.mean(v <= CHI2_95_6DOF)):.0f} %",
        f"{np.percentile(v, 10):.2f}",
        f"{np.median(v):.2f}",
        f"{np.percentile(v, 90):.1f}",
    ]


def _format(head: Sequence[str], body: Sequence[Sequence[str]], markdown: bool) -> str:
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(lines)
    widths = [max(len(h), *(len(r[k]) for r in body)) for k, h in enumerate(head)]
    fmt = "  ".join(f"{{:>{w}}}" for w in widths)
    return "\n".join([fmt.format(*head)] + [fmt.format(*r) for r in body])


def _read(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", type=int, default=120)
    ap.add_argument("--first-seed", type=int, default=2000)
    ap.add_argument("--skip", type=int, default=0, help="start at this run of the plan (to split a sweep)")
    ap.add_argument("--stop", type=int, default=None, help="stop before this run of the plan")
    ap.add_argument("--log", type=Path, default=None, help="append each rig's record here (JSON lines)")
    ap.add_argument("--table", type=Path, default=None, help="only print the tables of this log")
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a SolveOptions field for every solve (repeatable), e.g. depth_field=true",
    )
    ap.add_argument(
        "--stream", type=int, default=0, metavar="B", help="run each rig as a still stream of B batches"
    )
    ap.add_argument(
        "--covariance-batches",
        type=int,
        default=None,
        help="with --stream: EngineOptions.covariance_batches (default: the engine's)",
    )
    args = ap.parse_args(argv)
    options = solve_options(args.option)
    engine_options = EngineOptions(solve=options)
    if args.covariance_batches is not None:
        engine_options = EngineOptions(solve=options, covariance_batches=args.covariance_batches)
    if args.table is not None:
        print(tables(_read(args.table), args.markdown))
        return 0
    records = []
    print(
        f"# sweep {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC on {platform.machine()}, "
        f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}, options {args.option or 'default'}",
        file=sys.stderr,
    )
    for k, spec in enumerate(plan(args.rigs, args.first_seed)):
        if k < args.skip or (args.stop is not None and k >= args.stop):
            continue
        rec = run_rig_stream(spec, args.stream, engine_options) if args.stream > 0 else run_rig(spec, options)
        records.append(rec)
        if args.log is not None:
            with args.log.open("a") as fh:
                fh.write(json.dumps(rec) + "\n")
        worst = max(
            (c for c in rec["cameras"] if not c["reference"]),
            key=lambda c: c["rot_deg"] / 0.5 + c["trans_mm"] / 20,
        )
        print(
            f"[{k + 1}] {spec['kind']}+{spec['artefacts']} n={spec['n']} seed {spec['seed']}: "
            f"{rec['seconds']:.1f} s, worst {worst['id']} {worst['rot_deg']:.2f} deg / "
            f"{worst['trans_mm']:.1f} mm {worst['status']}, exit {3 if rec['exit3'] else 0}",
            file=sys.stderr,
            flush=True,
        )
    print(tables(records, args.markdown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
