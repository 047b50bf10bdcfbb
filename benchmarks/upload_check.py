"""What checking an upload costs in the API process (issue 23): every image decoded before 202
against the structure-only check it replaced (PNG chunk CRCs and IHDR, JPEG markers).

A batch as in ``benchmarks/service.py``: 6 cameras at 640x480, a textured colour PNG each, with
depth as 16-bit PNG or float32 ``.npy``. Prints, per depth format, the CPU and wall time per batch
of ``service.payload.check_files`` (what the upload route runs) and of the structure-only checks.

    python benchmarks/upload_check.py [--batches 20]
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for service
from service.payload import NPY_MAGIC, CameraSpec, cameras_of, check_files, decode_depth, png_header

W, H, N_CAMS = 640, 480, 6
K = [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]


def batch(depth_format: str, seed: int = 0) -> dict[str, bytes]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    files = {}
    for k in range(N_CAMS):
        shade = 128 + 60 * np.sin(xx / 17 + k) * np.cos(yy / 23)
        img = (shade[..., None] + rng.normal(0, 8, (H, W, 3))).clip(0, 255).astype(np.uint8)
        files[f"image.c{k}"] = cv2.imencode(".png", img)[1].tobytes()
        depth_m = 1.5 + 0.3 * np.sin(xx / 50) + rng.normal(0, 0.003, (H, W))
        if depth_format == "png16":
            files[f"depth.c{k}"] = cv2.imencode(".png", (depth_m * 1000).astype(np.uint16))[1].tobytes()
        else:
            buf = io.BytesIO()
            np.save(buf, depth_m.astype(np.float32), allow_pickle=False)
            files[f"depth.c{k}"] = buf.getvalue()
    return files


def structure_only(files: dict[str, bytes], cam: CameraSpec) -> None:
    """The check before issue 23: PNGs by structure only; a ``.npy`` was decoded and its values
    checked then too."""
    for name, data in files.items():
        if data.startswith(NPY_MAGIC):
            decode_depth(data, name, cam, 1000.0)
        else:
            png_header(data, name)


def timed(fn: Callable[[], Any], n: int) -> tuple[float, float]:
    fn()  # warm
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(n):
        fn()
    return (time.process_time() - c0) / n * 1000, (time.perf_counter() - w0) / n * 1000


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", type=int, default=20)
    args = p.parse_args(argv)
    config = {
        "cameras": [{"id": f"c{k}", "width": W, "height": H, "K": K} for k in range(N_CAMS)],
        "reference": "c0",
        "prior": "features",
    }
    meta: dict[str, Any] = {"t": 0.0, "depth_scale": {}, "idempotency_key": None}
    cam = cameras_of(config)[0]
    print(f"upload check -- {platform.machine()}, {len(os.sched_getaffinity(0))} CPUs")
    print(f"{'depth':8} {'MB':>5} {'check':28} {'CPU ms':>8} {'wall ms':>8}")
    for fmt in ("png16", "npy"):
        files = batch(fmt)
        mb = sum(len(v) for v in files.values()) / 1e6
        for label, fn in (
            ("structure only (before)", lambda f=files: structure_only(f, cam)),
            ("decoded (check_files, now)", lambda f=files: check_files(f, config, meta)),
        ):
            cpu, wall = timed(fn, args.batches)
            print(f"{fmt:8} {mb:5.1f} {label:28} {cpu:8.1f} {wall:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
