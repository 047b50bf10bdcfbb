"""The live pages: ``GET /`` lists the rigs, ``GET /rigs/{rig_id}/view`` shows one rig as it
calibrates (the rig in 3-D with its uncertainty, per-camera status, convergence and the events),
refreshed by polling ``/rigs/{rig_id}/view/state`` (answers 204 while nothing changed). The pages'
JavaScript and CSS are served from ``service/static/`` by the service itself (no CDN, no build).

The pages sit behind the same keys as the API. A browser cannot send ``X-API-Key``, so
:class:`BrowserKey` lets it carry the key as ``?key=`` once (the answer sets an HttpOnly,
SameSite=Strict cookie with it, and the page drops it from the address bar) and turns either into
the ``X-API-Key`` header the service's own key check reads. Without a key the pages answer 401
with a small form asking for it. The app includes :func:`view_router` and adds :class:`BrowserKey`
outermost.
"""

from __future__ import annotations

import hmac
import html
import io
import json
import math
import re
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, quote, unquote

import numpy as np
from fastapi import APIRouter, Request, Response
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from gmac_graph.io.scene import SceneError, calibration_from_json, json_safe
from gmac_graph.measure.lens import lens_name
from gmac_graph.report.history import (
    convergence_series,
    draw_convergence,
    draw_timeline,
    normalize_events,
    parse_history,
)
from gmac_graph.report.plotting import save
from gmac_graph.report.rig import (
    ELLIPSE_SIGMA,
    exaggeration,
    frustum,
    position_covariance,
    rig_poses,
    rig_size,
)
from gmac_graph.report.status import camera_status
from service.middleware import PAGE_CSP, SECURITY_HEADERS
from service.settings import Settings

STATIC = Path(__file__).resolve().parents[1] / "static"  # service/static
COOKIE = "gmac_key"
VIEW_PATH = re.compile(r"^/(?:$|view/|rigs/[^/]+/view(?:/|$))")
PAGE_PATH = re.compile(r"^/(?:$|rigs/[^/]+/view$)")
POLL_S = 1.0

PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<link rel="stylesheet" href="/view/static/view.css"></head>
<body data-rig="{rig}" data-poll="{poll}">
{body}
</body></html>
"""
RIG_BODY = """<header><a href="/">rigs</a> / <h1>{name}</h1> <span id="summary">loading...</span></header>
<main>
<section id="rig-3d"><h2>The rig in 3-D</h2><canvas id="rig" width="720" height="520"></canvas>
<p class="note" id="rig-note">Drag to turn, wheel to zoom.</p></section>
<section><h2>Cameras</h2><table id="cameras"><thead><tr><th>camera</th><th>status</th><th>weakest</th>
<th>1-sigma there</th><th>sigma rot (deg)</th><th>sigma trans (mm)</th><th>points</th><th>lens</th>
<th>depth gain</th></tr></thead>
<tbody></tbody></table></section>
<section><h2>Convergence</h2><img id="convergence" alt="convergence over the calibration versions">
<img id="timeline" alt="versions and events over the batches"></section>
<section><h2>Events</h2><table id="events"><thead><tr><th>batch</th><th>event</th><th>camera</th></tr>
</thead><tbody></tbody></table></section>
</main>
<script src="/view/static/view.js"></script>"""
ASK_KEY = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>GMAC: API key needed</title></head>
<body style="font-family: sans-serif; margin: 3em auto; max-width: 40em">
<h1>This service needs an API key</h1><p>{detail}</p>
<form method="get"><label>API key <input name="key" type="password" autofocus></label>
<button type="submit">Open</button></form></body></html>
"""


def _key_from(scope: Scope) -> tuple[str | None, bool]:
    """The key a browser sent (the ``key`` query parameter, else the cookie) and whether it came in
    the query."""
    query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    if query.get("key"):
        return query["key"][0], True
    for name, value in scope["headers"]:
        if name == b"cookie":
            morsel = SimpleCookie(value.decode("latin-1")).get(COOKIE)
            if morsel is not None and morsel.value:
                return unquote(morsel.value), False
    return None, False


