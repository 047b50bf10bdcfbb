"""What every picture shares: a matplotlib Figure on the Agg canvas (no pyplot: no global state,
no display, safe in the service's threads), the camera and status colours, PNG output."""

from __future__ import annotations

import io
from pathlib import Path

from matplotlib import colormaps
from matplotlib.figure import Figure

STATUS_COLORS = {"ok": "tab:green", "weak": "tab:orange", "unconstrained": "tab:red"}


def figure(width_in: float, height_in: float) -> Figure:
    return Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")


def camera_color(n: int) -> tuple[float, ...]:
    """The n-th camera's colour (tab10, cycling)."""
    return tuple(colormaps["tab10"](n % 10))


def save(fig: Figure, path: Path | io.BytesIO) -> None:
    """PNG at 100 dpi on white (a path or a buffer)."""
    fig.savefig(path, format="png", dpi=100, facecolor="white")
