"""The features prior on every scene, before and after the GMAC refinement, with no priors (and no
ground truth) left in the scene: errors against the ground truth and seconds of each step.

    python benchmarks/priors.py [--seeds 3] [--quick] [--markdown]

Synthetic rigs (inward, bar, outward; 6 cameras, 2 frames at 640x480) for each seed, and the three
TUM RGB-D segments from ../shared/data when present. Errors are the mean and the worst over the
non-reference cameras; "depth dis." is the median depth disagreement under the calibration and,
in brackets, under the ground truth (lower is better).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gmac_graph.metrics import depth_disagreement, pose_errors
from gmac_graph.options import SolveOptions
from gmac_graph.priors.features import FeaturesPrior
from gmac_graph.scene import Scene, load_scene
from gmac_graph.solve import batch_from_scene, solve_batch
from gmac_graph.synthetic import SyntheticOptions, make_rig

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr3_cabinet"


@dataclass
class Row:
    scene: str
    cameras: int
    prior_s: float
    prior_mean: tuple[float, float]
    prior_worst: tuple[float, float]
    unplaced: int
    refine_s: float
    gmac_mean: tuple[float, float]
    gmac_worst: tuple[float, float]
    dd_mm: float
    dd_gt_mm: float


def run(name: str, scene: Scene) -> Row:
    """Strip the scene's priors and ground truth, run the features prior, then the refinement."""
    gt = scene.ground_truth
    assert gt is not None
    bare = dataclasses.replace(scene, priors=None, ground_truth=None)
    opt = SolveOptions()
    batch = batch_from_scene(bare, opt)
    t0 = time.perf_counter()
    est = FeaturesPrior().estimate(batch)
    t1 = time.perf_counter()
    result = solve_batch(batch, est.T_ref_cam, opt)
    t2 = time.perf_counter()
    ids = scene.camera_ids
    e0 = pose_errors(gt, dict(zip(ids, est.T_ref_cam, strict=True)), scene.reference)
    e1 = pose_errors(gt, dict(zip(ids, result.T_ref_cam, strict=True)), scene.reference)
    return Row(
        scene=name,
        cameras=len(ids),
        prior_s=t1 - t0,
        prior_mean=(e0.mean_rot_deg, e0.mean_trans_mm),
        prior_worst=(max(e0.rot_deg.values()), max(e0.trans_mm.values())),
        unplaced=len(est.stats["unplaced"]),
        refine_s=t2 - t1,
        gmac_mean=(e1.mean_rot_deg, e1.mean_trans_mm),
        gmac_worst=(max(e1.rot_deg.values()), max(e1.trans_mm.values())),
        dd_mm=1000 * depth_disagreement(batch.K, batch.depths, result.T_ref_cam),
        dd_gt_mm=1000 * depth_disagreement(batch.K, batch.depths, [gt[c] for c in ids]),
    )


def table(rows: Sequence[Row], markdown: bool) -> str:
    head = [
        "scene",
        "cams",
        "prior (s)",
        "prior mean deg / mm",
        "prior worst deg / mm",
        "unplaced",
        "GMAC (s)",
        "GMAC mean deg / mm",
        "GMAC worst deg / mm",
        "depth dis. mm (GT)",
    ]
    body = [
        [
            r.scene,
            str(r.cameras),
            f"{r.prior_s:.2f}",
            f"{r.prior_mean[0]:.3f} / {r.prior_mean[1]:.1f}",
            f"{r.prior_worst[0]:.3f} / {r.prior_worst[1]:.1f}",
            str(r.unplaced),
            f"{r.refine_s:.2f}",
            f"{r.gmac_mean[0]:.3f} / {r.gmac_mean[1]:.2f}",
            f"{r.gmac_worst[0]:.3f} / {r.gmac_worst[1]:.1f}",
            f"{r.dd_mm:.2f} ({r.dd_gt_mm:.2f})",
        ]
        for r in rows
    ]
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
        lines += ["| " + " | ".join(b) + " |" for b in body]
        return "\n".join(lines)
    widths = [max(len(x[k]) for x in [head, *body]) for k in range(len(head))]
    fmt = "  ".join(f"{{:<{w}}}" if k == 0 else f"{{:>{w}}}" for k, w in enumerate(widths))
    return "\n".join(fmt.format(*x) for x in [head, *body])


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3, help="synthetic seeds per rig kind (100, 101, ...)")
    p.add_argument("--quick", action="store_true", help="one seed, inward rig and seg_a only")
    p.add_argument("--markdown", action="store_true")
    args = p.parse_args(argv)
    kinds = ["inward"] if args.quick else ["inward", "bar", "outward"]
    seeds = [100] if args.quick else [100 + k for k in range(args.seeds)]
    segments = ["seg_a"] if args.quick else ["seg_a", "seg_b", "seg_c"]
    print(
        f"GMAC priors benchmark -- {time.strftime('%Y-%m-%d %H:%M')} -- {platform.machine()}, "
        f"{os.cpu_count()} CPUs -- command: {shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])}\n"
    )
    rows = []
    for kind in kinds:
        for seed in seeds:
            scene = make_rig(SyntheticOptions(kind=kind, seed=seed))  # type: ignore[arg-type]
            rows.append(run(f"{kind} s{seed}", scene))
            print(f"  {rows[-1].scene}: done", file=sys.stderr)
    for seg in segments:
        if (DATA / seg / "scene.json").is_file():
            rows.append(run(f"TUM {seg}", load_scene(DATA / seg)))
            print(f"  {rows[-1].scene}: done", file=sys.stderr)
        else:
            print(f"  TUM {seg}: skipped (no {DATA / seg}/scene.json)", file=sys.stderr)
    print(table(rows, args.markdown))
    synth = [r for r in rows if not r.scene.startswith("TUM")]
    if synth:
        six = [r.prior_s for r in synth]
        rot = np.mean([r.gmac_mean[0] for r in synth])
        trans = np.mean([r.gmac_mean[1] for r in synth])
        print(
            f"\nsynthetic, mean over rigs and seeds: GMAC {rot:.3f} deg / {trans:.2f} mm; features prior "
            f"{np.median(six):.2f} s median, {max(six):.2f} s max (6 cameras, first frame)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