class BrowserKey:
    """On the pages' paths: a key from ``?key=`` or the cookie becomes the ``X-API-Key`` header
    (when the request has none); a page that answers 401 answers the key form instead; a page
    opened with ``?key=`` that answers 200 sets the cookie. Every answer on these paths (pages,
    their data, static files, the key form) carries the security headers and the pages' CSP."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not VIEW_PATH.match(scope["path"]):
            await self.app(scope, receive, send)
            return
        raw_send = send

        async def secured(message: Message) -> None:  # the security headers the answer lacks
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {name.lower() for name, _ in headers}
                wanted = [(b"content-security-policy", PAGE_CSP), *SECURITY_HEADERS]
                headers += [(name, value) for name, value in wanted if name not in names]
                message = {**message, "headers": headers}
            await raw_send(message)

        send = secured
        key, in_query = _key_from(scope)
        if key and not any(name == b"x-api-key" for name, _ in scope["headers"]):
            scope = {**scope, "headers": [*scope["headers"], (b"x-api-key", key.encode("latin-1"))]}
        page, refused = bool(PAGE_PATH.match(scope["path"])), False

        async def answer(message: Message) -> None:
            nonlocal refused
            if message["type"] == "http.response.start" and page and message["status"] == 401:
                refused = True
                why = (
                    "the key given is wrong" if key else "open this page with ?key=YOUR_KEY or enter it here"
                )
                await HTMLResponse(ASK_KEY.format(detail=html.escape(why)), status_code=401)(
                    scope, receive, send
                )
                return
            if refused:
                return
            if message["type"] == "http.response.start" and in_query and key and message["status"] == 200:
                cookie = f"{COOKIE}={quote(key)}; Path=/; HttpOnly; SameSite=Strict"
                message = {**message, "headers": [*message["headers"], (b"set-cookie", cookie.encode())]}
            await send(message)

        await self.app(scope, receive, answer)


def _tenant(request: Request, settings: Settings) -> str | None:
    """Whose rigs the caller sees: the principal's scope where the service's key check set one
    (None: every rig); without that check, the settings' one key is compared here."""
    principal = request.scope.get("gmac.principal")
    if principal is not None:
        scope = getattr(principal, "scope", None)
        return scope if isinstance(scope, str) else None
    given = request.headers.get("x-api-key", "").encode()
    if settings.api_key and not hmac.compare_digest(given, settings.api_key.encode()):
        raise PermissionError("X-API-Key: missing or wrong (this service needs an API key)")
    return None


def _rig(request: Request, settings: Settings, rig_id: str) -> dict[str, Any]:
    tenant = _tenant(request, settings)
    rig: dict[str, Any] | None = request.app.state.store.rig(rig_id, *([tenant] if tenant else []))
    if rig is None:
        raise LookupError(f"rig {rig_id!r}: unknown rig id")
    return rig


def stamp(rig: dict[str, Any], n_events: int) -> str:
    """What the page has seen: changes when a batch is acknowledged, applied or fails, a version
    is made, or an event happens."""
    keys = ("version", "batches", "applied", "failed")
    return "-".join(str(rig.get(k, 0)) for k in keys) + f"-{n_events}"


def rig_state(
    rig: dict[str, Any], doc: dict[str, Any] | None, events: list[dict[str, Any]]
) -> dict[str, Any]:
    """The page's data: the rig's counts and, once calibrated, per camera its centre, frustum
    corners and 2-sigma position ellipsoid (semi-axis vectors, scaled by ``exaggeration`` when too
    small to see) in the reference camera's frame (OpenCV axes, metres), and its status."""
    config = {c["id"]: c for c in rig["cameras"]}
    out: dict[str, Any] = {
        "rig": {
            k: rig.get(k) for k in ("id", "name", "reference", "batches", "applied", "failed", "version")
        },
        "events": normalize_events(events),
        "cameras": [{"id": c} for c in config],
    }
    out["rig"]["queued"] = rig.get(
        "queued", rig.get("batches", 0) - rig.get("applied", 0) - rig.get("failed", 0)
    )
    if doc is None:
        return out
    calib = calibration_from_json(doc)
    poses = rig_poses(calib)
    size = rig_size(np.array([T[:3, 3] for T in poses.values()]))
    covs = {c: position_covariance(calib.cameras[c].cov, T) for c, T in poses.items()}
    majors = [
        ELLIPSE_SIGMA * math.sqrt(max(np.linalg.eigvalsh(S).max(), 0.0))
        for S in covs.values()
        if S is not None
    ]
    gain = exaggeration(max(majors, default=0.0), 8 * size)
    status = camera_status(calib) or {}
    cams = []
    for cid, T in poses.items():
        cam, est, S = config.get(cid, {}), calib.cameras[cid], covs[cid]
        F = frustum(T, cam.get("K"), cam.get("width", 2), cam.get("height", 2), size)
        ellipsoid = None
        if S is not None:
            ev, V = np.linalg.eigh(S)
            ellipsoid = (V * ELLIPSE_SIGMA * gain * np.sqrt(np.clip(ev, 0.0, None))).T.tolist()
        sigma_trans = est.sigma_trans_m * 1000.0
        cams.append(
            {
                "id": cid,
                "centre": T[:3, 3].tolist(),
                "frustum": F.tolist(),
                "ellipsoid": ellipsoid,
                "sigma_rot_deg": est.sigma_rot_deg if math.isfinite(est.sigma_rot_deg) else None,
                "sigma_trans_mm": sigma_trans if math.isfinite(sigma_trans) else None,
                "status": status.get(cid),
                "lens": lens_name(cam.get("dist"), cam.get("dist_model")),
                "depth_gain": est.depth_gain,
            }
        )
    return out | {"cameras": cams, "exaggeration": gain, "size": size, "has_status": bool(status)}


