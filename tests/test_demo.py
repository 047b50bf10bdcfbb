"""``gmac demo`` end to end: the real service, both rigs, the tables and the report."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.servers import GMAC

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")


def test_demo_runs_the_whole_path(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = subprocess.run(
        [str(GMAC), "demo", "--out", str(out), "--batches", "3", "--kind", "bar"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    text = r.stdout
    assert "prior: 'features', the embedded default" in text
    assert "TUM fr3/cabinet seg_a: prior 'features'" in text and "synthetic bar rig: prior 'features'" in text
    # one row per non-reference camera, numbers in every column
    rows = re.findall(r"^  (c\d|f\d{4})\s+([-\d.]+)\s+([-\d.]+)\s+([-\d.]+)\s+([-\d.]+)", text, re.MULTILINE)
    assert len(rows) == 5 + 5
    for folder, n_versions in (("tum", 1), ("synthetic", 3)):
        doc = json.loads((out / folder / "calibration.json").read_text())
        assert doc["format"] == "gmac-calibration/1" and doc["version"] == n_versions
        assert len(json.loads((out / folder / "history.json").read_text())) == n_versions
        page = (out / folder / "index.html").read_text()
        for png in ("rig_3d.png", "rig_top.png", "residuals.png", "reprojection.png", "convergence.png"):
            assert png in page
            img = cv2.imread(str(out / folder / png))
            assert img is not None and img.std() > 0
    assert "synthetic/index.html" in (out / "index.html").read_text()
    # the synthetic rig ends within the core's accuracy (the truth is in the demo's own table)
    syn = [row for row in rows if row[0].startswith("c")]
    assert max(float(row[3]) for row in syn) <= 0.1 and max(float(row[4]) for row in syn) <= 5.0
    assert np.isfinite([float(x) for row in rows for x in row[1:]]).all()
