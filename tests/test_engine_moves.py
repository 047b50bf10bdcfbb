"""The stream follows every kind of move (issue 12): a small knock (the bar rig of seed 100 that
used to stay ``suspect`` for ever), a large one, the reference camera knocked, two cameras knocked
at once, a slow drift; a still rig with objects moving through the view raises nothing, batch
priors do not make the graph grow, and the marginals at the end of a stream match the errors
(a NEES check that fails when the sigmas are 3x too small).

One frame per batch; all but the named small-knock case render at 320x240 (fx scaled) to keep the
suite quick. Times are CPU seconds (``time.process_time``): the machine is shared."""

from __future__ import annotations

import time
from typing import Any

import gtsam
import numpy as np
import pytest

from gmac_graph.geometry import invert, rotation_error_deg, translation_error_mm
from gmac_graph.measure.planes import PairCheck
from gmac_graph.priors.features import FeaturesPrior
from gmac_graph.rig import PriorEstimate, rig_batch
from gmac_graph.solve.engine import Engine, EngineOptions
from gmac_graph.synthetic.generator import Knock, SyntheticOptions, SyntheticStream

SMALL = {"width": 320, "height": 240, "fx": 262.5}
CHI2_95_6DOF = 12.592
CHEAP_CPU_S = 0.5  # a batch without a re-solve (about 0.1 s here): far below an event batch


class Stream:
    """A synthetic stream fed through an engine; per batch the record, the CPU seconds, every
    camera's error (deg, mm) against the truth in force, and the truth itself."""

    def __init__(
        self,
        kind: str,
        n_batches: int,
        knocks: tuple[Knock, ...] = (),
        seed: int = 100,
        small: bool = True,
        artefacts: tuple[str, ...] = (),
        with_prior: bool = False,
        options: EngineOptions | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        size = SMALL if small else {}
        opts = SyntheticOptions(
            kind=kind, seed=seed, n_frames=1, artefacts=artefacts, **size, **(extra or {})
        )  # type: ignore[arg-type]
        stream = SyntheticStream(opts, knocks)
        scene = stream.scene()
        self.ids = scene.camera_ids
        self.K = [c.K for c in scene.cameras]
        assert scene.priors is not None
        self.engine = Engine(
            self.ids, self.K, 0, [scene.priors[c] for c in self.ids], options, FeaturesPrior().estimate
        )
        self.records = []
        self.cpu: list[float] = []
        self.errors: list[list[tuple[float, float]]] = []
        self.factor_counts: list[int] = []
        self.gt: dict[str, np.ndarray] = {}
        try:
            for k in range(n_batches):
                frame, self.gt = stream.batch(k)
                batch = rig_batch(
                    self.ids,
                    self.K,
                    0,
                    [frame.depths[c] for c in self.ids],
                    [frame.images[c] for c in self.ids],
                )
                prior = None
                if with_prior and k > 0:
                    prior = PriorEstimate(
                        [self.gt[c] for c in self.ids], [1.0] * len(self.ids), [0.05] * len(self.ids), True
                    )
                t0 = time.process_time()
                self.records.append(self.engine.add_batch(batch, prior=prior))
                self.cpu.append(time.process_time() - t0)
                est = self.engine.estimate
                assert est is not None
                self.errors.append(
                    [
                        (
                            rotation_error_deg(self.gt[c], est.T_ref_cam[i]),
                            translation_error_mm(self.gt[c], est.T_ref_cam[i]),
                        )
                        for i, c in enumerate(self.ids)
                    ]
                )
                self.factor_counts.append(self.engine.factor_count)
        finally:
            stream.close()

    def worst(self, k: int) -> tuple[float, float]:
        return max(e[0] for e in self.errors[k]), max(e[1] for e in self.errors[k])

    def moved(self) -> list[tuple[str, int]]:
        return [(e["camera"], int(e["batch"])) for e in self.engine.events if e["type"] == "camera_moved"]

    def nees(self, scale: float = 1.0) -> list[float]:
        """Each non-reference camera's 6-dof NEES at the end, its covariance times ``scale``."""
        est = self.engine.estimate
        assert est is not None
        out = []
        for i, c in enumerate(self.ids):
            if i == 0:
                continue
            e = np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(invert(est.T_ref_cam[i]) @ self.gt[c])))
            out.append(float(e @ np.linalg.solve(scale * est.cov[i], e)))
        return out


