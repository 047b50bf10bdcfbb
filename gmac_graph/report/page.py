"""The report page: ``index.html`` linking its PNGs relatively (the folder can be moved or served
as it is) and ``summary.json``, the numbers behind the plots."""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from gmac_graph.io.scene import Calibration, Scene, SceneError, calibration_from_json, json_safe
from gmac_graph.measure.lens import lens_name
from gmac_graph.measure.metrics import pose_errors
from gmac_graph.report import depth, rig
from gmac_graph.report import history as history_plots
from gmac_graph.report.plotting import save
from gmac_graph.report.status import camera_status, draw_status

CAPTIONS = {
    "rig_3d.png": "The rig in 3-D: a frustum per camera (thick edge: the image's top).",
    "rig_top.png": "The rig in its plane of largest spread with 2-sigma position ellipses.",
    "status.png": "Per camera, the 1-sigma along its least constrained direction.",
    "residuals.png": "Depth disagreement of every camera pair (camera i's depth in camera j, up to 100 mm).",
    "reprojection.png": "One pair's depth points re-projected, coloured by disagreement (most overlap).",
    "pairs.png": "Depth and image agreement of each camera pair under the calibration (measure.metrics).",
    "convergence.png": "The estimate over the calibration versions.",
    "timeline.png": "The calibration versions and events over the batches.",
}
PAGE = """<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>GMAC report</title><style>
body {{ font-family: sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }} th {{ background: #f2f2f2; }}
th, td {{ border: 1px solid #ccc; padding: 3px 8px; }} img {{ max-width: 100%; }}
</style></head><body><h1>GMAC calibration report</h1>
<ul><li>Reference camera: <b>{reference}</b></li><li>Cameras: {cameras}</li>
<li>Prior source: {prior}</li><li>Batches: {batches}</li></ul>
<h2>Cameras</h2><p>T_ref_cam translations and 1-sigma uncertainties{vs_gt}.</p>{camera_table}
<h2>Plots</h2>{figures}<h2>Events</h2>{events}<h2>Statistics</h2>{stats}<h2>Notes</h2><ul>{notes}</ul>
</body></html>
"""
FIGURE = '<figure><img src="{name}" alt="{name}"><figcaption>{caption}</figcaption></figure>'
NOTES = {
    "status": "The calibration's stats have no camera_status: no per-camera status or weakest direction.",
    "scene": "No scene given: no depth residuals, re-projection or pair agreement.",
    "overlap": "The scene's cameras share no depth overlap under the calibration: no residual plots.",
    "versions": "The history holds no versions: no convergence plot.",
}


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else html.escape(str(v))


def _table(header: list[str], rows: list[list[str]]) -> str:
    cells = "".join("<tr><td>" + "</td><td>".join(r) + "</td></tr>" for r in rows)
    return "<table><tr><th>" + "</th><th>".join(header) + f"</th></tr>{cells}</table>"


def _cameras(
    calib: Calibration, poses: dict[str, Any], gt: dict[str, Any] | None, scene: Scene | None = None
) -> str:
    """A row per camera: position, sigmas, errors against a ground truth, status, its lens (with a
    scene) and its depth gain and offset (where estimated)."""
    errs = pose_errors({c: T for c, T in gt.items() if c in poses}, poses, calib.reference) if gt else None
    status = camera_status(calib)
    header = ["camera", "x (mm)", "y (mm)", "z (mm)", "sigma_rot (deg)", "sigma_trans (mm)"]
    header += ["rot error (deg)", "trans error (mm)"] * bool(errs)
    header += ["status", "weakest (axis in the rig)", "1-sigma there", "points", "pairs"] * bool(status)
    lenses = (
        {c.id: lens_name(None if c.dist is None else c.dist.tolist(), c.dist_model) for c in scene.cameras}
        if scene
        else {}
    )
    gains = any(est.depth_gain is not None for est in calib.cameras.values())
    header += ["lens"] * bool(lenses) + ["depth gain", "depth offset (mm)"] * gains
    rows = []
    for cid, T in poses.items():
        est, st = calib.cameras[cid], (status or {}).get(cid, {})
        row = [
            html.escape(cid) + " (reference)" * (cid == calib.reference),
            *(f"{v:.1f}" for v in T[:3, 3] * 1e3),
        ]
        row += [_fmt(est.sigma_rot_deg, 4), _fmt(est.sigma_trans_m * 1000)]
        row += [_fmt(errs.rot_deg.get(cid)), _fmt(errs.trans_mm.get(cid), 2)] if errs else []
        if status:
            axis = ", ".join(f"{x:+.2f}" for x in st.get("axis") or [])
            unit = {"rotation": " deg", "translation": " mm"}.get(st.get("kind") or "", "")
            why = f" ({html.escape(st['reason'])})" if st.get("reason") else ""
            row += [
                _fmt(st.get("status")) + why,
                f"{_fmt(st.get('kind'))} [{axis}]",
                _fmt(st.get("sigma")) + unit,
            ]
            row += [_fmt(st.get("points")), html.escape(", ".join(st.get("pairs", [])))]
        if lenses:
            row.append(html.escape(lenses.get(cid, "-")))
        if gains:
            g, sg, o, so = est.depth_gain, est.sigma_depth_gain, est.depth_offset_m, est.sigma_depth_offset_m
            row.append(
                "-"
                if g is None
                else f"{g:.4f}" + (f" +- {sg:.4f}" if sg is not None and math.isfinite(sg) else " (held)")
            )
            row.append(
                "-"
                if o is None
                else f"{1000 * o:.1f}"
                + (f" +- {1000 * so:.1f}" if so is not None and math.isfinite(so) else "")
            )
        rows.append(row)
    return _table(header, rows)


