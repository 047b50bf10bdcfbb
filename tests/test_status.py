"""The verdict per camera without ground truth (gmac_graph.solve.status): the images' evidence tells
a camera in a wrong basin from the right ones; the batch solve escapes a wrong basin from an
alternative start, and reports ``inconsistent`` (``gmac calibrate`` exits 3) where none helps; a
reference that sees nobody is named."""

from __future__ import annotations

import dataclasses
import io
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gmac_graph.cli import _report_status, main
from gmac_graph.geometry import perturb, rotation_error_deg, translation_error_mm
from gmac_graph.io.scene import Frame, Scene, write_scene
from gmac_graph.measure.metrics import pose_errors
from gmac_graph.measure.pair_graph import reinforce, weakest_cut
from gmac_graph.options import SolveOptions
from gmac_graph.rig import batch_from_scene, rig_batch
from gmac_graph.solve.batch import solve_batch
from gmac_graph.solve.engine import Engine, EngineOptions
from gmac_graph.solve.status import (
    camera_evidence,
    is_inconsistent,
    isolated_reference,
    pair_evidence,
    verdict,
)
from gmac_graph.synthetic.generator import Knock, SyntheticOptions, SyntheticStream, make_rig


def small_rig(seed: int, n: int = 4, **kw: Any) -> Scene:
    return make_rig(SyntheticOptions(n_cameras=n, width=320, height=240, fx=262.5, seed=seed, **kw))


def truth(scene: Scene) -> list[np.ndarray]:
    assert scene.ground_truth is not None
    inv = np.linalg.inv(scene.ground_truth[scene.reference])
    return [inv @ scene.ground_truth[c] for c in scene.camera_ids]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_evidence_tells_a_knocked_camera_from_the_right_ones(seed: int) -> None:
    """At the truth no camera is inconsistent; with one camera 1.5 deg / 60 mm off (a wrong basin)
    that camera is, and no other."""
    scene = small_rig(seed, n=5, artefacts=("speckle",))
    b = batch_from_scene(scene)
    ids = scene.camera_ids
    T = truth(scene)
    at_truth = camera_evidence(pair_evidence(b.K, b.depths, b.images, T), len(ids), ids, 0)
    assert not any(is_inconsistent(e) for e in at_truth.values()), at_truth
    k = 1 + seed % (len(ids) - 1)
    rng = np.random.default_rng(seed)
    T_bad = list(T)
    T_bad[k] = perturb(T[k], 1.5, 0.06, rng)
    knocked = camera_evidence(pair_evidence(b.K, b.depths, b.images, T_bad), len(ids), ids, 0)
    assert [c for c, e in knocked.items() if is_inconsistent(e)] == [k], knocked
    assert knocked[k]["agreement"] < 0.5 * at_truth[k]["agreement"]


def test_evidence_measured_in_threads_is_that_of_one_thread() -> None:
    """The images' evidence with its band-passes and source cameras in threads (the solve's
    ``workers``) is the same, value for value and in the same order, as in one thread; and
    restricting it to some pairs (``only``) gives those pairs' evidence unchanged."""

    def same(a: Any, b: Any) -> bool:  # every field equal, NaN where the other is NaN
        return bool(np.array_equal(dataclasses.astuple(a), dataclasses.astuple(b), equal_nan=True))

    scene = small_rig(7, n=5, artefacts=("speckle",))
    b = batch_from_scene(scene)
    T = truth(scene)
    T[2] = perturb(T[2], 0.8, 0.03, np.random.default_rng(7))  # some pairs misregistered
    one = pair_evidence(b.K, b.depths, b.images, T)
    assert len(one) >= 8
    for workers in (2, 3):
        many = pair_evidence(b.K, b.depths, b.images, T, workers=workers)
        assert list(many) == list(one)
        for key, e in one.items():
            assert dataclasses.astuple(many[key]) == pytest.approx(
                dataclasses.astuple(e), rel=0, abs=0, nan_ok=True
            )
    only = {(0, 2), (1, 3)}
    some = pair_evidence(b.K, b.depths, b.images, T, only=only, workers=2)
    assert set(some) == {k for k in one if (min(k), max(k)) in only}
    for key, e in some.items():
        assert dataclasses.astuple(e) == pytest.approx(
            dataclasses.astuple(one[key]), rel=0, abs=0, nan_ok=True
        )


