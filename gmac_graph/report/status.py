"""Per-camera status from the stats' ``camera_status`` ({camera: {"status": "ok" | "weak" |
"unconstrained", "weakest": {"kind": "rotation" | "translation", "axis": [x, y, z] (rig frame),
"sigma": deg or m, "eigenvalue"}, "points", "pairs"}}) and a chart of each weakest direction."""

from __future__ import annotations

import math
from typing import Any

from matplotlib.figure import Figure

from gmac_graph.report.plotting import STATUS_COLORS, figure
from gmac_graph.scene import Calibration


def camera_status(calib: Calibration | dict[str, Any]) -> dict[str, dict[str, Any]] | None:
    """Per camera ``status``, ``kind``, unit ``axis`` and ``sigma`` (deg or mm; None when unknown),
    ``points``, ``pairs``; None when the stats have no ``camera_status`` (fields of the wrong type
    read as unknown)."""
    stats = calib.stats if isinstance(calib, Calibration) else calib.get("stats") or {}
    doc = stats.get("camera_status") if isinstance(stats, dict) else None
    if not isinstance(doc, dict):
        return None
    out = {}
    for cid, st in doc.items():
        st = st if isinstance(st, dict) else {}
        wk = st["weakest"] if isinstance(st.get("weakest"), dict) else {}
        kind = wk.get("kind") if wk.get("kind") in ("rotation", "translation") else None
        axis: Any = wk.get("axis")
        sigma = wk.get("sigma")
        num = isinstance(axis, list) and len(axis) == 3 and all(isinstance(x, int | float) for x in axis)
        norm = math.hypot(*axis) if num else 0.0
        sigma = float(sigma) if isinstance(sigma, int | float) and math.isfinite(sigma) else None
        out[str(cid)] = {
            "status": str(st.get("status", "unknown")),
            "kind": kind,
            "axis": [x / norm for x in axis] if norm > 0 and math.isfinite(norm) else None,
            "sigma": sigma * 1000.0 if sigma is not None and kind == "translation" else sigma,
            "points": st.get("points"),
            "pairs": [str(p) for p in st.get("pairs") or [] if isinstance(p, str)],
        }
    return out


def draw_status(status: dict[str, dict[str, Any]], camera_ids: list[str]) -> Figure:
    """Per camera a bar of the 1-sigma along its weakest direction (rotation in deg and translation
    in mm in their own panels), coloured by and labelled with its status."""
    ids = [c for c in camera_ids if c in status]
    fig = figure(8, 1.2 + 0.45 * len(ids))
    panels = fig.subplots(1, 2, sharey=True)
    for ax, kind, unit in zip(panels, ("rotation", "translation"), ("deg", "mm"), strict=True):
        for n, st in enumerate(status[c] for c in ids):
            if st["kind"] == kind and st["sigma"] is not None:
                ax.barh(n, st["sigma"], color=STATUS_COLORS.get(st["status"], "0.5"))
                ax.annotate(f" {st['status']}", (st["sigma"], n), va="center", fontsize=8)
        ax.set_xlabel(f"1-sigma along the weakest {kind} ({unit})")
        ax.margins(x=0.3)
        ax.grid(True, axis="x", alpha=0.4)
    panels[0].set_yticks(range(len(ids)), ids)
    panels[0].set_ylim(len(ids) - 0.5, -0.5)
    fig.suptitle("per-camera status: the least constrained direction", fontsize=10)
    return fig
