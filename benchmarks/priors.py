"""The default ``features`` prior on every scene with no priors (and no ground truth) left in it,
judged on its own and then after the GMAC refinement (:func:`gmac_graph.pipeline.calibrate_scene`),
beside Open3D's FPFH + RANSAC global registration (the peer, run in the same process).

    python benchmarks/priors.py [--seeds 3] [--quick] [--no-peer] [--no-gmac] [--markdown]

Rows: the synthetic rigs of issue 11 with every sensor artefact (``inward`` 6 cameras 60 deg apart,
``outward`` 6 cameras with 100 deg lenses, ``bar``), each for seeds 100, 101, ...; a 10-camera
inward rig (36 deg apart) for the timing target; the three TUM RGB-D segments (found by tests/data.py)
when present. Columns:

* ``placed``: cameras with a pose out of all (the reference counts); ``by source``: how many
  non-reference cameras each source placed (the edge of the spanning tree that reached them:
  p = SIFT/PnP, r = rectified-plane SIFT, l = plane pairs, f = FPFH, c = chained);
  ``pairs``: verified pairs kept after the cycle check (of all pairs);
* ``wrong``: placed cameras more than 10 deg or 300 mm off (the count issue 11 wants at zero);
* ``prior mean / worst``: over the placed non-reference cameras, deg / mm;
* ``GMAC mean / worst``: after the refinement, over all non-reference cameras;
* ``peer``: Open3D's multiway-registration recipe (voxel 5 cm, FPFH radius 25 cm, RANSAC with
  edge-length and distance checkers, point-to-plane ICP, a pose graph with the cameras' order
  as odometry and the other pairs as prunable loop closures): placed, wrong, mean / worst.

Requires the ``bench`` extra (``pip install -e .[bench]``) for the peer; without it the peer
columns say "n/a".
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
from typing import Any

import numpy as np

from gmac_graph.geometry import invert, rotation_error_deg, translation_error_mm
from gmac_graph.io.scene import Scene, load_scene
from gmac_graph.options import SolveOptions
from gmac_graph.pipeline import calibrate_scene, initial_estimate
from gmac_graph.rig import batch_from_scene
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for tests.data
from tests import data

WRONG_DEG, WRONG_MM = 10.0, 300.0
SOURCE_LETTERS = {"pnp": "p", "plane-sift": "r", "planes": "l", "fpfh": "f", "chain": "c"}

RIGS: dict[str, dict[str, Any]] = {
    "inward 60deg": dict(kind="inward", spacing_deg=60.0),
    "outward 100fov": dict(kind="outward", fov_deg=100.0),
    "bar": dict(kind="bar"),
}


@dataclass
class Stage:
    placed: int
    wrong: int
    mean: tuple[float, float]
    worst: tuple[float, float]
    seconds: float


@dataclass
class Row:
    scene: str
    cameras: int
    pairs: int
    verified: int
    by_source: dict[str, int]
    prior_cpu_s: float  # CPU seconds of the prior (wall seconds suffer from a shared machine)
    prior: Stage
    gmac: Stage | None
    peer: Stage | None


def _errors(
    gt: dict[str, np.ndarray], est: dict[str, np.ndarray], reference: str, only: set[str] | None = None
) -> tuple[int, tuple[float, float], tuple[float, float]]:
    """(wrong count, mean (deg, mm), worst (deg, mm)) over the non-reference cameras in ``only``."""
    g0, e0 = invert(gt[reference]), invert(est[reference])
    rot, trans = [], []
    for cid in gt:
        if cid == reference or (only is not None and cid not in only):
            continue
        rot.append(rotation_error_deg(g0 @ gt[cid], e0 @ est[cid]))
        trans.append(translation_error_mm(g0 @ gt[cid], e0 @ est[cid]))
    if not rot:
        return 0, (0.0, 0.0), (0.0, 0.0)
    wrong = sum(r > WRONG_DEG or t > WRONG_MM for r, t in zip(rot, trans, strict=True))
    return wrong, (float(np.mean(rot)), float(np.mean(trans))), (max(rot), max(trans))


def run(name: str, scene: Scene, gmac: bool, peer: bool) -> Row:
    """Strip the scene's priors and ground truth, run the prior alone, then GMAC from it, then
    the peer."""
    gt = scene.ground_truth
    assert gt is not None
    bare = dataclasses.replace(scene, priors=None, ground_truth=None)
    ids = scene.camera_ids
    n = len(ids)
    # the prior on its own (first frame), timed alone
    batch = batch_from_scene(bare, SolveOptions())
    t0, c0 = time.perf_counter(), time.process_time()
    est = initial_estimate(bare, batch, "features")
    t_prior, c_prior = time.perf_counter() - t0, time.process_time() - c0
    placed = {cid for cid, ok in zip(ids, est.placed, strict=True) if ok}
    wrong, mean, worst = _errors(gt, dict(zip(ids, est.T_ref_cam, strict=True)), scene.reference, placed)
    by_source = {s: 0 for s in SOURCE_LETTERS}
    for cid, src in est.stats["placed_by"].items():
        if cid != scene.reference and src in by_source:
            by_source[src] += 1
    row = Row(
        scene=name,
        cameras=n,
        pairs=n * (n - 1) // 2,
        verified=len(est.stats["edges"]),
        by_source=by_source,
        prior_cpu_s=c_prior,
        prior=Stage(len(placed), wrong, mean, worst, t_prior),
        gmac=None,
        peer=None,
    )
    if gmac:
        t0 = time.perf_counter()
        calib = calibrate_scene(bare)
        t_g = time.perf_counter() - t0
        w, m, wo = _errors(gt, calib.poses(), scene.reference)
        row.gmac = Stage(n, w, m, wo, t_g)
    if peer:
        row.peer = open3d_peer(scene)
    return row


def open3d_peer(scene: Scene, voxel: float = 0.05) -> Stage | None:
    """Open3D's global registration on the first frame, as its multiway-registration example
    does it: FPFH + RANSAC (20,000 iterations) per pair, point-to-plane ICP, a pose graph with the
    cameras' order as odometry and the other pairs (fitness > 0.3) as prunable loop closures."""
    try:
        import open3d as o3d
    except ImportError:
        return None
    reg = o3d.pipelines.registration
    gt = scene.ground_truth
    assert gt is not None
    t0 = time.perf_counter()
    ids = scene.camera_ids
    f = scene.frames[0]
    clouds, feats = [], []
    for cam in scene.cameras:
        d = f.depths[cam.id]
        H, W = d.shape
        intr = o3d.camera.PinholeCameraIntrinsic(W, H, cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2])
        img = o3d.geometry.Image(d.astype(np.float32))
        pc = o3d.geometry.PointCloud.create_from_depth_image(img, intr, depth_scale=1.0, depth_trunc=6.0)
        pc = pc.voxel_down_sample(voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        fp = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        clouds.append(pc)
        feats.append(fp)
    n = len(ids)
    # its multiway-registration recipe: the cameras in their given order as the odometry chain,
    # every other pair a loop closure marked uncertain, pruned by the global optimization
    graph = reg.PoseGraph()
    T_ref_cam = np.eye(4)  # camera 0's frame until the end
    graph.nodes.append(reg.PoseGraphNode(T_ref_cam))
    for i in range(n):
        for j in range(i + 1, n):
            ransac = reg.registration_ransac_based_on_feature_matching(
                clouds[j],
                clouds[i],
                feats[j],
                feats[i],
                True,
                1.5 * voxel,
                reg.TransformationEstimationPointToPoint(False),
                3,
                [
                    reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                    reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel),
                ],
                reg.RANSACConvergenceCriteria(20000, 0.999),
            )
            icp = reg.registration_icp(
                clouds[j],
                clouds[i],
                1.5 * voxel,
                ransac.transformation,
                reg.TransformationEstimationPointToPlane(),
            )
            T_i_j = np.asarray(icp.transformation)
            info = reg.get_information_matrix_from_point_clouds(clouds[j], clouds[i], 1.5 * voxel, T_i_j)
            if j == i + 1:
                T_ref_cam = T_ref_cam @ T_i_j
                graph.nodes.append(reg.PoseGraphNode(T_ref_cam.copy()))
                graph.edges.append(reg.PoseGraphEdge(j, i, T_i_j, info, uncertain=False))
            elif icp.fitness > 0.3:
                graph.edges.append(reg.PoseGraphEdge(j, i, T_i_j, info, uncertain=True))
    reg.global_optimization(
        graph,
        reg.GlobalOptimizationLevenbergMarquardt(),
        reg.GlobalOptimizationConvergenceCriteria(),
        reg.GlobalOptimizationOption(
            max_correspondence_distance=1.5 * voxel, edge_prune_threshold=0.25, reference_node=0
        ),
    )
    # the chain places every camera (right or wrong): Open3D has no notion of an unplaced one
    placed = list(range(n))
    index = {c: c for c in placed}
    est = {ids[c]: np.asarray(graph.nodes[index[c]].pose) for c in placed}
    seconds = time.perf_counter() - t0
    got = {ids[c] for c in placed}
    gt_placed = {c: gt[c] for c in got}
    wrong, mean, worst = _errors(gt_placed, est, scene.reference)
    return Stage(len(placed), wrong, mean, worst, seconds)


