"""The calibration over its versions: each camera's 1-sigma translation and, given a ground truth,
its errors (convergence); for a stream, the versions over the batches with the events."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from gmac_graph.geometry import check_pose_matrix
from gmac_graph.io.scene import SceneError
from gmac_graph.measure.metrics import pose_errors
from gmac_graph.report.plotting import camera_color, figure

FloatArray = NDArray[np.float64]


def _check(ok: bool, where: str, expected: str) -> None:
    if not ok:
        raise SceneError(f"{where}: expected {expected}")


def _number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def parse_history(doc: Any, where: str = "history") -> list[dict[str, Any]]:
    """Calibration versions (a list, or the service's ``{"versions": [...]}``) with 4x4 float poses
    and float sigmas (null: NaN), sorted by version; :class:`SceneError` names the entry at fault."""
    versions = doc["versions"] if isinstance(doc, dict) and "versions" in doc else doc
    got = type(versions).__name__
    _check(isinstance(versions, list), where, f"a JSON list of calibration versions, got {got}")
    out = []
    for n, v in enumerate(versions):
        _check(isinstance(v, dict), w := f"{where}: versions[{n}]", "an object with version and cameras")
        ver = v.get("version")
        _check(_number(ver) and isinstance(ver, int), f"{w}.version", f"an integer, got {ver!r:.60}")
        _check(isinstance(v.get("cameras"), dict), f"{w}.cameras", "an object mapping camera ids to poses")
        cams: dict[str, dict[str, Any]] = {}
        for cid, c in v["cameras"].items():
            _check(isinstance(c, dict) and "T_ref_cam" in c, wc := f"{w}.cameras.{cid}", "T_ref_cam, sigmas")
            try:
                cams[cid] = {"T_ref_cam": check_pose_matrix(c["T_ref_cam"], f"{wc}.T_ref_cam")}
            except ValueError as exc:
                raise SceneError(str(exc)) from exc
            for key in ("sigma_rot_deg", "sigma_trans_m"):
                _check(c.get(key) is None or _number(c[key]), f"{wc}.{key}", "a number or null")
                cams[cid][key] = np.nan if c.get(key) is None else float(c[key])
        out.append({"version": ver, "batch_index": v.get("batch_index"), "cameras": cams})
    return sorted(out, key=lambda e: int(e["version"]))


def convergence_series(
    history: list[dict[str, Any]], reference: str, ground_truth: dict[str, FloatArray] | None = None
) -> dict[str, dict[str, FloatArray]]:
    """Per non-reference camera over the versions (NaN where a version lacks it): ``version``,
    ``sigma_trans_mm`` and, given a ground truth, ``trans_err_mm`` and ``rot_err_deg``."""
    ids = list(dict.fromkeys(c for e in history for c in e["cameras"] if c != reference))
    gt = ground_truth if ground_truth is not None and reference in ground_truth else {}
    out: dict[str, dict[str, FloatArray]] = {}
    for cid in ids:
        sig, terr, rerr = (np.full(len(history), np.nan) for _ in range(3))
        for n, cams in enumerate(e["cameras"] for e in history):
            sig[n] = cams[cid]["sigma_trans_m"] * 1000.0 if cid in cams else np.nan
            if cid in gt and cid in cams and reference in cams:
                est = {c: v["T_ref_cam"] for c, v in cams.items()}
                errs = pose_errors({reference: gt[reference], cid: gt[cid]}, est, reference)
                terr[n], rerr[n] = errs.trans_mm[cid], errs.rot_deg[cid]
        out[cid] = {"version": np.array([float(e["version"]) for e in history]), "sigma_trans_mm": sig}
        out[cid] |= {"trans_err_mm": terr, "rot_err_deg": rerr} if ground_truth is not None else {}
    return out


def draw_convergence(series: dict[str, dict[str, FloatArray]], camera_ids: list[str]) -> Figure:
    """A panel per quantity against the calibration version, a line per camera."""
    panels = {"sigma_trans_mm": "1-sigma translation (mm)"}
    if any("trans_err_mm" in s for s in series.values()):
        panels |= {"trans_err_mm": "translation error (mm)", "rot_err_deg": "rotation error (deg)"}
    fig = figure(8, 2.6 * len(panels) + 0.4)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (key, label) in zip(axes, panels.items(), strict=True):
        for cid, s in series.items():
            n = camera_ids.index(cid) if cid in camera_ids else len(camera_ids)
            ax.plot(s["version"], s[key], "o-", color=camera_color(n), label=cid, ms=4)
        ax.set(ylabel=label, ylim=(0, None))
        ax.grid(True, alpha=0.4)
    axes[0].legend(fontsize=8, ncols=max(1, min(len(series), 6)))
    axes[0].set_title(
        "the estimate over calibration versions" + " (errors: against the ground truth)" * (len(panels) > 1)
    )
    axes[-1].set_xlabel("calibration version")
    axes[-1].xaxis.get_major_locator().set_params(integer=True)
    return fig


def normalize_events(events: Any) -> list[dict[str, Any]]:
    """``{"type", "camera", "batch"}`` per event (the engine's ``batch`` or a ``batch_index``)."""
    evs = [
        e if isinstance(e, dict) else {"type": str(e)} for e in (events if isinstance(events, list) else [])
    ]
    return [
        {"type": str(e.get("type")), "camera": e.get("camera"), "batch": e.get("batch", e.get("batch_index"))}
        for e in evs
    ]


def draw_timeline(history: list[dict[str, Any]], events: list[dict[str, Any]], ids: list[str]) -> Figure:
    """A lane of versions (a mark at the batch that made each), a lane per camera with its events."""
    lanes = ["versions", *ids]
    ax: Any = (fig := figure(8, 1.0 + 0.35 * len(lanes))).add_subplot()
    for e in history:
        x = e["batch_index"] if isinstance(e["batch_index"], int) else e["version"] - 1
        ax.plot(x, 0, "|", ms=14, mew=2, color="tab:blue")
        ax.annotate(str(e["version"]), (x, 0), xytext=(0, 8), textcoords="offset points", ha="center")
    for ev in (e for e in events if isinstance(e["batch"], int)):
        row = lanes.index(ev["camera"]) if ev["camera"] in lanes else 0
        ax.plot(ev["batch"], row, "X", ms=10, color="tab:red")
        ax.annotate(ev["type"], (ev["batch"], row), xytext=(6, -3), textcoords="offset points")
    ax.set_yticks(range(len(lanes)), lanes)
    ax.set(ylim=(len(lanes) - 0.5, -0.8), xlabel="batch index")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(True, axis="x", alpha=0.4)
    ax.set_title(f"calibration timeline: {len(history)} versions, {len(events)} events")
    return fig
