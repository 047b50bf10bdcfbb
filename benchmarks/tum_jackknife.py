"""TUM RGB-D fr3/cabinet (issue 18): each camera's published sigma beside the jackknife spread of
its estimate over subsets of the rig's frames.

Each segment is a "virtual rig" whose cameras are single frames of one sequence, so the subsets
are the rig without one of its other frames (leave-one-camera-out): for every non-reference
camera ``d`` the scene is calibrated again without it (``gmac calibrate --prior scene``), and each
remaining camera's estimate is compared with the full solve's. The jackknife covariance of a
camera over its ``m`` deletions is ``(m - 1) / m * sum (x_d - mean)(x_d - mean)^T`` of its rotation
vector (deg) and its translation (mm); its spread is the square root of the largest eigenvalue,
beside the published 1-sigma (the largest axis of the published covariance). Needs no ground truth.

Usage::

    GMAC_REAL_DATA=FOLDER .venv/bin/python benchmarks/tum_jackknife.py [--segments seg_a ...] [--markdown]

The segments are found by ``tests/data.py`` (``GMAC_REAL_DATA``; ``seg_a`` ships in ``data/``).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import gtsam
import numpy as np

from gmac_graph.io.scene import Frame, Scene, load_scene
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene
from tests import data


def without(scene: Scene, cid: str) -> Scene:
    """``scene`` without camera ``cid``."""
    frames = [
        Frame(
            t=f.t,
            images={c: im for c, im in f.images.items() if c != cid},
            depths={c: d for c, d in f.depths.items() if c != cid},
        )
        for f in scene.frames
    ]
    drop = {k: v for k, v in (scene.priors or {}).items() if k != cid}
    gt = None if scene.ground_truth is None else {k: v for k, v in scene.ground_truth.items() if k != cid}
    return replace(
        scene,
        cameras=[c for c in scene.cameras if c.id != cid],
        frames=frames,
        priors=drop or None,
        ground_truth=gt,
    )


def rows(segment: str) -> list[list[str]]:
    path = data.tum(segment)
    if path is None:
        print(f"  {segment}: skipped, {data.missing_reason(f'{data.TUM}/{segment}')}", file=sys.stderr)
        return []
    scene = load_scene(path)
    t0 = time.process_time()
    full = calibrate_scene(scene, SolveOptions(), prior="scene")
    ref = scene.reference
    others = [c for c in scene.camera_ids if c != ref]
    est: dict[str, list[np.ndarray]] = {c: [] for c in others}
    for d in others:
        sub = calibrate_scene(without(scene, d), SolveOptions(), prior="scene")
        for c in others:
            if c == d:
                continue
            T0, T1 = full.cameras[c].T_ref_cam, sub.cameras[c].T_ref_cam
            rv = np.degrees(gtsam.Rot3.Logmap(gtsam.Rot3(T0[:3, :3].T @ T1[:3, :3])))
            est[c].append(np.concatenate([rv, 1000.0 * (T1[:3, 3] - T0[:3, 3])]))
        print(
            f"  {segment}: without {d} done ({time.process_time() - t0:.0f} s CPU)",
            file=sys.stderr,
            flush=True,
        )
    out = []
    for c in others:
        x = np.array(est[c])
        m = len(x)
        C = (m - 1) / m * (x - x.mean(axis=0)).T @ (x - x.mean(axis=0))
        jk_rot = float(np.sqrt(max(np.linalg.eigvalsh(C[:3, :3]).max(), 0.0)))
        jk_tr = float(np.sqrt(max(np.linalg.eigvalsh(C[3:, 3:]).max(), 0.0)))
        cam = full.cameras[c]
        sr, st = cam.sigma_rot_deg, 1000.0 * cam.sigma_trans_m
        status = (full.stats.get("camera_status") or {}).get(c, {}).get("status", "?")
        out.append(
            [
                segment,
                c,
                status,
                f"{sr:.3f}",
                f"{jk_rot:.3f}",
                "yes" if sr >= jk_rot else "no",
                f"{st:.1f}",
                f"{jk_tr:.1f}",
                "yes" if st >= jk_tr else "no",
            ]
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", nargs="+", default=["seg_a", "seg_b", "seg_c"])
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    head = [
        "segment",
        "camera",
        "status",
        "sigma rot (deg)",
        "jackknife rot (deg)",
        "sigma >= jk",
        "sigma trans (mm)",
        "jackknife trans (mm)",
        "sigma >= jk",
    ]
    body = [r for s in args.segments for r in rows(s)]
    if args.markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for r in body:
            print("| " + " | ".join(r) + " |")
    else:
        widths = [max(len(h), *(len(r[k]) for r in body)) for k, h in enumerate(head)]
        fmt = "  ".join(f"{{:>{w}}}" for w in widths)
        print(fmt.format(*head))
        for r in body:
            print(fmt.format(*r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
