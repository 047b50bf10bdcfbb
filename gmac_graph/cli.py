"""The library's ``gmac`` commands: ``calibrate``, ``evaluate``, ``synth``, ``report`` and ``export``
(``serve`` and ``demo`` need the service and are added by :mod:`service.cli`).

Bad input exits with status 2 and one line on stderr naming the file or field at fault.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gmac_graph.io.scene import SceneError, json_safe, load_scene, read_calibration, write_scene
from gmac_graph.options import NoiseOptions, SolveOptions
from gmac_graph.pipeline import PRIOR_SOURCES, calibrate_scene, calibrate_stream
from gmac_graph.pipeline_motion import RIG_MOTIONS, calibrate_moving_scene, calibrate_moving_stream, rig_moves
from gmac_graph.priors import PriorError
from gmac_graph.rig import batch_from_scene
from gmac_graph.solve.records import EngineError


class UsageError(Exception):
    """Bad input detected by the command itself."""


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)


def _options(args: argparse.Namespace) -> SolveOptions:
    noise = NoiseOptions()
    if args.lambda_ is not None:
        if not (args.lambda_ >= 0 and math.isfinite(args.lambda_)):
            raise UsageError(f"--lambda: expected a non-negative number, got {args.lambda_}")
        noise = dataclasses.replace(noise, lambda_cycle=args.lambda_)
    if args.points is not None and args.points < 10:
        raise UsageError(f"--points: expected at least 10 points per frame, got {args.points}")
    opt = SolveOptions(
        noise=noise,
        use_reprojection=not args.no_rc,
        use_cycle=not args.no_mc,
        use_keypoints=not args.no_kp,
        use_photo=not args.no_photo,
        depth_gain=not args.no_depth_gain,
        depth_field=args.depth_field,
        schedule=args.schedule,
        seed=args.seed,
    )
    if args.points is not None:
        opt = dataclasses.replace(
            opt, association=dataclasses.replace(opt.association, points_per_pair=args.points)
        )
    if not (opt.use_reprojection or opt.use_cycle or opt.use_keypoints):
        raise UsageError("--no-rc --no-mc --no-kp: at least one kind of factor must remain")
    return opt


def cmd_calibrate(args: argparse.Namespace) -> int:
    scene = load_scene(args.scene_dir)
    if args.out and not Path(args.out).absolute().parent.is_dir():
        raise UsageError(f"--out: {args.out}: expected a file in an existing folder")
    checkpoint = Path(args.backbone_checkpoint) if args.backbone_checkpoint else None
    if checkpoint is not None and args.prior not in ("vggt", "mapanything"):
        raise UsageError("--backbone-checkpoint: only with --prior vggt or --prior mapanything")
    if args.records and not args.stream:
        raise UsageError("--records: only with --stream")
    moving = rig_moves(scene, args.motion)
    if args.jackknife and (args.stream or moving):
        raise UsageError("--jackknife: only for the batch solve of a still rig (not --stream, not moving)")
    if args.records and moving:
        raise UsageError("--records: not for a moving rig (its stream keeps no batch records)")
    if args.stream and moving:
        calib = calibrate_moving_stream(scene, _options(args), args.prior, checkpoint, args.device)
    elif args.stream:
        from gmac_graph.solve.engine import EngineOptions  # the engine is loaded for --stream only

        records = Path(args.records) if args.records else None
        if records is not None and records.exists() and not records.is_dir():
            raise UsageError(f"--records: {records}: expected a folder")
        calib = calibrate_stream(
            scene, EngineOptions(solve=_options(args)), args.prior, records, checkpoint, args.device
        )
    elif moving:
        calib = calibrate_moving_scene(scene, _options(args), args.prior, checkpoint, args.device)
    else:
        calib = calibrate_scene(scene, _options(args), args.prior, checkpoint, args.device, args.jackknife)
    text = json.dumps(json_safe(calib.to_json()), indent=1, default=_json_default)
    if args.out:
        try:
            Path(args.out).write_text(text + "\n")
        except OSError as exc:
            raise UsageError(f"--out: could not write {args.out} ({exc.strerror or exc})") from exc
    else:
        sys.stdout.write(text + "\n")
    code = _report_status(calib.stats)
    return _report_unplaced(calib.stats) or code


def _report_unplaced(stats: dict[str, Any]) -> int:
    """One line per camera the prior could not place, with the prior's reason; 3 when there is
    one (the calibration is still written), else 0."""
    prior = stats.get("prior") or {}
    reasons = prior.get("unplaced_reasons") or {}
    for cid in prior.get("unplaced") or []:
        why = reasons.get(cid, "no verified path to the reference camera")
        sys.stderr.write(f"gmac: camera {cid}: not placed by the {prior.get('source')} prior: {why}\n")
    return 3 if prior.get("unplaced") else 0


def _report_status(stats: dict[str, Any]) -> int:
    """One line per camera that is not ``ok`` (its status, the reason and what would help) and per
    failed stage; 3 when a camera is ``inconsistent`` or ``unconstrained`` or a stage failed (the
    calibration is still written), else 0. A reference camera that shares data with nobody is
    named first."""
    incomplete = False
    for cid, st in (stats.get("camera_status") or {}).items():
        status, reason, help_ = st.get("status"), st.get("reason"), st.get("help")
        tail = f"; would help: {help_}" if help_ else ""
        if status == "reference" and reason:
            sys.stderr.write(f"gmac: camera {cid}: reference: {reason}{tail}\n")
        elif status in ("unconstrained", "inconsistent"):
            incomplete = True
            sys.stderr.write(f"gmac: camera {cid}: {status}: {reason or 'no data links it'}{tail}\n")
        elif status == "weak":
            # the reason says why (the data's own 1-sigma, the published one, or images misregistered
            # rig-wide); the direction is the one the reason's sigma belongs to
            w = st.get("weakest", {})
            axis = ", ".join(f"{a:+.2f}" for a in w.get("axis", []))
            where = f"; weakest: {w.get('kind')} about/along [{axis}]" if axis else ""
            sys.stderr.write(f"gmac: camera {cid}: weak: {reason or 'poorly constrained'}{where}{tail}\n")
    for failure in stats.get("failures") or []:
        incomplete = True
        sys.stderr.write(f"gmac: the solve failed: {failure}\n")
    return 3 if incomplete else 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    scene = load_scene(args.scene_dir, load_images=False)
    if not scene.ground_truth:
        raise SceneError(f"{args.scene_dir}: ground_truth: the scene has none to evaluate against")
    calib = read_calibration(args.calibration)
    unknown = sorted(set(calib.cameras) - set(scene.camera_ids))
    if unknown:
        raise SceneError(f"{args.calibration}: cameras: unknown camera id(s) {', '.join(unknown)}")
    if scene.reference not in calib.cameras:
        raise SceneError(f"{args.calibration}: cameras: no entry for the reference {scene.reference!r}")
    from gmac_graph.measure.metrics import depth_disagreement, pose_errors  # for evaluate alone

    est = calib.poses()
    errs = pose_errors(scene.ground_truth, est, scene.reference)
    batch = batch_from_scene(scene, SolveOptions())
    ids = scene.camera_ids
    gt_list = [scene.ground_truth[c] for c in ids]
    est_list = [est.get(c, scene.ground_truth[c]) for c in ids]
    dd_gt = depth_disagreement(batch.K, batch.depths, gt_list)
    dd_est = depth_disagreement(batch.K, batch.depths, est_list)
    report = {
        "cameras": {c: {"rot_deg": errs.rot_deg[c], "trans_mm": errs.trans_mm[c]} for c in errs.rot_deg},
        "mean_rot_deg": errs.mean_rot_deg,
        "mean_trans_mm": errs.mean_trans_mm,
        "depth_disagreement_mm": {"ground_truth": dd_gt * 1000, "calibration": dd_est * 1000},
    }
    if args.json:
        print(json.dumps(json_safe(report), indent=1))
        return 0
    print(f"{'camera':<12}{'rot (deg)':>12}{'trans (mm)':>12}")
    for c in errs.rot_deg:
        print(f"{c:<12}{errs.rot_deg[c]:>12.3f}{errs.trans_mm[c]:>12.2f}")
    print(f"{'mean':<12}{errs.mean_rot_deg:>12.3f}{errs.mean_trans_mm:>12.2f}")
    print(
        f"median depth disagreement: {dd_gt * 1000:.2f} mm under the ground truth, "
        f"{dd_est * 1000:.2f} mm under the calibration"
    )
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

    opts = SyntheticOptions(
        kind=args.kind,
        n_cameras=args.cameras,
        n_frames=args.frames,
        seed=args.seed,
        prior_rot_deg=args.prior_rot_deg,
        prior_trans_m=args.prior_trans_mm / 1000.0,
    )
    path = write_scene(make_rig(opts), args.out_dir)
    print(path)
    return 0


def _read_history(path: str | None) -> list[dict[str, Any]] | None:
    """``--history FILE``: calibration versions (the service's history JSON), validated."""
    from gmac_graph.report import parse_history

    if path is None:
        return None
    hist_path = Path(path)
    if not hist_path.is_file():
        raise UsageError(f"--history: {hist_path}: file not found (expected a JSON list of versions)")
    try:
        doc = json.loads(hist_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"--history: {hist_path}: not valid JSON ({exc})") from exc
    return parse_history(doc, str(hist_path))


def cmd_report(args: argparse.Namespace) -> int:
    """``gmac report``: an HTML page with plots of a calibration (see :mod:`gmac_graph.report`)."""
    from gmac_graph.report import write_report

    calib = read_calibration(args.calibration)
    history = _read_history(args.history)
    scene = load_scene(args.scene) if args.scene is not None else None  # images: the image agreement
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out}: expected a folder, found a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
        index = write_report(calib, out, scene, history)
    except OSError as exc:
        raise UsageError(f"--out: {out}: cannot write the report ({exc.strerror or exc})") from exc
    print(index)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """``gmac export``: a calibration in another tool's format (see :mod:`gmac_graph.io.export`)."""
    from gmac_graph.io.export import EXPORT_FORMATS, FILE_FORMATS, ExportError, export_calibration, to_rerun

    known = EXPORT_FORMATS + FILE_FORMATS
    if args.format not in known:
        raise UsageError(f"--format: unknown format {args.format!r} (expected one of {', '.join(known)})")
    if args.format in FILE_FORMATS and not args.out:
        raise UsageError(f"--out: format {args.format} writes a binary file: name it with --out FILE.rrd")
    if args.history is not None and args.format != "rerun":
        raise UsageError("--history: only with --format rerun")
    calib = read_calibration(args.calibration)
    scene = load_scene(args.scene, load_images=args.format == "rerun") if args.scene is not None else None
    if args.out and not Path(args.out).absolute().parent.is_dir():
        raise UsageError(f"--out: {args.out}: expected a file in an existing folder")
    try:
        if args.format == "rerun":
            to_rerun(calib, Path(args.out), scene, _read_history(args.history))
            print(args.out)
            return 0
        text = export_calibration(calib, args.format, scene)
    except ExportError as exc:
        raise UsageError(str(exc)) from exc
    if args.out:
        try:
            Path(args.out).write_text(text)
        except OSError as exc:
            raise UsageError(f"--out: could not write {args.out} ({exc.strerror or exc})") from exc
    else:
        sys.stdout.write(text)
    return 0