def assert_followed(s: Stream, cameras: set[str], at: int) -> None:
    """Every knocked camera flagged (a ``camera_moved`` event) within 2 batches of the knock, no
    other event, the rig back within the core's accuracy (that of the batch before the knock, or
    0.1 deg / 5 mm) within 3 batches and until the end, and no re-solve after the events."""
    moved = s.moved()
    assert {c for c, _ in moved} == cameras, moved
    assert all(at <= b <= at + 2 for _, b in moved), moved
    rot0, trans0 = s.worst(at - 1)
    for k in range(at + 3, len(s.errors)):
        rot, trans = s.worst(k)
        assert rot <= max(0.1, 1.5 * rot0) and trans <= max(5.0, 1.5 * trans0), (k, rot, trans, rot0, trans0)
    last_event = max(b for _, b in moved)
    for rec in s.records[last_event + 2 :]:
        assert "resolve" not in rec.stats and rec.stats["suspect"] == []
    cheap = [s.cpu[k] for k, rec in enumerate(s.records) if k > 0 and "resolve" not in rec.stats]
    assert cheap and max(cheap) <= CHEAP_CPU_S, cheap


def test_small_knock_is_confirmed_not_left_suspect():
    """Issue 12's case: bar rig, seed 100, c3 knocked 0.25 deg / 4 mm (full 640x480 frames)."""
    s = Stream("bar", 6, (Knock("c3", 2, 0.25, 0.004, seed=1),), small=False)
    assert_followed(s, {"c3"}, 2)
    assert s.engine.estimate.epochs == [0, 0, 0, 1, 0, 0]
    # the knocked camera itself is back: a quarter of a degree would show
    rot, trans = s.errors[-1][3]
    assert rot <= 0.06 and trans <= 2.5, (rot, trans)


def test_large_knock_is_followed():
    s = Stream("bar", 7, (Knock("c3", 3, 10.0, 0.20, seed=1),))
    assert_followed(s, {"c3"}, 3)


def test_reference_knock_is_followed():
    s = Stream("bar", 7, (Knock("c0", 3, 1.0, 0.02, seed=3),))
    assert_followed(s, {"c0"}, 3)
    est = s.engine.estimate
    assert est.epochs[0] == 1
    # the published covariances stay those of T_ref_cam: the reference held on its new variable
    # (which has only a weak prior), not the whole rig floating at the priors' 5 deg
    assert est.sigmas(0)[0] < 1e-3, est.sigmas(0)
    assert all(est.sigmas(i)[0] < 0.3 and est.sigmas(i)[1] < 0.015 for i in range(1, len(s.ids))), [
        est.sigmas(i) for i in range(len(s.ids))
    ]


def test_two_cameras_knocked_at_once_are_both_followed():
    s = Stream("bar", 7, (Knock("c2", 3, 1.0, 0.02, seed=4), Knock("c4", 3, 1.0, 0.02, seed=5)))
    assert_followed(s, {"c2", "c4"}, 3)


def test_slow_drift_is_tracked():
    """c3 drifts 0.02 deg and 0.3 mm per batch from batch 2 on (0.2 deg / 3 mm by the end): the
    summary forgets (a random walk at each merge), so the estimate follows within 5 batches of
    drift, and no camera stays suspect."""
    n = 12
    s = Stream("bar", n, tuple(Knock("c3", k, 0.02, 0.0003, seed=7) for k in range(2, n)))
    for k in range(2 + 5, n):
        rot, trans = s.errors[k][3]
        assert rot <= 5 * 0.02 and trans <= 5.0, (k, rot, trans)
    # tracked, not merely bounded: the last error is well below the accumulated drift
    assert s.errors[-1][3][0] < 0.5 * 0.02 * (n - 2)
    streak = 0
    for rec in s.records:
        streak = streak + 1 if "c3" in rec.stats["suspect"] else 0
        assert streak < s.engine.opt.max_suspect_batches


