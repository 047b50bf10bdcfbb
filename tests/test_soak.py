"""The short form of ``benchmarks/soak.py`` (``make test``): 2 rigs x 8 batches from 2 concurrent SDK
clients, the real server killed with SIGKILL 3 times mid-stream (one of them right after a 202
that the client never receives) and restarted on the same data directory, a malformed request
after every batch (the kinds in turn). Same invariants as the full run: nothing acknowledged lost
or stored twice, every batch applied, no 5xx, every malformed request answered its 4xx,
calibrations finite and within the core's accuracy of the truth. The images are 320x240 (for
speed), so the bound is the core's 640x480 bound scaled by 2: 0.2 deg, 10 mm. Then 6 DELETE/POST
races, a second server start, a failed write, a crashing batch and a full disk, each answered as
documented."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import httpx
import pytest
from gmac_client import Client

from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream
from tests.servers import GMAC, Server

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")
SOAK = Path(__file__).resolve().parents[1] / "benchmarks" / "soak.py"


def load_soak() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gmac_soak", SOAK)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def test_soak_short_form(tmp_path: Path) -> None:
    soak = load_soak()
    cfg = soak.QUICK
    assert (cfg.rigs, cfg.batches, cfg.kills, cfg.width, cfg.height) == (2, 8, 3, 320, 240)
    result = soak.run_soak(cfg, tmp_path)
    report = soak.table(result)
    assert result.problems == [], report
    assert result.kills == 3, report
    assert result.acknowledged == result.stored == 16, report
    assert result.lost == 0 and result.duplicated == 0, report
    # the ack-lost kill: its batch's retry reached the restarted server and got the same id back
    assert len(result.dropped_acks) == 1 and result.ack_replays >= 1, report
    assert result.five_xx == 0 and not any(code >= 500 for code in result.statuses), report
    assert result.malformed and result.malformed_4xx == len(result.malformed), report
    # the races and faults after the stream
    assert sum(result.races.values()) == cfg.races == 6, report
    assert set(result.races) <= {(202, 204), (404, 204)}, report
    assert [name for name, _, _ in result.faults] == [
        "race rows",
        "race workers",
        "second server",
        "write failure",
        "crashing batch",
        "full disk",
    ], report
    assert all(ok for _, ok, _ in result.faults), report
    assert dict(result.documented_5xx) == {507: 1}, report
    assert all(expected == got for _, expected, got in result.malformed), report
    for rig in result.rigs:
        assert rig.applied == rig.acknowledged == 8 and rig.not_applied == 0 and rig.failed == 0, report
        assert rig.calib_batches == rig.calib_version == 8 and rig.history_ok and rig.finite, report
        assert rig.rot_deg <= 0.2 and rig.trans_mm <= 10.0, report


def test_every_malformed_kind_answers_its_4xx_and_stores_nothing(tmp_path: Path) -> None:
    """Each kind of malformed request of the soak once (the short form sends 16 of them), then the
    well-formed batch they were made from: only that one is stored."""
    soak = load_soak()
    cfg = soak.QUICK
    srv = Server(tmp_path / "data", env={"GMAC_MAX_REQUEST_BYTES": str(cfg.max_request_bytes)}).start()
    stream = SyntheticStream(
        SyntheticOptions(kind="bar", seed=7, n_frames=1, width=cfg.width, height=cfg.height, fx=cfg.fx)
    )
    try:
        scene = stream.scene()
        cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]
        result = soak.SoakResult(config=cfg)
        hub = soak.Hub(result)
        hub.set_server(srv)
        with Client(srv.url) as client, httpx.Client(transport=soak.FollowServer(hub), timeout=120) as http:
            rig = client.create_rig(cameras=cams, reference=scene.reference)
            feed = soak.RigFeed("rig", rig.id, stream, cams, 1)
            job = feed.take()
            assert job is not None
            _k, batch = job
            answers = {
                kind: soak.send_malformed(http, hub, kind, feed, batch, cfg) for kind in soak.MALFORMED
            }
            assert {k: v for k, v in answers.items() if v[0] != v[1]} == {}, answers
            assert result.five_xx == 0 and result.server_errors == []
            assert client.rig(rig.id).batches == 0
            assert client.submit_frames(rig.id, **batch).index == 0
            assert client.rig(rig.id).batches == 1
    finally:
        stream.close()
        srv.stop()
