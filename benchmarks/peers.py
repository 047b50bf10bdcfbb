"""GMAC against the stock Open3D pipeline a competent user would build, side by side in one run.

Open3D: one coloured cloud per camera from its RGB-D frames; per pair (from the priors) a
point-to-plane ICP then multi-scale coloured ICP (voxels 4/2/1 cm, 50/30/14 iterations),
information from ``get_information_matrix_from_point_clouds``, pairs kept at >= 30 % fitness; a
PoseGraph optimized with GlobalOptimizationLevenbergMarquardt (edge prune 0.25, loop-closure
preference 2.0, the reference fixed). GMAC: ``calibrate_scene`` from the same priors.

    python benchmarks/peers.py [--kinds inward,bar,outward] [--seeds 0,1,2] [--artefacts all|none|both]
                               [--tum]

Needs the ``bench`` extra (open3d-cpu; on Debian its wheel also needs the system's
``libusb-1.0-0``). Prints one table row per scene and method.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from gmac_graph.geometry import invert
from gmac_graph.io.scene import Scene, load_scene
from gmac_graph.measure.metrics import depth_disagreement, image_agreement, pose_errors
from gmac_graph.pipeline import calibrate_scene
from gmac_graph.rig import batch_from_scene
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for tests.data
from tests import data


def open3d_pipeline(scene: Scene, certain: str = "none") -> list[np.ndarray]:
    """``certain``: which kept pairs are certain edges (never pruned): ``chain`` (neighbouring
    cameras, as odometry), ``all`` or ``none``."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    clouds = []
    for cam in scene.cameras:
        pcd = o3d.geometry.PointCloud()
        for fr in scene.frames:
            img = o3d.geometry.Image(np.ascontiguousarray(fr.images[cam.id][:, :, ::-1]))
            dep = o3d.geometry.Image(fr.depths[cam.id].astype(np.float32))
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                img, dep, depth_scale=1.0, depth_trunc=8.0, convert_rgb_to_intensity=False
            )
            K = cam.K
            intr = o3d.camera.PinholeCameraIntrinsic(
                cam.width, cam.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            )
            pcd += o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr)
        clouds.append(pcd)
    ids = scene.camera_ids
    T0 = [scene.priors[c] for c in ids]
    graph = reg.PoseGraph()
    for T in T0:
        graph.nodes.append(reg.PoseGraphNode(T))
    for i in range(len(ids)):
        for j in range(i + 1, len(ids)):
            T_j_i = invert(T0[j]) @ T0[i]
            src, dst = clouds[i].voxel_down_sample(0.02), clouds[j].voxel_down_sample(0.02)
            for c in (src, dst):
                c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.08, max_nn=30))
            res = reg.registration_icp(src, dst, 0.04, T_j_i, reg.TransformationEstimationPointToPlane())
            T = res.transformation
            for voxel, iters in ((0.04, 50), (0.02, 30), (0.01, 14)):
                s, d = clouds[i].voxel_down_sample(voxel), clouds[j].voxel_down_sample(voxel)
                for c in (s, d):
                    c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
                try:
                    T = reg.registration_colored_icp(
                        s,
                        d,
                        voxel,
                        T,
                        reg.TransformationEstimationForColoredICP(),
                        reg.ICPConvergenceCriteria(
                            relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iters
                        ),
                    ).transformation
                except RuntimeError:
                    break
            # coverage and information at the 4 cm correspondence distance (the multiway tutorial's)
            check = reg.evaluate_registration(src, dst, 0.04, T)
            if check.fitness < 0.3:
                continue
            info = reg.get_information_matrix_from_point_clouds(src, dst, 0.04, T)
            # the edge maps node j's frame into node i's: T_i_j = inv(T_j_i); neighbouring cameras
            # play the odometry chain (certain), the other pairs are loop closures that the line
            # process may prune
            sure = certain == "all" or (certain == "chain" and j == i + 1)
            graph.edges.append(reg.PoseGraphEdge(j, i, np.linalg.inv(T), info, uncertain=not sure))
    opt = reg.GlobalOptimizationOption(
        max_correspondence_distance=0.04,
        edge_prune_threshold=0.25,
        preference_loop_closure=2.0,
        reference_node=0,
    )
    reg.global_optimization(
        graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), opt
    )
    T_ref = invert(graph.nodes[0].pose)
    return [T_ref @ n.pose for n in graph.nodes]


def row(name: str, scene: Scene, method: str, T: list[np.ndarray], seconds: float) -> str:
    e = pose_errors(scene.ground_truth, dict(zip(scene.camera_ids, T, strict=True)), scene.reference)
    rot = [v for c, v in e.rot_deg.items() if c != scene.reference]
    tr = [v for c, v in e.trans_mm.items() if c != scene.reference]
    b = batch_from_scene(scene)
    dd = depth_disagreement(b.K, b.depths, T) * 1000
    ncc = image_agreement(b.K, b.depths, b.images, T)
    return (
        f"{name:28s} {method:8s} {np.mean(rot):8.3f} {np.max(rot):8.3f} {np.mean(tr):8.2f} {np.max(tr):8.2f}"
        f" {dd:8.2f} {ncc:8.3f} {seconds:8.1f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kinds", default="inward,bar,outward")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--artefacts", default="both", choices=("all", "none", "both"))
    ap.add_argument("--tum", action="store_true")
    args = ap.parse_args()
    scenes: list[tuple[str, Scene]] = []
    arts = {"all": [("all",)], "none": [()], "both": [(), ("all",)]}[args.artefacts]
    for kind in [k for k in args.kinds.split(",") if k]:  # --kinds "": the TUM scenes alone
        for seed in (int(s) for s in args.seeds.split(",")):
            for a in arts:
                extra = {"fov_deg": 100.0} if kind == "outward" else {}
                opts = SyntheticOptions(kind=kind, seed=seed, artefacts=a, **extra)  # type: ignore[arg-type]
                sc = make_rig(opts)
                scenes.append((f"{kind} s{seed} {'artefacts' if a else 'clean'}", sc))
    if args.tum:
        for seg in ("seg_a", "seg_b", "seg_c"):
            path = data.tum(seg)
            if path is None:
                print(f"TUM {seg}: skipped ({data.missing_reason(f'{data.TUM}/{seg}')})", file=sys.stderr)
                continue
            scenes.append((f"TUM {seg}", load_scene(path)))
    cols = ("rot deg", "worst", "trans mm", "worst", "depth mm", "NCC", "s")
    print(f"{'scene':28s} {'method':8s} " + " ".join(f"{c:>8s}" for c in cols))
    for name, sc in scenes:
        t = time.perf_counter()
        T_o3d = open3d_pipeline(sc)
        print(row(name, sc, "open3d", T_o3d, time.perf_counter() - t), flush=True)
        t = time.perf_counter()
        cal = calibrate_scene(sc, prior="scene")
        T_g = [cal.cameras[c].T_ref_cam for c in sc.camera_ids]
        print(row(name, sc, "gmac", T_g, time.perf_counter() - t), flush=True)
        print(row(name, sc, "truth", [sc.ground_truth[c] for c in sc.camera_ids], 0.0), flush=True)


if __name__ == "__main__":
    main()