def test_the_bootstrap_refined_by_the_next_batches_is_no_move():
    """A still inward rig of 4 cameras 60 deg apart with the sensors' fixed pattern (the stream
    sweep's seed 9126): the one-frame bootstrap leaves the rig about 0.2 deg / 7 mm off at the
    reference, and the next batch's move test flags the reference. Its re-solve lies within the
    published uncertainty (the shift's chi-square against the published covariance about 6), so
    it is the bootstrap refined, not a move: no event, no new epoch (before, a camera_moved of c0
    at batch 1). A real knock within the first batches is still followed
    (test_small_knock_is_confirmed_not_left_suspect: 0.25 deg / 4 mm at batch 2)."""
    extra = {"n_cameras": 4, "spacing_deg": 60.0, "prior_rot_deg": 1.1, "prior_trans_m": 0.05}
    s = Stream("inward", 4, seed=9126, artefacts=("correlated",), extra=extra)
    verdicts = [
        (rec.index, cid, r["verdict"])
        for rec in s.records
        for cid, r in (rec.stats.get("resolve") or {}).items()
    ]
    assert ("c0" in [c for _k, c, _v in verdicts]) and all(v == "refined" for _k, _c, v in verdicts), verdicts
    assert s.engine.events == [] and s.engine.estimate.epochs == [0] * 4
    rot, trans = s.worst(len(s.errors) - 1)
    assert rot <= 0.3 and trans <= 10.0, (rot, trans)


@pytest.fixture(scope="module")
def still_streams() -> list[Stream]:
    """Still rigs with correlated depth error; every batch has fresh objects in new places (the
    synthetic stream draws them per frame), i.e. objects moving through the view."""
    return [Stream("inward", 10, seed=seed, artefacts=("correlated",)) for seed in (100, 101)]


def test_still_rigs_with_moving_objects_raise_no_event(still_streams):
    for s in still_streams:
        assert s.engine.events == []
        assert s.engine.estimate.epochs == [0] * 6
        # a camera that looks odd in a batch is decided within a bounded number of batches
        streak = [0] * 6
        for rec in s.records:
            streak = [x + 1 if s.ids[c] in rec.stats["suspect"] else 0 for c, x in enumerate(streak)]
            assert max(streak) < s.engine.opt.max_suspect_batches


def test_end_of_stream_nees_matches_the_errors(still_streams):
    """The 6-dof NEES of most cameras within its 95 % chi-square bound; with the covariances 9x
    smaller (sigmas 3x too small) most would not be: the check has teeth. Inward rigs at 320x240
    with correlated depth error (a per-camera scale pattern and noise correlated over pixels): the
    end-of-stream error is mostly systematic (0.1-0.2 deg / 4-11 mm), far above what iSAM2's
    marginals say (0.01 deg / 0.4 mm); the published covariance is the batch solve's model on
    the recent batches, whose tiles repeat from batch to batch (tests/test_uncertainty.py checks
    the other side)."""
    nees = np.concatenate([s.nees() for s in still_streams])
    within = float(np.mean(nees <= CHI2_95_6DOF))
    assert within >= 0.7, nees
    too_small = np.concatenate([s.nees(1.0 / 9.0) for s in still_streams])
    assert float(np.mean(too_small <= CHI2_95_6DOF)) < 0.7, too_small


def test_a_collapsed_association_is_evidence_of_a_move(still_streams):
    """A camera whose pairs' inlier shares fall below half their usual is flagged even where the
    move test sees nothing (too few of its points still associate to pull it anywhere)."""
    eng = still_streams[0].engine
    last = still_streams[0].records[-1].stats
    overlap = {}
    for name, ov in last["overlap"].items():
        i, j = (int(x) for x in name.split("-"))
        overlap[(i, j)] = overlap[(j, i)] = ov
    # camera c3's pairs: candidates, but few inliers; the others' pairs not associated at all but
    # as covisible as usual (no evidence either way)
    checks = {}
    for i in range(6):
        if i != 3:
            checks[(3, i)] = PairCheck(candidates=200, inliers=10, points=None, scale=float("nan"))
            checks[(i, 3)] = PairCheck(candidates=200, inliers=10, points=None, scale=float("nan"))
    flagged, tests, by_collapse = eng._flag(checks, eng._theta, overlap)
    assert flagged == [3] and by_collapse == {3}, (flagged, tests)
    # and with the usual shares nothing is flagged
    for p in checks:
        checks[p] = PairCheck(candidates=200, inliers=190, points=None, scale=float("nan"))
    flagged, _tests, by_collapse = eng._flag(checks, eng._theta, overlap)
    assert flagged == [] and by_collapse == set()


def test_batch_priors_do_not_grow_the_graph():
    s = Stream("bar", 8, with_prior=True)
    counts = s.factor_counts
    assert counts[4] == counts[-1], counts
    assert s.engine.events == []
