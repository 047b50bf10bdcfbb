"""TUM RGB-D fr3/cabinet (issue 18): each camera's published sigma beside the jackknife spread of
its estimate over subsets of the rig's frames, and the covariance model's sigma without it.

Each segment is a "virtual rig" whose cameras are single frames of one sequence, so the subsets
are the rig without one of its other frames (leave-one-camera-out): for every non-reference
camera ``d`` the scene is calibrated again without it (``gmac calibrate --prior scene``), and each
remaining camera's estimate is compared with the full solve's
(:func:`gmac_graph.pipeline.resolve_jackknife`: ``(m - 1) / m sum (x_d - mean)(x_d - mean)^T`` over
the ``m`` deletions, in the covariance's tangent). Its spread (the largest axis, rotation in deg,
translation in mm) stands beside the covariance model's 1-sigma (``--no-jackknife``) and the
default published 1-sigma: where the images' verdict finds the whole rig misregistered (an error
the cameras share, as on these segments) the default raises each covariance to at least that
jackknife's, as ``--jackknife`` does everywhere. Needs no ground truth.

Usage::

    GMAC_REAL_DATA=FOLDER .venv/bin/python benchmarks/tum_jackknife.py [--segments seg_a ...] [--markdown]

The segments are found by ``tests/data.py`` (``GMAC_REAL_DATA``; ``seg_a`` ships in ``data/``).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time

from gmac_graph.io.scene import load_scene
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import apply_jackknife, calibrate_scene, jackknife_by_default, resolve_jackknife
from gmac_graph.rig import sigmas_from_cov
from tests import data


def rows(segment: str) -> list[list[str]]:
    path = data.tum(segment)
    if path is None:
        print(f"  {segment}: skipped, {data.missing_reason(f'{data.TUM}/{segment}')}", file=sys.stderr)
        return []
    scene = load_scene(path)
    t0 = time.process_time()
    opt = SolveOptions()
    model = calibrate_scene(scene, opt, prior="scene", jackknife=False)
    cpu_full = time.process_time() - t0
    jack = resolve_jackknife(
        scene, model, lambda sub: calibrate_scene(sub, opt, prior="scene", jackknife=False)
    )
    cpu_jack = time.process_time() - t0 - cpu_full
    # what the default publishes: the jackknife's where the images show the rig misregistered
    default = jackknife_by_default(scene, model, opt)
    print(
        f"  {segment}: solve {cpu_full:.1f} s CPU, the jackknife's {len(scene.camera_ids) - 1} re-solves "
        f"{cpu_jack:.1f} s CPU; the default publishes the jackknife: {'yes' if default else 'no'}",
        file=sys.stderr,
        flush=True,
    )
    published = copy.deepcopy(model)
    if default:
        apply_jackknife(scene, published, jack, opt)
    out = []
    for c, J in jack.items():
        jk_rot, jk_tr = sigmas_from_cov(J)
        cam, pub = model.cameras[c], published.cameras[c]
        pr, pt = pub.sigma_rot_deg, 1000.0 * pub.sigma_trans_m
        status = (published.stats.get("camera_status") or {}).get(c, {}).get("status", "?")
        out.append(
            [
                segment,
                c,
                status,
                f"{cam.sigma_rot_deg:.3f}",
                f"{jk_rot:.3f}",
                f"{pr:.3f}",
                "yes" if pr >= jk_rot * (1 - 1e-9) else "no",
                f"{1000.0 * cam.sigma_trans_m:.1f}",
                f"{1000.0 * jk_tr:.1f}",
                f"{pt:.1f}",
                "yes" if pt >= 1000.0 * jk_tr * (1 - 1e-9) else "no",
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
        "model sigma rot (deg)",
        "jackknife rot (deg)",
        "published sigma rot (deg)",
        "published >= jk",
        "model sigma trans (mm)",
        "jackknife trans (mm)",
        "published sigma trans (mm)",
        "published >= jk",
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