def build_parser(extend: Callable[[Any], None] | None = None) -> argparse.ArgumentParser:
    """The ``gmac`` parser; ``extend(subparsers)`` adds commands from outside the library (the
    service adds ``serve``)."""
    p = argparse.ArgumentParser(
        prog="gmac", description="Target-free extrinsic calibration of multi-camera rigs."
    )
    sub = p.add_subparsers(dest="command", required=True)
    if extend is not None:
        extend(sub)

    c = sub.add_parser(
        "calibrate", help="batch-solve a gmac-scene/1 folder into a gmac-calibration/1 document"
    )
    c.add_argument("scene_dir")
    c.add_argument(
        "--prior",
        choices=PRIOR_SOURCES,
        default="features",
        help="where the initial poses come from: features (default; no weights), scene (the scene's "
        "'priors'), vggt or mapanything (a network from --backbone-checkpoint)",
    )
    c.add_argument("--backbone-checkpoint", default=None, help="local checkpoint of the network prior")
    c.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where the network prior runs")
    c.add_argument("--no-rc", action="store_true", help="drop the reprojection-depth factors")
    c.add_argument("--no-mc", action="store_true", help="drop the multi-view cycle factors")
    c.add_argument("--no-kp", action="store_true", help="drop the keypoint factors")
    c.add_argument("--no-photo", action="store_true", help="drop the photometric factors")
    c.add_argument(
        "--no-depth-gain",
        action="store_true",
        help="hold every camera's depth gain at 1 and offset at 0 (default: estimated, the reference's held)",
    )
    c.add_argument(
        "--depth-field",
        action="store_true",
        help="also estimate each camera's smooth relative depth-scale field (a 5x7 grid beside the gain; "
        "--no-depth-gain turns it off too)",
    )
    c.add_argument(
        "--jackknife",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="solve again without each non-reference camera in turn and raise every covariance to at "
        "least that jackknife's spread (reported beside each sigma; one solve per camera more); "
        "default: only where the images show the whole rig misregistered (a rig of up to "
        f"{SolveOptions.jackknife_max_cameras} cameras)",
    )
    c.add_argument(
        "--lambda", dest="lambda_", type=float, default=None, help="weight of the cycle term (eq. 12)"
    )
    c.add_argument("--points", type=int, default=None, help="depth points per camera pair and frame")
    c.add_argument("--schedule", choices=("auto", "fine", "coarse"), default="auto")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--stream",
        action="store_true",
        help="feed the frames one batch at a time through the incremental engine (iSAM2); a moving "
        "rig one step at a time through its stream (a window of rig poses, older ones marginalised)",
    )
    c.add_argument(
        "--records", default=None, help="with --stream: write each batch's measurements into this folder"
    )
    c.add_argument(
        "--motion",
        choices=RIG_MOTIONS,
        default="auto",
        help="whether the rig moved between frames: auto (default: the scene's rig_motion, still when "
        "absent), still, or moving (one step of the rig per frame; calibrated from its motion)",
    )
    c.add_argument("--out", default=None, help="write the calibration here (default: stdout)")
    c.set_defaults(func=cmd_calibrate)

    e = sub.add_parser("evaluate", help="errors of a calibration against the scene's ground truth")
    e.add_argument("scene_dir")
    e.add_argument("calibration")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("synth", help="write a synthetic RGB-D rig as a gmac-scene/1 folder")
    s.add_argument("out_dir")
    s.add_argument("--kind", choices=("inward", "bar", "outward"), default="inward")
    s.add_argument("--cameras", type=int, default=6)
    s.add_argument("--frames", type=int, default=2)
    s.add_argument("--prior-rot-deg", type=float, default=1.1)
    s.add_argument("--prior-trans-mm", type=float, default=50.0)
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_synth)

    r = sub.add_parser("report", help="write an HTML report with plots of a gmac-calibration/1 document")
    r.add_argument("calibration")
    r.add_argument("--scene", default=None, help="the rig's gmac-scene/1 folder: depth residual plots")
    r.add_argument(
        "--history", default=None, help="calibration versions (JSON, as the service's history): convergence"
    )
    r.add_argument("--out", required=True, help="folder for index.html and its PNGs")
    r.set_defaults(func=cmd_report)

    x = sub.add_parser("export", help="write a calibration in another tool's format")
    x.add_argument("calibration")
    x.add_argument(
        "--format",
        required=True,
        metavar="{json,opencv-yaml,kalibr,colmap-rig,rerun}",
        help="the output format (rerun: a .rrd recording, needs the rerun extra and --out)",
    )
    x.add_argument(
        "--scene", default=None, help="the rig's gmac-scene/1 folder: intrinsics (rerun: also point clouds)"
    )
    x.add_argument("--history", default=None, help="rerun only: calibration versions on a timeline")
    x.add_argument("--out", default=None, help="write here (default: stdout)")
    x.set_defaults(func=cmd_export)
    return p


def main(argv: list[str] | None = None, extend: Callable[[Any], None] | None = None) -> int:
    args = build_parser(extend).parse_args(argv)
    try:
        code: int = args.func(args)
        return code
    except (SceneError, UsageError, PriorError, EngineError) as exc:
        print(f"gmac {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