def _plot(request: Request, rig_id: str, name: str, rig: dict[str, Any]) -> bytes:
    """convergence.png or timeline.png of the rig's history as it is now."""
    store = request.app.state.store
    history = parse_history(store.history(rig_id))
    ids = [c["id"] for c in rig["cameras"]]
    if name == "timeline":
        fig = draw_timeline(history, normalize_events(store.events(rig_id)), ids)
    else:
        fig = draw_convergence(convergence_series(history, rig["reference"]), ids)
    buf = io.BytesIO()
    save(fig, buf)
    return buf.getvalue()


def view_router(settings: Settings) -> APIRouter:
    """The pages' routes (the key is checked by the service, or here without its check)."""
    router = APIRouter(include_in_schema=False)

    def refused(exc: Exception) -> JSONResponse:
        status = 401 if isinstance(exc, PermissionError) else 404
        return JSONResponse({"detail": str(exc).strip("'\"")}, status_code=status)

    @router.get("/", response_class=HTMLResponse)
    def index(request: Request) -> Response:
        try:
            tenant = _tenant(request, settings)
        except PermissionError as exc:
            return refused(exc)
        rigs = request.app.state.store.rigs(*([tenant] if tenant else []))
        rows = "".join(
            f'<tr><td><a href="/rigs/{quote(r["id"])}/view">{html.escape(r.get("name") or r["id"])}</a></td>'
            f"<td>{len(r['cameras'])}</td><td>{r.get('applied', 0)} / {r.get('batches', 0)}</td>"
            f"<td>{r.get('version', 0)}</td></tr>"
            for r in rigs
        )
        table = "<table><tr><th>rig</th><th>cameras</th><th>batches applied</th><th>version</th></tr>"
        body = f"<h1>GMAC rigs</h1>{table}{rows}</table>" if rigs else "<h1>GMAC rigs</h1><p>No rig yet.</p>"
        return HTMLResponse(PAGE.format(title="GMAC rigs", rig="", poll=POLL_S, body=body))

    @router.get("/rigs/{rig_id}/view", response_class=HTMLResponse)
    def rig_page(rig_id: str, request: Request) -> Response:
        try:
            rig = _rig(request, settings, rig_id)
        except (PermissionError, LookupError) as exc:
            return refused(exc)
        name = html.escape(rig.get("name") or rig_id)
        body = RIG_BODY.format(name=name)
        return HTMLResponse(
            PAGE.format(title=f"GMAC: {name}", rig=html.escape(rig_id), poll=POLL_S, body=body)
        )

    @router.get("/rigs/{rig_id}/view/state")
    def state(rig_id: str, request: Request, since: str = "") -> Response:
        try:
            rig = _rig(request, settings, rig_id)
        except (PermissionError, LookupError) as exc:
            return refused(exc)
        store = request.app.state.store
        events = store.events(rig_id)
        now = stamp(rig, len(events))
        if since == now:
            return Response(status_code=204)
        try:
            data = rig_state(rig, store.calibration(rig_id), events)
        except SceneError as exc:
            return JSONResponse({"detail": str(exc)}, status_code=500)
        body = json.dumps(json_safe(data | {"stamp": now}), allow_nan=False)  # NaN: null
        return Response(body, media_type="application/json")

    @router.get("/rigs/{rig_id}/view/{name}.png")
    def plot(rig_id: str, name: str, request: Request) -> Response:
        try:
            rig = _rig(request, settings, rig_id)
        except (PermissionError, LookupError) as exc:
            return refused(exc)
        if name not in ("convergence", "timeline"):
            return JSONResponse({"detail": f"{name}.png: expected convergence.png or timeline.png"}, 404)
        return Response(
            _plot(request, rig_id, name, rig), media_type="image/png", headers={"Cache-Control": "no-store"}
        )

    @router.get("/view/static/{name}")
    def static(name: str, request: Request) -> Response:
        try:
            _tenant(request, settings)
        except PermissionError as exc:
            return refused(exc)
        path = STATIC / name
        if "/" in name or name.startswith(".") or not path.is_file():
            return JSONResponse({"detail": f"{name}: no such file"}, 404)
        return FileResponse(path)

    return router
