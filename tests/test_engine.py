"""The incremental engine on synthetic streams: accuracy, shrinking marginals, no false events on a
still rig, a knocked camera detected and recovered, degenerate batches, bounded graph size, and an
engine rebuilt from stored records equal to the live one."""

from __future__ import annotations

import itertools

import gtsam
import numpy as np
import pytest

from gmac_graph.geometry import invert, rotation_error_deg, translation_error_mm
from gmac_graph.rig import rig_batch
from gmac_graph.solve.engine import Engine, EngineOptions
from gmac_graph.solve.records import BatchRecord, EngineError
from gmac_graph.synthetic.generator import Knock, SyntheticOptions, SyntheticStream

KNOCK_BATCH = 4
CHI2_95_6DOF = 12.592


def worst_error(gt: dict, T: list[np.ndarray], ids: list[str]) -> tuple[float, float]:
    rot = max(rotation_error_deg(gt[c], T[i]) for i, c in enumerate(ids))
    trans = max(translation_error_mm(gt[c], T[i]) for i, c in enumerate(ids))
    return rot, trans


class Run:
    """A stream fed through an engine, keeping what the tests look at."""

    def __init__(self, kind: str, n_batches: int, knocks: tuple[Knock, ...] = (), seed: int = 100) -> None:
        stream = SyntheticStream(SyntheticOptions(kind=kind, seed=seed, n_frames=1), knocks)
        scene = stream.scene()
        self.ids = scene.camera_ids
        self.K = [c.K for c in scene.cameras]
        assert scene.priors is not None
        self.T_prior = [scene.priors[c] for c in self.ids]
        self.engine = Engine(self.ids, self.K, 0, self.T_prior, EngineOptions())
        self.records: list[BatchRecord] = []
        self.errors: list[tuple[float, float]] = []
        self.sigmas: list[float] = []
        self.factor_counts: list[int] = []
        self.frames = []
        self.gt: dict = {}
        try:
            for k in range(n_batches):
                frame, gt = stream.batch(k)
                self.gt = gt
                self.frames.append(frame)
                rec = self.engine.add_batch(self.batch(frame.depths))
                self.records.append(rec)
                est = self.engine.estimate
                assert est is not None
                self.errors.append(worst_error(gt, est.T_ref_cam, self.ids))
                self.sigmas.append(max(est.sigmas(c)[1] for c in range(1, len(self.ids))))
                self.factor_counts.append(self.engine.factor_count)
        finally:
            stream.close()

    def batch(self, depths: dict):
        return rig_batch(self.ids, self.K, 0, [depths[c] for c in self.ids])


@pytest.fixture(scope="module")
def still():
    return Run("inward", 7)


@pytest.fixture(scope="module")
def knocked():
    return Run("bar", 8, (Knock("c3", KNOCK_BATCH, 2.0, 0.03, seed=1),))


def test_still_stream_is_accurate_and_raises_no_event(still):
    assert still.engine.events == []
    assert all(r.stats["events"] == [] and r.stats["suspect"] == [] for r in still.records)
    rot, trans = still.errors[-1]
    assert rot <= 0.1 and trans <= 5.0
    assert still.engine.estimate.version == 7
    assert still.engine.estimate.epochs == [0] * 6


def test_sigmas_shrink_as_batches_add_information_then_level_off(still):
    """The published sigmas (the batch solve's model on the rows of the last ``covariance_batches``
    batches) shrink while those batches fill, as the part of the error that does not repeat from
    batch to batch averages down, then level off: they do not shrink for ever (what repeats, the
    same sensors in the same scene, counts once however many batches see it)."""
    s = still.sigmas
    k = still.engine.opt.covariance_batches
    assert len(s) > k + 1
    assert s[k - 1] < 0.8 * s[0], s
    assert all(b <= 1.05 * a for a, b in itertools.pairwise(s[:k])), s
    assert min(s[k - 1 :]) > 0.7 * max(s[k - 1 :]), s


def test_history_is_summarized_so_the_graph_stays_bounded(still):
    # priors + the window's nonlinear batches + one summary: the same count once the window is full
    counts = still.factor_counts
    assert counts[3] == counts[-1], counts
    assert still.engine.opt.window == 2


def test_updates_after_the_bootstrap_are_cheap(still):
    """Not a timing test (those live in benchmarks/): the first batch runs the batch solve, later
    ones only associate and update, which should be far cheaper on any machine."""
    secs = still.engine.batch_seconds
    assert len(secs) == 7
    assert np.median(secs[1:]) < 0.25 * secs[0]


def test_knocked_camera_is_flagged_and_recovered(knocked):
    events = knocked.engine.events
    assert len(events) == 1, events
    ev = events[0]
    assert ev["type"] == "camera_moved" and ev["camera"] == "c3"
    assert KNOCK_BATCH <= ev["batch"] <= KNOCK_BATCH + 1
    assert knocked.engine.estimate.epochs == [0, 0, 0, 1, 0, 0]
    # back within the core's accuracy within 3 batches of the knock, and until the end
    for rot, trans in knocked.errors[KNOCK_BATCH + 2 :]:
        assert rot <= 0.1 and trans <= 5.0
    # before the knock the estimate was good too; the knock's ground truth differs by 2 deg
    assert knocked.errors[KNOCK_BATCH - 1][0] <= 0.1