def _stage(s: Stage | None, mm_digits: int = 1) -> tuple[str, str]:
    if s is None:
        return "n/a", "n/a"
    return f"{s.mean[0]:.2f} / {s.mean[1]:.{mm_digits}f}", f"{s.worst[0]:.2f} / {s.worst[1]:.0f}"


def table(rows: Sequence[Row], markdown: bool) -> str:
    head = [
        "scene",
        "placed",
        "by source p/r/l/f/c",
        "pairs",
        "wrong",
        "prior s",
        "prior cpu s",
        "prior mean deg/mm",
        "prior worst",
        "GMAC s",
        "GMAC mean deg/mm",
        "GMAC worst",
        "peer placed",
        "peer wrong",
        "peer s",
        "peer mean deg/mm",
        "peer worst",
    ]
    body = []
    for r in rows:
        pm, pw = _stage(r.prior)
        gm, gw = _stage(r.gmac, 2)
        om, ow = _stage(r.peer)
        body.append(
            [
                r.scene,
                f"{r.prior.placed}/{r.cameras}",
                "/".join(str(r.by_source[s]) for s in SOURCE_LETTERS),
                f"{r.verified}/{r.pairs}",
                str(r.prior.wrong),
                f"{r.prior.seconds:.2f}",
                f"{r.prior_cpu_s:.2f}",
                pm,
                pw,
                "n/a" if r.gmac is None else f"{r.gmac.seconds:.1f}",
                gm,
                gw,
                "n/a" if r.peer is None else f"{r.peer.placed}/{r.cameras}",
                "n/a" if r.peer is None else str(r.peer.wrong),
                "n/a" if r.peer is None else f"{r.peer.seconds:.1f}",
                om,
                ow,
            ]
        )
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
        lines += ["| " + " | ".join(b) + " |" for b in body]
        return "\n".join(lines)
    widths = [max(len(x[k]) for x in [head, *body]) for k in range(len(head))]
    fmt = "  ".join(f"{{:<{w}}}" if k == 0 else f"{{:>{w}}}" for k, w in enumerate(widths))
    return "\n".join(fmt.format(*x) for x in [head, *body])