def test_the_batch_solve_escapes_a_wrong_basin() -> None:
    """A camera started 1.5 deg / 60 mm off with the fine schedule alone ends in a wrong basin
    (0.57 deg / 37 mm off, its information sharp) that the depth accepts: without the verdict it is
    ``ok`` or at most ``weak`` by its published sigma (a warning: exit 0; depth gains held: the
    scenario as measured). With it, its pairs' images correlate best
    pixels off, it is ``inconsistent``, the re-solve from its prior (its start) lands there again,
    and the one from the alternative start wins."""
    scene = small_rig(5, n=4)
    b = batch_from_scene(scene)
    T = truth(scene)
    start = list(T)
    start[2] = perturb(T[2], 1.5, 0.06, np.random.default_rng(9))
    alternative = [perturb(Tc, 0.3, 0.01, np.random.default_rng(c)) if c else Tc for c, Tc in enumerate(T)]
    gt = dict(zip(scene.camera_ids, T, strict=True))

    def errors(res: Any) -> tuple[float, float]:
        e = pose_errors(gt, dict(zip(scene.camera_ids, res.T_ref_cam, strict=True)), scene.reference)
        return e.rot_deg["c2"], e.trans_mm["c2"]

    plain = solve_batch(b, start, SolveOptions(schedule="fine", verdict=False, depth_gain=False))
    assert errors(plain)[0] > 0.5 and plain.stats["camera_status"]["c2"]["status"] in ("ok", "weak")
    stuck = solve_batch(b, start, SolveOptions(schedule="fine", depth_gain=False))
    st = stuck.stats["camera_status"]["c2"]
    assert st["status"] == "inconsistent", st
    assert "misregistered" in st["reason"] and st["evidence"]["misregistered_share"] > 0.5
    # only c2 is named inconsistent; a neighbour may be weak by its published uncertainty (its
    # pairs with the wrong camera disagree with its others)
    others = [s["status"] for c, s in stuck.stats["camera_status"].items() if c != "c2"]
    assert others[0] == "reference" and set(others[1:]) <= {"ok", "weak"}, others
    res = solve_batch(
        b, start, SolveOptions(schedule="fine", depth_gain=False), alternatives=lambda: [alternative]
    )
    rot, trans = errors(res)
    assert rot < 0.2 and trans < 8.0, (rot, trans, res.stats.get("escape"))
    tries = res.stats["escape"]
    assert [t["start"] for t in tries] == ["prior", "alternative 1"]
    assert not tries[0]["consistent"] and tries[1]["consistent"]
    assert res.stats["camera_status"]["c2"]["status"] == "ok"


def _mirrored(scene: Scene, cid: str) -> Scene:
    """``scene`` with camera ``cid``'s images mirrored left-right: its depth still agrees with the
    others', its texture nowhere does (a swapped or miswired colour stream)."""
    frames = [
        Frame(
            t=f.t,
            depths=f.depths,
            images={c: (im[:, ::-1].copy() if c == cid else im) for c, im in f.images.items()},
        )
        for f in scene.frames
    ]
    return replace(scene, frames=frames)


