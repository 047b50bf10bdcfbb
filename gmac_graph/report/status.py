"""Per-camera status from the stats' ``camera_status`` ({camera: {"status": "ok" | "weak" |
"inconsistent" | "unconstrained" | "reference", "reason", "help", "weakest": {"kind": "rotation" |
"translation", "axis": [x, y, z] in the rig frame, "sigma": deg or m}, "points", "pairs"}}) and
a chart of each camera's weakest direction."""

from __future__ import annotations

import math
from typing import Any

from matplotlib.figure import Figure

from gmac_graph.io.scene import Calibration
from gmac_graph.report.plotting import STATUS_COLORS, figure


def _num(x: Any) -> float | None:
    ok = isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
    return float(x) if ok else None


def camera_status(calib: Calibration | dict[str, Any]) -> dict[str, dict[str, Any]] | None:
    """Per camera ``status`` (and its ``reason``), the weakest direction's ``kind``, unit ``axis`` and
    ``sigma`` (deg or mm), the 1-sigma about the weakest ``rotation`` axis (deg) and along the
    weakest ``translation`` (mm) where given, ``points`` and ``pairs``; None where unknown or of
    the wrong type, and None for all without ``stats.camera_status``."""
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
        sigma = _num(wk.get("sigma"))
        ok = isinstance(axis, list) and len(axis) == 3 and None not in map(_num, axis)
        norm = math.hypot(*axis) if ok else 0.0
        out[str(cid)] = {
            "status": str(st.get("status", "unknown")),
            "reason": st["reason"] if isinstance(st.get("reason"), str) else None,
            "help": st["help"] if isinstance(st.get("help"), str) else None,
            "kind": kind,
            "axis": [x / norm for x in axis] if norm > 0 else None,
            "sigma": sigma * 1000.0 if sigma is not None and kind == "translation" else sigma,
            "points": st.get("points"),
            "pairs": [p for p in st.get("pairs") or [] if isinstance(p, str)],
        }
        # the solve also gives both the weakest rotation and translation: each panel gets a bar
        rot: dict[str, Any] = st["rotation"] if isinstance(st.get("rotation"), dict) else {}
        tra: dict[str, Any] = st["translation"] if isinstance(st.get("translation"), dict) else {}
        sig_t = _num(tra.get("sigma_m"))
        out[str(cid)]["rotation"] = _num(rot.get("sigma_deg"))
        out[str(cid)]["translation"] = None if sig_t is None else sig_t * 1000.0
    return out


def draw_status(status: dict[str, dict[str, Any]], camera_ids: list[str]) -> Figure:
    """Per camera the 1-sigma along its least constrained rotation axis and translation direction
    (a panel each; the weaker of the two outlined), coloured by and labelled with its status."""
    ids = [c for c in camera_ids if c in status]
    panels = (fig := figure(8, 1.2 + 0.45 * len(ids))).subplots(1, 2, sharey=True)
    for ax, kind, unit in zip(panels, ("rotation", "translation"), ("deg", "mm"), strict=True):
        for n, st in enumerate(status[c] for c in ids):
            sigma, weakest = st[kind] if st[kind] is not None else st["sigma"], st["kind"] == kind
            if sigma is not None and (weakest or st[kind] is not None):
                ax.barh(n, sigma, color=STATUS_COLORS.get(st["status"], "0.5"), ec="k", lw=2 * weakest)
                ax.annotate(f" {st['status']}" + ", weakest" * weakest, (sigma, n), va="center", fontsize=8)
        ax.set(xlabel=f"1-sigma, least constrained {kind} ({unit})", ylim=(len(ids) - 0.5, -0.5))
        ax.margins(x=0.3)
        ax.grid(True, axis="x", alpha=0.4)
    panels[0].set_yticks(range(len(ids)), ids)
    fig.suptitle("per-camera status: the least constrained direction", fontsize=10)
    return fig