def test_engine_rebuilt_from_record_files_matches_the_live_one(knocked, tmp_path):
    paths = []
    for rec in knocked.records:
        p = tmp_path / f"batch-{rec.index:06d}.npz"
        p.write_bytes(rec.to_bytes())
        paths.append(p)
    assert max(p.stat().st_size for p in paths) < 400_000  # compact: a few numbers per point
    loaded = [BatchRecord.from_bytes(p.read_bytes(), str(p)) for p in paths]
    rebuilt = Engine.replay(knocked.ids, knocked.K, 0, knocked.T_prior, loaded, EngineOptions())
    live, again = knocked.engine.estimate, rebuilt.estimate
    assert again.version == live.version and again.epochs == live.epochs
    for a, b in zip(live.T_ref_cam, again.T_ref_cam, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    for a, b in zip(live.cov, again.cov, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)
    assert rebuilt.events == knocked.engine.events
    # the rebuilt engine goes on like the live one: its next batch sees no change
    frame = knocked.frames[-1]
    rec = rebuilt.add_batch(knocked.batch(frame.depths))
    assert rec.stats["events"] == [] and rec.index == len(knocked.records)


def test_degenerate_batches_add_nothing_and_are_flagged(still):
    """A camera with no depth, or with an empty depth map, adds no factors, is listed as
    unconstrained, and its estimate does not drift; nothing is called a move."""
    eng = Engine.replay(still.ids, still.K, 0, still.T_prior, still.records, EngineOptions())
    before = eng.estimate
    depths = dict(still.frames[-1].depths)
    for blank in (None, np.zeros_like(depths["c2"])):
        d = dict(depths)
        d["c2"] = blank
        rec = eng.add_batch(still.batch(d))
        assert rec.stats["unconstrained"] == ["c2"]
        assert rec.stats["events"] == []
        assert "resolve" not in rec.stats  # no depth is no evidence of a move: nothing re-solved
        assert not np.any((rec.source == 2) | (rec.target == 2))
        after = eng.estimate
        # (it still moves by the summary relinearizing as the other cameras settle: well under 1 sigma)
        assert rotation_error_deg(before.T_ref_cam[2], after.T_ref_cam[2]) < 0.02
        assert translation_error_mm(before.T_ref_cam[2], after.T_ref_cam[2]) < 0.5
    # every camera blank: nothing at all, and the estimate stays put (to a sixth of a sigma or
    # less: the summary forgets a little at each merge, so the window's batches weigh more)
    prev = eng.estimate
    rec = eng.add_batch(still.batch(dict.fromkeys(still.ids)))
    assert rec.stats["points"] == 0 and sorted(rec.stats["unconstrained"]) == sorted(still.ids)
    for c, (a, b) in enumerate(zip(prev.T_ref_cam, eng.estimate.T_ref_cam, strict=True)):
        assert translation_error_mm(a, b) < max(0.05, 1000.0 / 6.0 * prev.sigmas(c)[1]), c


def test_bad_batches_and_records_are_refused(still):
    eng = Engine(still.ids, still.K, 0, still.T_prior)
    wrong = rig_batch(still.ids[::-1], still.K, 0, [None] * 6)
    with pytest.raises(EngineError, match="camera_ids"):
        eng.add_batch(wrong)
    with pytest.raises(EngineError, match=r"record\.index: expected 0, got 3"):
        eng.apply(still.records[3])
    with pytest.raises(EngineError, match="not a gmac-batch/2 file"):
        BatchRecord.from_bytes(b"not a zip", "x.npz")
    with pytest.raises(EngineError, match="cameras: expected at least 2"):
        Engine(still.ids[:1], still.K[:1], 0, still.T_prior[:1])
    with pytest.raises(EngineError, match="reference"):
        Engine(still.ids, still.K, 9, still.T_prior)


def end_nees(run: Run, scale: float = 1.0) -> list[float]:
    """Each non-reference camera's 6-dof NEES at the end of a stream (covariance times ``scale``)."""
    est = run.engine.estimate
    out = []
    for i, c in enumerate(run.ids):
        if i == 0:
            continue
        e = np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(invert(est.T_ref_cam[i]) @ run.gt[c])))
        out.append(float(e @ np.linalg.solve(scale * est.cov[i], e)))
    return out


def test_end_of_stream_marginals_are_not_optimistic(still, knocked):
    """The marginals at the end of a stream cover its errors: every camera's NEES within the 95 %
    chi-square bound (6 dof). (On these clean full-size frames the pairs' systematic errors make
    them conservative; tests/test_uncertainty.py checks both sides on correlated depth error.)"""
    nees = np.array(end_nees(still) + end_nees(knocked))
    assert np.all(nees <= CHI2_95_6DOF), nees


@pytest.mark.parametrize("seed", [6, 11])
def test_images_without_depth_pass_the_window_and_replay(seed: int) -> None:
    """Batches of colour images only bind no variable: once they leave the window their summary
    has no keys, and the engine must go on (it raised on an empty concatenation) and replay."""
    stream = SyntheticStream(
        SyntheticOptions(kind="bar", seed=seed, n_frames=1, width=160, height=120, fx=131.25)
    )
    try:
        scene = stream.scene()
        frames = [stream.batch(k)[0] for k in range(5)]
    finally:
        stream.close()
    ids, K = scene.camera_ids, [c.K for c in scene.cameras]
    opt = EngineOptions()
    eng = Engine(ids, K, 0, [np.eye(4)] * len(ids), opt)
    records = []
    for k, frame in enumerate(frames):
        batch = rig_batch(ids, K, 0, [None] * len(ids), [frame.images[c] for c in ids])
        records.append(eng.add_batch(batch, t=float(k)))
    assert eng.version == len(frames)
    assert len(frames) > opt.window + 1  # some batches were summarized
    again = Engine.replay(
        ids, K, 0, [np.eye(4)] * len(ids), [BatchRecord.from_bytes(r.to_bytes()) for r in records], opt
    )
    assert again.version == eng.version
    assert again.estimate is not None and eng.estimate is not None
    for a, b in zip(again.estimate.T_ref_cam, eng.estimate.T_ref_cam, strict=True):
        assert np.allclose(a, b, atol=1e-9)