def write_report(
    calibration: Calibration | dict[str, Any],
    out_dir: Path,
    scene: Scene | None = None,
    history: list[dict[str, Any]] | None = None,
    events: list[dict[str, Any]] | None = None,
) -> Path:
    """Write ``index.html``, its PNGs (see :data:`CAPTIONS`: ``status`` with the stats'
    ``camera_status``, ``residuals``, ``reprojection`` and ``pairs`` with a scene, ``convergence``
    and ``timeline`` with a history of versions) and ``summary.json`` into ``out_dir``; ``events``
    default to the stats' ``events``. Raises :class:`SceneError` for inconsistent input."""
    calib = calibration if isinstance(calibration, Calibration) else calibration_from_json(calibration)
    (out := Path(out_dir)).mkdir(parents=True, exist_ok=True)
    poses = rig.rig_poses(calib)
    ids, notes, figures = list(poses), [], []
    if scene is not None and (missing := ", ".join(c for c in ids if c not in scene.camera_ids)):
        where = "scene" + ("" if scene.root is None else f" {scene.root}")
        have = ", ".join(scene.camera_ids)
        raise SceneError(f"{where}: cameras {have} do not match the calibration's (no camera {missing})")
    hist = history_plots.parse_history(history) if history is not None else None
    evs = history_plots.normalize_events(events if events is not None else calib.stats.get("events"))
    gt = scene.ground_truth if scene is not None else None
    summary: dict[str, Any] = {"reference": calib.reference, "cameras": ids, "images": []}

    def add(name: str, fig: Figure) -> None:
        save(fig, out / name)
        summary["images"].append(name)
        figures.append(FIGURE.format(name=name, caption=CAPTIONS[name]))

    add("rig_3d.png", rig.draw_rig_3d(calib, scene)[0])
    fig, top = rig.draw_rig_top(calib, gt)
    add("rig_top.png", fig)
    summary |= {"ellipses": top["ellipses"], "ellipse_exaggeration": top["exaggeration"]}
    if status := camera_status(calib):
        add("status.png", draw_status(status, ids))
    else:
        notes.append(NOTES["status"])
    summary["camera_status"] = status
    if scene is None:
        notes.append(NOTES["scene"])
    else:
        rd = depth.RigDepth(scene, cameras=ids)
        before, source = depth.before_poses(calib, scene)
        notes.append(f"'before' poses: {source}." if before is not None else source + ".")
        sets = ({"before": before} if before is not None else {}) | {"calibration": poses}
        series = {label: rd.pair_residuals(T) for label, T in sets.items()}
        pooled = {k: depth.pooled(v) for k, v in series.items()}
        summary["before_source"] = source if before is not None else None
        summary["residual_median_mm"] = {k: 1000 * float(np.median(v)) for k, v in pooled.items()}
        summary["residual_points"] = {k: len(v) for k, v in pooled.items()}
        after = series["calibration"]
        if sum(p.compared for p in after) > 0:
            add("residuals.png", depth.draw_residual_histogram(series))
            best = max(after, key=lambda p: p.compared)
            summary["reprojection_pair"] = [best.source, best.target]
            add("reprojection.png", depth.draw_reprojection(rd, best.source, best.target, sets))
            pair_ids, depth_mm, image = rd.pair_matrices(poses)
            add("pairs.png", depth.draw_pair_matrix(pair_ids, depth_mm, image))
            keys = ("source", "target", "compared")
            summary["pairs"] = [
                {k: getattr(p, k) for k in keys} | {"median_mm": 1e3 * p.median_m} for p in after
            ]
            summary["pair_matrix"] = {"cameras": pair_ids, "depth_mm": depth_mm, "image_agreement": image}
        else:
            notes.append(NOTES["overlap"])
    if hist:
        conv = history_plots.convergence_series(hist, calib.reference, gt)
        add("convergence.png", history_plots.draw_convergence(conv, ids))
        add("timeline.png", history_plots.draw_timeline(hist, evs, ids))
        summary["convergence"] = {c: {k: v.tolist() for k, v in s.items()} for c, s in conv.items()}
    elif hist is not None:
        notes.append(NOTES["versions"])
    stats = [[html.escape(k), _fmt(v, 4)] for k, v in calib.stats.items() if type(v) in (int, float, str)]
    page = PAGE.format(
        reference=html.escape(calib.reference),
        cameras=html.escape(", ".join(ids)),
        prior=_fmt(calib.prior_source or "-"),
        batches=_fmt(calib.stats.get("batches")),
        vs_gt=", errors against the scene's ground truth" * bool(gt),
        camera_table=_cameras(calib, poses, gt, scene),
        figures="\n".join(figures),
        events=_table(["event", "camera", "batch"], [[_fmt(e[k]) for k in e] for e in evs]),
        stats=_table(["stat", "value"], stats),
        notes="".join(f"<li>{html.escape(n)}</li>" for n in notes),
    )
    (index := out / "index.html").write_text(page)
    summary["notes"] = notes
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=1) + "\n")
    return index
