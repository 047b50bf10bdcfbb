"""Property-based API tests: schemathesis against the live server's OpenAPI document.

Each run drives the real ``gmac serve`` (``tests.servers.Server``) through the schemathesis CLI
with every check (``--checks all``) except ``positive_data_acceptance``: that check expects every
schema-valid request to be accepted, which conflicts with a documented design decision (API.md,
``service/payload.py``): the schema states the shape, the service then checks the meaning and
answers 422 naming the field (at least 2 cameras, a pinhole ``K``, ``reference`` among the camera
ids, and multipart fields named ``image.<camera id>`` of the rig's size, which no JSON Schema can
express). Three runs, a bounded number of examples each, a fixed seed:

1. the rig-scoped routes with a real rig and batch id (``[parameters]`` in a config file), so the
   200 answers of every read are checked against their schemas; DELETE is left out (it would
   remove the rig the other operations need);
2. every operation with generated ids (404 paths, DELETE, random rig bodies);
3. a server with an API key, no key sent: every guarded route must answer its documented 401 (the
   document itself needs the key, so this run reads it from a file).
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from gmac_client import Client

from gmac_graph.synthetic.generator import SyntheticOptions, make_rig
from service.app import openapi_document
from tests.servers import GMAC, Server

pytestmark = [
    pytest.mark.skipif(
        importlib.util.find_spec("schemathesis") is None,
        reason="schemathesis is not installed (pip install -e '.[service,test]')",
    ),
    pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed"),
]

EXAMPLES = 25
SEED = 20261214
EXCLUDED_CHECKS = "positive_data_acceptance"


def schemathesis(
    url: str, cwd: Path, *extra: str, config: Path | None = None, schema: Path | None = None
) -> subprocess.CompletedProcess[str]:
    """``schemathesis run URL/openapi.json --checks all ...`` in a subprocess (its CLI is its most
    stable interface across versions)."""
    cmd = [sys.executable, "-m", "schemathesis.cli"]
    if config is not None:
        cmd += ["--config-file", str(config)]
    cmd += [
        "run",
        *([str(schema), "--url", url] if schema is not None else [f"{url}/openapi.json"]),
        "--checks",
        "all",
        "--exclude-checks",
        EXCLUDED_CHECKS,
        "--max-examples",
        str(EXAMPLES),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--request-timeout",
        "120",
        "--generation-database",
        "none",
        "--no-color",
        *extra,
    ]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=1200)


def assert_clean(run: subprocess.CompletedProcess[str]) -> None:
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-6000:]
    assert "FAILURES" not in out and "passed" in out, out[-6000:]


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    srv = Server(tmp_path / "data").start()
    yield srv
    srv.stop()


def rig_with_a_batch(url: str) -> tuple[str, str]:
    """A rig of 320x240 cameras with one batch folded in (so its calibration reads answer 200)."""
    scene = make_rig(SyntheticOptions(kind="bar", seed=3, n_frames=1, width=320, height=240, fx=262.5))
    cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]
    frame = scene.frames[0]
    with Client(url) as client:
        rig = client.create_rig(cameras=cams, reference=scene.reference)
        ack = client.submit_frames(
            rig.id,
            images={c: np.ascontiguousarray(frame.images[c][:, :, ::-1]) for c in scene.camera_ids},
            depths={c: frame.depths[c].astype(np.float32) for c in scene.camera_ids},
            t=0.0,
        )
        client.wait(rig.id, timeout=600)
    return rig.id, ack.batch_id


def test_schemathesis_finds_nothing(server: Server, tmp_path: Path) -> None:
    rig_id, batch_id = rig_with_a_batch(server.url)
    config = tmp_path / "schemathesis.toml"
    config.write_text(f'[parameters]\n"path.rig_id" = "{rig_id}"\n"path.batch_id" = "{batch_id}"\n')
    assert_clean(schemathesis(server.url, tmp_path, "--exclude-method", "DELETE", config=config))
    assert_clean(schemathesis(server.url, tmp_path))


def test_schemathesis_with_an_api_key_and_none_sent(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", api_key="s3cret").start()
    schema = tmp_path / "openapi.json"
    schema.write_text(json.dumps(openapi_document()))
    try:
        assert_clean(schemathesis(srv.url, tmp_path, schema=schema))
    finally:
        srv.stop()