def summary(rows: Sequence[Row]) -> str:
    """The targets of issue 11, met or not, in a few lines."""
    all_placed = all(r.prior.placed == r.cameras for r in rows)
    within = all(r.prior.worst[0] <= 5.0 and r.prior.worst[1] <= 150.0 for r in rows)
    wrong = sum(r.prior.wrong for r in rows)
    six = [r.prior.seconds for r in rows if r.cameras == 6]
    ten = [r.prior.seconds for r in rows if r.cameras == 10]
    six_cpu = [r.prior_cpu_s for r in rows if r.cameras == 6]
    ten_cpu = [r.prior_cpu_s for r in rows if r.cameras == 10]
    out = [
        f"every camera placed on every row: {'yes' if all_placed else 'no'}; every placed camera within "
        f"5 deg / 150 mm: {'yes' if within else 'no'}; wrong placements (> 10 deg / 300 mm): {wrong}",
    ]
    if six:
        out.append(
            f"prior seconds, 6 cameras: wall median {np.median(six):.2f}, max {max(six):.2f}; CPU median "
            f"{np.median(six_cpu):.2f}, max {max(six_cpu):.2f} (target <= 3)"
        )
    if ten:
        out.append(
            f"prior seconds, 10 cameras: wall median {np.median(ten):.2f}, max {max(ten):.2f}; CPU median "
            f"{np.median(ten_cpu):.2f}, max {max(ten_cpu):.2f} (target <= 6)"
        )
    with_peer = [(r.peer, r.cameras) for r in rows if r.peer is not None]
    if with_peer:
        full = sum(p.placed == n for p, n in with_peer)
        out.append(
            f"peer (Open3D FPFH + RANSAC): every camera placed on {full} of {len(with_peer)} rows, "
            f"{sum(p.wrong for p, _n in with_peer)} wrong placements"
        )
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3, help="synthetic seeds per rig kind (100, 101, ...)")
    p.add_argument("--quick", action="store_true", help="one seed, no 10-camera rig, seg_b only")
    p.add_argument("--no-peer", action="store_true", help="skip Open3D")
    p.add_argument("--no-gmac", action="store_true", help="the prior only, no refinement")
    p.add_argument("--markdown", action="store_true")
    args = p.parse_args(argv)
    seeds = [100] if args.quick else [100 + k for k in range(args.seeds)]
    segments = ["seg_b"] if args.quick else ["seg_a", "seg_b", "seg_c"]
    print(
        f"GMAC priors benchmark -- {time.strftime('%Y-%m-%d %H:%M')} -- {platform.machine()}, "
        f"{os.cpu_count()} CPUs -- command: {shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])}\n"
    )
    rows = []
    jobs: list[tuple[str, Any]] = []
    for name, kw in RIGS.items():
        for seed in seeds:
            jobs.append((f"{name} s{seed}", SyntheticOptions(seed=seed, artefacts=("all",), **kw)))
    if not args.quick:
        ten = SyntheticOptions(kind="inward", n_cameras=10, spacing_deg=36.0, seed=100, artefacts=("all",))
        jobs.append(("inward 10 cams s100", ten))
    for name, opts in jobs:
        rows.append(run(name, make_rig(opts), not args.no_gmac, not args.no_peer))
        print(f"  {name}: done", file=sys.stderr)
    for seg in segments:
        path = data.tum(seg)
        if path is not None:
            rows.append(run(f"TUM {seg}", load_scene(path), not args.no_gmac, not args.no_peer))
            print(f"  TUM {seg}: done", file=sys.stderr)
        else:
            print(f"  TUM {seg}: skipped ({data.missing_reason(f'{data.TUM}/{seg}')})", file=sys.stderr)
    print(table(rows, args.markdown))
    print()
    print(summary(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
