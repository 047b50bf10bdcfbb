"""The live rig page in a real browser: Debian's headless Chromium driven by Playwright against the
real server (``gmac serve`` under uvicorn on 127.0.0.1, with an API key). The page loads with the
key, shows every camera of a calibrated rig (in its table and drawn on the 3-D canvas), updates
after a new batch without a reload, and refuses without the key. Each test keeps a screenshot in
its temporary folder."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import pytest
from gmac_client import Client

from gmac_graph.synthetic.generator import SyntheticOptions, make_rig
from tests.servers import GMAC, Server

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
KEY = "view-test/key+1="  # characters that need quoting in a URL and a cookie
COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728"]  # tab10, as view.js draws the cameras

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed (the test extra)")
pytestmark = [
    pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed"),
    pytest.mark.skipif(
        not CHROMIUM.is_file(), reason=f"{CHROMIUM} absent (make test installs Debian chromium)"
    ),
]


def frames(scene: Any, k: int) -> dict[str, Any]:
    f = scene.frames[k]
    return {
        "images": {c: np.ascontiguousarray(f.images[c][:, :, ::-1]) for c in scene.camera_ids},
        "depths": {c: f.depths[c].astype(np.float32) for c in scene.camera_ids},
        "t": float(k),
    }


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The real server with a key and a 4-camera rig calibrated from its first batch."""
    scene = make_rig(
        SyntheticOptions(kind="bar", n_cameras=4, n_frames=2, width=320, height=240, fx=262.5, seed=3)
    )
    srv = Server(tmp_path_factory.mktemp("view") / "data", api_key=KEY).start()
    try:
        with Client(srv.url, api_key=KEY, timeout=60.0) as client:
            cams = [
                {"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras
            ]
            created = client.create_rig(cameras=cams, reference=scene.reference, name="bar rig")
            client.submit_frames(created.id, **frames(scene, 0))
            client.wait(created.id, timeout=600)
            yield {"server": srv, "client": client, "id": created.id, "scene": scene}
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=FLAGS)
        yield b
        b.close()


@pytest.fixture
def page(browser: Any, tmp_path: Path) -> Iterator[Any]:
    """A fresh browser context (no cookie); its screenshot goes to the test's folder at the end."""
    context = browser.new_context(viewport={"width": 1280, "height": 1000})
    pg = context.new_page()
    refused: list[str] = []  # what the pages' Content-Security-Policy blocked (nothing may be)
    pg.on("console", lambda m: refused.append(m.text) if "Content Security Policy" in m.text else None)
    yield pg
    pg.screenshot(path=str(tmp_path / "page.png"), full_page=True)
    assert (tmp_path / "page.png").stat().st_size > 5000
    context.close()
    assert not refused, refused


def wait_js(page: Any, expression: str, timeout: float) -> None:
    """Poll a JavaScript expression until it is true (``page.wait_for_function`` compiles its
    predicate with eval, which the pages' CSP forbids; ``evaluate`` is not subject to it)."""
    deadline = time.monotonic() + timeout
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            raise AssertionError(f"{expression}: not true within {timeout:.0f} s")
        time.sleep(0.1)


def open_view(page: Any, rig: dict[str, Any], version: int) -> Any:
    response = page.goto(f"{rig['server'].url}/rigs/{rig['id']}/view?key={quote(KEY, safe='')}")
    assert response.status == 200
    wait_js(page, f"document.body.dataset.version === '{version}'", 300)
    return response


def canvas_pixels(page: Any, color: str) -> int:
    """Pixels of the 3-D canvas within 40 of ``color`` in every channel."""
    return int(
        page.evaluate(
            """(hex) => {
                const c = document.getElementById('rig');
                const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                const want = [1, 3, 5].map((i) => parseInt(hex.slice(i, i + 2), 16));
                let n = 0;
                for (let i = 0; i < d.length; i += 4)
                    if (d[i + 3] > 0 && want.every((v, k) => Math.abs(d[i + k] - v) < 40)) n++;
                return n;
            }""",
            color,
        )
    )


def test_page_loads_with_the_key_and_shows_every_camera(page: Any, rig: dict[str, Any]) -> None:
    open_view(page, rig, 1)
    scene = rig["scene"]
    rows = page.locator("#cameras tbody tr")
    assert [rows.nth(k).get_attribute("data-camera") for k in range(rows.count())] == scene.camera_ids
    assert "(reference)" in rows.nth(0).inner_text()
    assert "key=" not in page.url  # the key left the address bar; a cookie carries it
    assert "version 1" in page.inner_text("#summary") and "1 of 1 batches applied" in page.inner_text(
        "#summary"
    )
    # every camera is drawn on the canvas in its colour, and no fifth camera's
    for n in range(4):
        assert canvas_pixels(page, COLORS[n]) > 50, n
    assert canvas_pixels(page, "#9467bd") == 0
    # the convergence plot came from the service and decoded
    wait_js(page, "document.getElementById('convergence').naturalWidth > 300", 300)
    # the canvas turns when dragged (the drawing changes)
    before = page.evaluate("document.getElementById('rig').toDataURL()")
    box = page.locator("#rig").bounding_box()
    page.mouse.move(box["x"] + 200, box["y"] + 200)
    page.mouse.down()
    page.mouse.move(box["x"] + 320, box["y"] + 240, steps=5)
    page.mouse.up()
    assert page.evaluate("document.getElementById('rig').toDataURL()") != before


def test_page_updates_after_a_new_batch(page: Any, rig: dict[str, Any]) -> None:
    open_view(page, rig, 1)
    first = page.evaluate("document.getElementById('convergence').src")
    rig["client"].submit_frames(rig["id"], **frames(rig["scene"], 1))
    # no reload: the page's polling picks up the new version
    wait_js(page, "document.body.dataset.version === '2'", 600)
    assert "version 2" in page.inner_text("#summary") and "2 of 2 batches applied" in page.inner_text(
        "#summary"
    )
    assert page.evaluate("document.getElementById('convergence').src") != first
    wait_js(page, "document.getElementById('convergence').complete", 300)
    assert page.locator("#cameras tbody tr").count() == 4


def test_page_refuses_without_the_key(page: Any, rig: dict[str, Any]) -> None:
    url = f"{rig['server'].url}/rigs/{rig['id']}/view"
    response = page.goto(url)
    assert response.status == 401
    assert page.locator("#cameras").count() == 0 and page.locator("input[name=key]").count() == 1
    assert "needs an API key" in page.inner_text("h1")
    assert page.goto(url + "?key=wrong").status == 401
    # nor does its data answer without the key
    assert page.request.get(url + "/state").status == 401
    # the form takes the key and opens the page
    page.fill("input[name=key]", KEY)
    with page.expect_navigation():
        page.click("button[type=submit]")
    wait_js(page, "Number(document.body.dataset.version) >= 1", 300)
    assert page.locator("#cameras tbody tr").count() == 4


def test_index_lists_the_rig_and_links_its_page(page: Any, rig: dict[str, Any]) -> None:
    assert page.goto(f"{rig['server'].url}/").status == 401
    assert page.goto(f"{rig['server'].url}/?key={quote(KEY, safe='')}").status == 200
    link = page.locator(f"a[href='/rigs/{rig['id']}/view']")
    assert link.inner_text() == "bar rig"
    link.click()  # the cookie set by the index carries the key on
    wait_js(page, "Number(document.body.dataset.version) >= 1", 300)
    assert page.locator("#cameras tbody tr").count() == 4
