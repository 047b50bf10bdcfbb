"""``gmac demo`` end to end: the real service, both rigs, the tables, the report (its pictures
checked for content) and, with ``--keep-serving``, the live pages it printed, still up after the
report until the demo is interrupted."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import threading
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from gmac_graph.report.plotting import camera_color
from tests.servers import GMAC

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")
PNGS = ("rig_3d.png", "rig_top.png", "residuals.png", "reprojection.png", "pairs.png", "convergence.png")


def test_demo_runs_the_whole_path_and_keeps_serving(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    cmd = [str(GMAC), "demo", "--out", str(out), "--batches", "3", "--kind", "bar", "--keep-serving"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    serving = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("live pages at "):
                serving.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert serving.wait(timeout=1200), "".join(lines)[-3000:]
        text = "".join(lines)
        # the live pages the demo printed while its service ran answer after the report
        pages = re.findall(
            r"live page of (.+?): (http://127\.0\.0\.1:\d+/rigs/(\w+)/view)$", text, re.MULTILINE
        )
        assert [p[0] for p in pages] == ["TUM fr3/cabinet", "synthetic bar"]
        for _name, url, _rig_id in pages:
            r = httpx.get(url, timeout=120)
            assert r.status_code == 200 and "/view/static/view.js" in r.text
            state = httpx.get(url + "/state", timeout=120).json()
            assert state["rig"]["version"] >= 1 and all(c.get("frustum") for c in state["cameras"])
        index = httpx.get(re.search(r"^live pages at (\S+)", text, re.MULTILINE)[1], timeout=120)  # type: ignore[index]
        assert index.status_code == 200 and all(f"/rigs/{p[2]}/view" in index.text for p in pages)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=1200) == 0, proc.stderr.read()[-3000:] if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=120)
    text = "".join(lines)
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
        for png in PNGS:
            assert f'src="{png}"' in page
            img = cv2.imread(str(out / folder / png))
            assert img is not None and (img.min(axis=2) < 230).mean() > 0.01, png  # not blank
            if png.startswith("rig_"):  # every camera drawn in its colour
                for n in range(len(doc["cameras"])):
                    bgr = np.array(camera_color(n)[2::-1]) * 255
                    assert (np.abs(img.astype(float) - bgr).max(axis=2) < 40).sum() > 30, (folder, png, n)
        summary = json.loads((out / folder / "summary.json").read_text())
        assert summary["cameras"] == list(doc["cameras"]) and len(summary["pairs"]) == 30
    assert "synthetic/index.html" in (out / "index.html").read_text()
    # the synthetic rig ends within the core's accuracy (the truth is in the demo's own table)
    syn = [row for row in rows if row[0].startswith("c")]
    assert max(float(row[3]) for row in syn) <= 0.1 and max(float(row[4]) for row in syn) <= 5.0
    assert np.isfinite([float(x) for row in rows for x in row[1:]]).all()