def test_calibrate_exits_3_naming_an_inconsistent_camera(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene = _mirrored(small_rig(2, n=4, n_frames=1), "c2")
    write_scene(scene, tmp_path / "scene")
    code = main(["calibrate", str(tmp_path / "scene"), "--prior", "scene", "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "camera c2: inconsistent" in err and "would help" in err, err
    assert "camera c1: inconsistent" not in err and "camera c3: inconsistent" not in err, err
    assert (tmp_path / "c.json").is_file()  # the calibration is still written


def test_isolated_reference_is_named() -> None:
    ids = ["a", "b", "c", "d"]
    links = [(1, 2), (2, 3), (3, 1), (2, 1)]
    assert isolated_reference(links, 0, 4) in (1, 2, 3)
    assert isolated_reference([(0, 1), *links], 0, 4) is None
    assert isolated_reference([], 0, 4) is None  # nobody linked: no reference would do
    status = {"a": {"status": "reference"}, **{c: {"status": "unconstrained"} for c in ids[1:]}}
    out = verdict(status, None, ids, 0, links)
    assert "shares data with no other camera" in out["a"]["reason"]
    assert "choose camera" in out["a"]["help"]
    assert all("the reference camera a" in out[c]["reason"] for c in ids[1:])
    old = sys.stderr
    sys.stderr = buf = io.StringIO()
    try:
        code = _report_status({"camera_status": out, "failures": []})
    finally:
        sys.stderr = old
    assert code == 3
    text = buf.getvalue()
    assert "camera a: reference: the reference camera shares data with no other camera" in text
    assert text.count("unconstrained") == 3


def test_the_stream_publishes_a_verdict_on_every_version() -> None:
    """Every batch's record and the engine carry ``camera_status`` (an ``ok`` camera's published
    sigmas within the weak bounds at weak_published_sigmas); on a still rig no camera is
    inconsistent; a camera knocked 2 deg with change detection off (so the estimate keeps it where
    it was: a wrong pose for the new data, a wrong basin) is ``inconsistent`` on that batch, and
    no other camera."""
    opts = SyntheticOptions(n_cameras=4, n_frames=1, width=320, height=240, fx=262.5, seed=11)
    stream = SyntheticStream(opts, (Knock("c2", 2, rot_deg=2.0, trans_m=0.03, seed=1),))
    scene = stream.scene()
    ids = scene.camera_ids
    K = [c.K for c in scene.cameras]
    assert scene.priors is not None
    engine = Engine(ids, K, 0, [scene.priors[c] for c in ids], EngineOptions(detect=False))
    statuses = []
    try:
        for k in range(3):
            frame, _gt = stream.batch(k)
            batch = rig_batch(ids, K, 0, [frame.depths[c] for c in ids], [frame.images[c] for c in ids])
            rec = engine.add_batch(batch)
            assert set(rec.stats["camera_status"]) == set(ids)
            assert engine.camera_status == rec.stats["camera_status"]
            # an ``ok`` camera's published sigmas, times weak_published_sigmas, within the weak
            # bounds (as in the batch solve: status.published_status)
            est, solve = engine.estimate, engine.opt.solve
            assert est is not None
            for c, cid in enumerate(ids):
                if rec.stats["camera_status"][cid]["status"] == "ok":
                    rot, trans = est.sigmas(c)
                    k = solve.weak_published_sigmas
                    assert k * rot <= solve.weak_rot_deg and k * trans <= solve.weak_trans_m, (
                        cid,
                        rot,
                        trans,
                    )
            statuses.append({c: s["status"] for c, s in rec.stats["camera_status"].items()})
    finally:
        stream.close()
    for st in statuses[:2]:
        assert st["c0"] == "reference" and all(st[c] in ("ok", "weak") for c in ids[1:]), statuses
    assert statuses[2]["c2"] == "inconsistent", statuses
    assert [c for c in ids if statuses[2][c] == "inconsistent"] == ["c2"], statuses


def test_weakest_cut_and_its_reinforcement() -> None:
    """Two triangles of cameras tied by one weak pair: the weakest cut is that pair, and the best
    overlapping pair across it that was not chosen is added (both directions); a camera that
    overlaps nobody is no cut to reinforce."""
    tri = [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5)]
    cov = {}
    for i, j in tri:
        cov[(i, j)] = cov[(j, i)] = 0.6
    cov[(2, 3)] = cov[(3, 2)] = 0.05
    cov[(1, 4)] = cov[(4, 1)] = 0.3
    cov[(0, 5)] = 0.02
    chosen = {p for i, j in tri for p in ((i, j), (j, i))} | {(2, 3), (3, 2)}
    W = np.zeros((6, 6))
    for i, j in chosen:
        W[i, j] = W[j, i] = cov[(i, j)]
    cut, side = weakest_cut(W)
    assert cut == pytest.approx(0.05) and side in ({0, 1, 2}, {3, 4, 5})
    added = reinforce(chosen, cov, 6, min_overlap=0.03)
    assert sorted(added) == [(1, 4), (4, 1)]
    assert (0, 5) not in chosen  # below the overlap every pair needs
    lone = {p for i, j in tri[:3] for p in ((i, j), (j, i))}
    assert reinforce(lone, {p: 0.6 for p in lone}, 4, 0.03) == []  # camera 3 sees nobody


def test_pattern_check_flags_the_cameras_a_fixed_pattern_moves() -> None:
    """A forward bar of 8 with far walls (4-8 m) and each depth sensor's fixed pattern (0.3 %),
    the trust sweep's held-out seed 6071: the pattern's rigid part is registered alike by every
    pair (each pair's data agree with the solution, the images register), so the far cameras end
    0.5-0.6 deg / 22-27 mm off with nothing in the residuals or the images to say so. Solved again
    with each camera's depth-scale field, they move by more than the check's bounds: every camera
    beyond 0.5 deg / 20 mm is not ``ok``; without the check they would all be."""
    scene = small_rig(6071, n=8, kind="bar", n_frames=2, artefacts=("all",), prior_rot_deg=1.1,
                      prior_trans_m=0.05)  # fmt: skip
    priors = [scene.priors[c] for c in scene.camera_ids]
    batch = batch_from_scene(scene)
    gt = truth(scene)
    res = solve_batch(batch, priors)
    assert "pattern_check" in res.stats and res.stats["pattern_check"]["depth_pattern_max"] > 1e-3
    errs = [
        (rotation_error_deg(g, e), translation_error_mm(g, e)) for g, e in zip(gt, res.T_ref_cam, strict=True)
    ]
    wrong = [c for c in range(1, 8) if errs[c][0] > 0.5 or errs[c][1] > 20]
    assert wrong, errs  # the case this test is about
    status = res.stats["camera_status"]
    assert all(status[scene.camera_ids[c]]["status"] != "ok" for c in wrong), status
    plain = solve_batch(batch, priors, replace(SolveOptions(), pattern_check=False))
    assert all(plain.stats["camera_status"][scene.camera_ids[c]]["status"] == "ok" for c in wrong)


def _pattern_stream(pattern_check: bool, batches: int) -> tuple[Engine, list[Any], list[str]]:
    """The stream sweep's held-out rig 5019 (an outward ring of 6 with 100 deg lenses and every
    artefact, the sensors' fixed pattern among them), ``batches`` one-frame batches."""
    opts = SyntheticOptions(kind="outward", n_cameras=6, n_frames=1, width=320, height=240, fx=262.5,
                            seed=5019, artefacts=("all",), prior_rot_deg=1.1, prior_trans_m=0.05,
                            fov_deg=100.0)  # fmt: skip
    stream = SyntheticStream(opts)
    scene = stream.scene()
    assert scene.priors is not None
    ids = scene.camera_ids
    K = [c.K for c in scene.cameras]
    ref = ids.index(scene.reference)
    engine = Engine(ids, K, ref, [scene.priors[c] for c in ids],
                    EngineOptions(solve=SolveOptions(pattern_check=pattern_check)))  # fmt: skip
    records = []
    try:
        for k in range(batches):
            frame, _gt = stream.batch(k)
            depths, images = [frame.depths.get(c) for c in ids], [frame.images.get(c) for c in ids]
            batch = rig_batch(ids, K, ref, depths, images)
            records.append(engine.add_batch(batch))
    finally:
        stream.close()
    return engine, records, ids


def test_stream_keeps_the_bootstraps_pattern_check() -> None:
    """The stream's bootstrap runs the batch solve's pattern check: the cameras that solving with
    each depth-scale field moves beyond the bounds (on this rig the whole ring is turned by the
    pattern, two cameras 0.5 deg off, all of them ``ok`` by the images and the covariance) are
    ``weak`` on every version after it, with the pattern as the reason, and stay so in an engine
    rebuilt from the stored records; without the check the same cameras are ``ok``."""
    engine, records, ids = _pattern_stream(True, 3)
    found = records[0].stats["pattern_check"]
    assert found["depth_pattern_max"] > 1e-3
    opt = SolveOptions()
    flagged = {
        cid for cid, m in found["moved"].items()
        if m["rot_deg"] > opt.pattern_check_deg or m["trans_mm"] > 1000 * opt.pattern_check_m
    }  # fmt: skip
    assert flagged, found
    for rec in records:
        for cid in flagged:
            assert rec.stats["camera_status"][cid]["status"] != "ok", (rec.index, cid)
    plain, _, _ = _pattern_stream(False, 3)
    only = [cid for cid in flagged if plain.camera_status[cid]["status"] == "ok"]
    assert only, plain.camera_status  # what the check adds: cameras nothing else flags
    for cid in only:
        st = engine.camera_status[cid]
        assert st["status"] == "weak" and "fixed pattern" in st["reason"], st
    rebuilt = Engine.replay(ids, engine.K, engine.reference, engine.T_prior, records, engine.opt)
    assert {cid: rebuilt.camera_status[cid]["status"] for cid in flagged} == {
        cid: engine.camera_status[cid]["status"] for cid in flagged
    }
    # and the next verdict of each (no images' evidence): the check's weak cameras alike
    again, live = rebuilt._verdict({}), engine._verdict({})
    assert [again[cid]["reason"] for cid in only] == [live[cid]["reason"] for cid in only]


def test_a_rig_misregistered_throughout_is_solved_again_at_the_last_level() -> None:
    """An inward rig of 5 with 60 deg between cameras, one frame at 320x240 (the stream sweep's
    held-out rig 9124, its first batch): from priors 1.1 deg / 50 mm off the wide gate's
    associations carry the whole rig off together (cameras 1-5 deg / 140-260 mm), where the
    images see every pair misregistered and no camera alone to blame (every camera `weak`, exit
    0). Solved again from the start with the last level only, the images register the rig
    better: every camera is then right (within 0.2 deg / 8 mm) or named `unconstrained` (its
    overlap too small to place it)."""
    opts = SyntheticOptions(kind="inward", n_cameras=5, n_frames=1, width=320, height=240, fx=262.5,
                            seed=9124, prior_rot_deg=1.1, prior_trans_m=0.05, spacing_deg=60.0)  # fmt: skip
    stream = SyntheticStream(opts)
    try:
        scene = stream.scene()
        frame, gt = stream.batch(0)
    finally:
        stream.close()
    ids = scene.camera_ids
    batch = rig_batch(ids, [c.K for c in scene.cameras], ids.index(scene.reference),
                      [frame.depths.get(c) for c in ids], [frame.images.get(c) for c in ids])  # fmt: skip
    assert scene.priors is not None
    priors = [scene.priors[c] for c in ids]

    def errors(T: list[np.ndarray]) -> list[tuple[float, float]]:
        pairs = zip(ids, T, strict=True)
        return [(rotation_error_deg(gt[c], Tk), translation_error_mm(gt[c], Tk)) for c, Tk in pairs]

    plain = solve_batch(batch, priors, SolveOptions(fine_restart=False, pattern_check=False))
    off = [k for k, (r, t) in enumerate(errors(plain.T_ref_cam)) if r > 0.5 or t > 20]
    assert len(off) >= 3 and all(plain.stats["camera_status"][ids[k]]["status"] == "weak" for k in off)
    res = solve_batch(batch, priors, SolveOptions(pattern_check=False))
    restart = res.stats["fine_restart"]
    assert restart["taken"] and restart["rig_offset_px_after"] < restart["rig_offset_px_before"], restart
    for k, (r, t) in enumerate(errors(res.T_ref_cam)):
        st = res.stats["camera_status"][ids[k]]["status"]
        assert (r <= 0.2 and t <= 8) or st in ("unconstrained", "inconsistent"), (ids[k], r, t, st)
