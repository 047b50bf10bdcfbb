"""``gmac demo``: the whole product on one machine, in about a minute.

Starts the real service (``gmac serve``) on a free loopback port with a fresh data directory,
creates two rigs through the SDK, streams a real RGB-D scene (the TUM segment shipped in
``data/``) and a rendered synthetic rig batch by batch with a progress bar, waits until every
batch is folded in, prints per camera the prior's and GMAC's error against the ground truth with
GMAC's uncertainty, and writes a report (HTML and matplotlib plots) per rig into ``--out``. While
its service runs, each rig's live page (``/rigs/{id}/view``) is printed; ``--keep-serving`` keeps
the service and the pages up after the reports until Ctrl-C.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from gmac_graph.geometry import rotation_error_deg, translation_error_mm
from gmac_graph.io.scene import Scene, load_scene
from gmac_graph.measure.metrics import depth_disagreement
from gmac_graph.options import SolveOptions
from gmac_graph.rig import batch_from_scene
from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream
from service.launcher import Server, ServerError

REPO = Path(__file__).resolve().parents[1]
TUM_SCENES = (REPO / "data" / "tum_fr3_cabinet_seg_a",)


class DemoError(Exception):
    """The demo could not run (names what is missing)."""


def _progress(label: str, done: int, total: int, width: int = 30) -> None:
    filled = int(width * done / max(total, 1))
    sys.stderr.write(f"\r  {label:<28} [{'#' * filled}{'.' * (width - filled)}] {done}/{total}")
    if done >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def _cameras(scene: Scene) -> list[dict[str, Any]]:
    return [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]


def _rgb(bgr: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _wait(client: Any, rig_id: str, label: str, total: int, timeout: float = 300.0) -> Any:
    deadline = time.monotonic() + timeout
    shown = -1
    while time.monotonic() < deadline:
        rig = client.rig(rig_id)
        if rig.applied + rig.failed != shown:
            shown = rig.applied + rig.failed
            _progress(label, shown, total)
        if rig.applied + rig.failed >= total and rig.version >= 1:
            return client.calibration(rig_id)
        time.sleep(0.2)
    raise DemoError(f"{label}: not every batch was folded in within {timeout:.0f} s")


def _depth_line(doc: dict[str, Any], scene: Scene) -> str:
    """Median depth disagreement between cameras under the prior, GMAC and the ground truth."""
    batch = batch_from_scene(scene, SolveOptions())
    ids = scene.camera_ids
    prior = (doc["stats"].get("prior") or {}).get("T_ref_cam") or {}
    assert scene.ground_truth is not None
    parts = []
    for label, poses in (
        ("prior", [np.array(prior[c]) for c in ids] if all(c in prior for c in ids) else None),
        ("GMAC", [np.array(doc["cameras"][c]["T_ref_cam"]) for c in ids]),
        ("ground truth", [scene.ground_truth[c] for c in ids]),
    ):
        if poses is not None:
            parts.append(f"{label} {1000 * depth_disagreement(batch.K, batch.depths, poses):.2f} mm")
    return "  median depth disagreement between cameras: " + ", ".join(parts)


def _table(name: str, doc: dict[str, Any], truth: dict[str, np.ndarray], reference: str) -> list[str]:
    prior = (doc["stats"].get("prior") or {}).get("T_ref_cam") or {}
    lines = [
        f"{name}: prior '{(doc['stats'].get('prior') or {}).get('source', doc['prior_source'])}', "
        f"{doc['stats']['batches']} batch(es) folded in, calibration version {doc['version']}",
        f"  {'camera':<10}{'prior deg':>10}{'prior mm':>10}{'GMAC deg':>10}{'GMAC mm':>10}"
        f"{'1-sigma deg':>13}{'1-sigma mm':>12}",
    ]
    for cid, cam in doc["cameras"].items():
        if cid == reference:
            continue
        T = np.array(cam["T_ref_cam"])
        p_rot = p_tr = float("nan")
        if cid in prior:
            P = np.array(prior[cid])
            p_rot, p_tr = rotation_error_deg(truth[cid], P), translation_error_mm(truth[cid], P)
        s_rot = cam["sigma_rot_deg"] if cam["sigma_rot_deg"] is not None else float("nan")
        s_tr = 1000 * cam["sigma_trans_m"] if cam["sigma_trans_m"] is not None else float("nan")
        lines.append(
            f"  {cid:<10}{p_rot:>10.3f}{p_tr:>10.1f}{rotation_error_deg(truth[cid], T):>10.3f}"
            f"{translation_error_mm(truth[cid], T):>10.2f}{s_rot:>13.3f}{s_tr:>12.2f}"
        )
    return lines


def run_demo(
    out: Path, synthetic_batches: int = 8, kind: str = "inward", seed: int = 100, keep_serving: bool = False
) -> int:
    """Run the demo into ``out`` (replaced if it holds a previous demo); with ``keep_serving`` the
    service stays up after the reports until interrupted. Returns 0."""
    from gmac_client import Client

    t0 = time.perf_counter()
    tum = next((p for p in TUM_SCENES if (p / "scene.json").is_file()), None)
    if tum is None:
        raise DemoError(f"no TUM scene found (looked in {', '.join(str(p) for p in TUM_SCENES)})")
    if out.exists() and (out / "server.log").exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"GMAC demo: the service on a free loopback port, data in {out / 'data'}")
    try:
        server = Server(out / "data", log=out / "server.log").start()
    except ServerError as exc:
        raise DemoError(str(exc)) from exc
    print(f"  serving at {server.url} (prior: 'features', the embedded default; no network weights)")
    print(f"  live pages: {server.url}/ (every rig, refreshing as batches are applied)")
    results = []
    try:
        with Client(server.url, timeout=60.0, retries=20) as client:
            # 1. the real scene: six frames of one Kinect, each a camera of a virtual rig
            scene = load_scene(tum)
            rig = client.create_rig(
                cameras=_cameras(scene), reference=scene.reference, prior="features", name="TUM fr3/cabinet"
            )
            print(f"  live page of TUM fr3/cabinet: {server.url}/rigs/{rig.id}/view")
            for k, frame in enumerate(scene.frames):
                client.submit_frames(
                    rig.id,
                    images={c: _rgb(frame.images[c]) for c in scene.camera_ids},
                    depths={c: frame.depths[c].astype(np.float32) for c in scene.camera_ids},
                    t=frame.t,
                )
                _progress("TUM fr3/cabinet: upload", k + 1, len(scene.frames))
            cal = _wait(client, rig.id, "TUM fr3/cabinet: solve", len(scene.frames))
            results.append(
                ("TUM fr3/cabinet seg_a", rig.id, cal.model_dump(), scene, *_stream_of(client, rig.id))
            )
            # 2. a rendered synthetic rig, streamed batch by batch
            stream = SyntheticStream(SyntheticOptions(kind=kind, seed=seed, n_frames=1))  # type: ignore[arg-type]
            try:
                syn = stream.scene()
                srig = client.create_rig(
                    cameras=_cameras(syn), reference=syn.reference, prior="features", name=f"synthetic {kind}"
                )
                print(f"  live page of synthetic {kind}: {server.url}/rigs/{srig.id}/view")
                gt = syn.ground_truth
                last = None
                for k in range(synthetic_batches):
                    frame, gt = stream.batch(k)
                    last = frame
                    client.submit_frames(
                        srig.id,
                        images={c: _rgb(frame.images[c]) for c in syn.camera_ids},
                        depths={c: frame.depths[c].astype(np.float32) for c in syn.camera_ids},
                        t=float(k),
                    )
                    _progress(f"synthetic {kind}: render+upload", k + 1, synthetic_batches)
            finally:
                stream.close()
            scal = _wait(client, srig.id, f"synthetic {kind}: solve", synthetic_batches)
            assert gt is not None and last is not None
            syn = dataclasses.replace(syn, frames=[last], ground_truth=gt)
            results.append(
                (f"synthetic {kind} rig", srig.id, scal.model_dump(), syn, *_stream_of(client, srig.id))
            )
    except BaseException:
        server.stop()
        raise
    if not keep_serving:
        server.stop()
    try:
        _write_reports(out, results, t0)
        if keep_serving:
            print(f"live pages at {server.url}/ (the service is still running; Ctrl-C stops it)", flush=True)
            # Ctrl-C stops the service, and so does a plain kill; set explicitly, since a process
            # started in the background by a shell without job control inherits SIGINT ignored
            signal.signal(signal.SIGINT, _interrupt)
            signal.signal(signal.SIGTERM, _interrupt)
            assert server.proc is not None
            server.proc.wait()
    except KeyboardInterrupt:
        if not keep_serving:
            raise
        print()
    finally:
        server.stop()
    return 0


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _write_reports(out: Path, results: list[tuple[Any, ...]], t0: float) -> None:
    """Per rig its table, calibration.json, history.json and report; the demo's index.html."""
    from gmac_graph.report import write_report

    print()
    links = []
    for name, _rig_id, doc, sc, history, events in results:
        assert sc.ground_truth is not None
        print("\n".join(_table(name, doc, sc.ground_truth, sc.reference)))
        print(_depth_line(doc, sc))
        print()
        folder = out / ("tum" if name.startswith("TUM") else "synthetic")
        folder.mkdir(exist_ok=True)
        (folder / "calibration.json").write_text(json.dumps(doc, indent=1) + "\n")
        hist = [h.model_dump() for h in history]
        (folder / "history.json").write_text(json.dumps(hist, indent=1) + "\n")
        page = write_report(doc, folder, scene=sc, history=hist, events=events)
        links.append((name, page.relative_to(out)))
    index = out / "index.html"
    index.write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>GMAC demo</title></head><body>"
        "<h1>GMAC demo</h1><ul>"
        + "".join(f"<li><a href='{link}'>{name}</a></li>" for name, link in links)
        + "</ul></body></html>\n"
    )
    print(f"report: {index}  ({time.perf_counter() - t0:.0f} s in all)")


def _stream_of(client: Any, rig_id: str) -> tuple[list[Any], list[dict[str, Any]]]:
    """A rig's calibration versions and events, as the service has them."""
    return client.history(rig_id), [e.model_dump() for e in client.events(rig_id)]
