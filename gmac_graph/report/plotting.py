"""What every picture shares: a Figure on the Agg canvas (no pyplot: no global state, no display,
safe in the service's threads), the cameras' colours (tab10) and PNG output."""

from __future__ import annotations

import io
from pathlib import Path

from matplotlib import colormaps
from matplotlib.figure import Figure

STATUS_COLORS = {
    "ok": "tab:green",
    "weak": "tab:orange",
    "inconsistent": "tab:purple",
    "unconstrained": "tab:red",
}


def figure(width_in: float, height_in: float) -> Figure:
    return Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")


def camera_color(n: int) -> tuple[float, ...]:
    return tuple(colormaps["tab10"](n % 10))


def save(fig: Figure, path: Path | io.BytesIO) -> None:
    fig.savefig(path, format="png", dpi=100, facecolor="white")
