"""Soak and fault run of the service: concurrent clients, kill -9 of the server, malformed requests.

    python benchmarks/soak.py [--rigs 3] [--batches 40] [--kills 12] [--clients 3] [--malformed-every 5]
                              [--width 640 --height 480] [--seed 0] [--quick]

What it does:

* ``--rigs`` synthetic rigs (``gmac_graph.synthetic.generator``, kinds ``bar`` and ``outward`` in turn, a
  different seed each), each to receive ``--batches`` distinct frames;
* ``--clients`` threads, each feeding its rig(s) through the SDK (``gmac_client.Client`` with
  generous ``retries``: connection failures and 429 are retried with the batch's idempotency key);
* the real ``gmac serve`` (``service.launcher.Server``) killed with SIGKILL ``--kills`` times at random
  points of the stream (after a random number of acknowledgements, plus a random delay of up to
  0.5 s, so kills land mid-upload and mid-solve) and restarted on the SAME data directory. Every
  start gets a new port; every client's ``httpx`` transport sends each request, retries included,
  to the live server's port, so the SDK's own retry (same idempotency key) of a batch whose 202 was
  lost to a kill reaches the new server. Every other kill is an *ack-lost* kill: the transport
  swallows the next 202 (the batch is committed, the client never hears of it, as when the server
  dies while answering), the server is killed and restarted, then the SDK sees a dropped
  connection and retries: the new server must answer the same ``batch_id`` and store nothing new;
* after every ``--malformed-every`` batches a client sends one malformed request (raw ``httpx``: bad
  meta JSON, truncated or corrupt PNG, wrong image size, oversize body, unknown rig, unknown camera
  file, missing image, not multipart, truncated multipart, NaN depth, ...) whose answer must be
  the expected 4xx (one arriving while the server is down is sent again once it is up).

After the stream is verified, on rigs of their own (``--races``, ``--no-faults``):

* DELETE of a rig 0-120 ms after a POST to it starts, ``--races`` times (default 100): the POST must
  answer 202 or 404 and the DELETE 204, never a 5xx, and no batch row may outlive its rig (nor a
  worker keep being started for it);
* a second ``gmac serve`` on the live data directory must refuse to start;
* a failed write: the rig's records folder is replaced by a file, so the worker cannot write the
  batch's record; the batch must stay queued with the error shown, then be applied once the folder
  is back;
* a crashing batch: the rig's record is truncated after its idle worker exited, so every worker
  that rebuilds the engine fails; the next batch must be ``failed`` with the error within 3 attempts
  (API, a ``batch_failed`` event, ``gmac_worker_crashes_total``) and the SDK's ``wait`` must say so;
* a full disk: a second server whose files may not exceed 512 KiB (``RLIMIT_FSIZE``) must answer a
  bigger upload 507 with a JSON detail and store nothing (the one documented 5xx).

The p99 of the acknowledgements (202) and of the reads (GET 200) the clients saw is reported.

Every acknowledged batch (202) is counted by ``batch_id`` on the client side and every status code
of every response is recorded (a refused connection while the server is down is not a response).
At the end, for every rig: ``GET /rigs/{id}`` ``batches``/``applied`` and the calibration's
``stats.batches`` and ``version`` must equal the number of distinct acknowledged batches (0 lost,
0 duplicated), every batch must be ``applied``, the history must hold versions 1..n, and the
calibration must be finite and within the core's accuracy of the ground truth: <= 0.1 deg and
<= 5 mm at 640x480, scaled by 640/width for smaller images (``--quick``: 320x240, 0.2 deg, 10 mm).
No response may be 5xx. Exit status 0 when every invariant holds, 1 otherwise.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io
import json
import math
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
from gmac_client import Client, GmacError
from gmac_client.encoding import encode_batch

from gmac_graph.geometry import rotation_error_deg, translation_error_mm
from gmac_graph.synthetic.generator import SyntheticOptions, SyntheticStream

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for service
from service.launcher import Server

KINDS = ("bar", "outward")
CORE_ROT_DEG = 0.1  # the core's accuracy at 640x480
CORE_TRANS_MM = 5.0


@dataclass(frozen=True)
class SoakConfig:
    """What :func:`run_soak` does (see the module docstring)."""

    rigs: int = 3
    batches: int = 40
    kills: int = 12
    clients: int = 3
    malformed_every: int = 5
    width: int = 640
    height: int = 480
    seed: int = 0
    retries: int = 200
    max_request_bytes: int = 32 * 1024 * 1024
    wait_timeout_s: float = 900.0
    races: int = 100  # DELETE racing POST, on rigs of their own
    faults: bool = True  # a failed write, a crashing batch, a second server, a full disk
    worker_idle_s: float = 3.0  # idle workers exit (and come back) during the run
    storms: int = 0  # restart storms among the kills: 3 kills back to back while workers start
    slow_clients: int = 0  # raw sockets that trickle a body or never finish their headers
    slow_cap_s: float = 120.0  # a slow client still held this long counts as never cut off
    disk_fulls: int = 0  # full-disk episodes mid-stream (the data directory on a tmpfs: needs root)
    disk_full_s: float = 6.0  # how long each episode keeps the disk full
    tmpfs_mb: int = 512
    fault_margin_s: float = 2.0  # acks this close to a kill or a full disk are in its window

    @property
    def fx(self) -> float:
        return 525.0 * self.width / 640.0

    @property
    def rot_bound_deg(self) -> float:
        return CORE_ROT_DEG * max(1.0, 640.0 / self.width)

    @property
    def trans_bound_mm(self) -> float:
        return CORE_TRANS_MM * max(1.0, 640.0 / self.width)


#: The short form (tests/test_soak.py): a malformed request after every batch, so all kinds are sent.
QUICK = SoakConfig(
    rigs=2,
    batches=8,
    kills=3,
    clients=2,
    malformed_every=1,
    width=320,
    height=240,
    max_request_bytes=8 * 1024 * 1024,
    races=6,
)


@dataclass
class RigResult:
    """The end state of one rig against what its clients were told."""

    name: str
    rig_id: str
    acknowledged: int
    stored: int
    applied: int
    failed: int
    lost: int
    calib_batches: int | None
    calib_version: int | None
    history_ok: bool
    not_applied: int
    finite: bool
    rot_deg: float
    trans_mm: float


@dataclass
class SoakResult:
    """Everything the run saw; :attr:`problems` lists every broken invariant (empty: success)."""

    config: SoakConfig
    kills: int = 0
    restarts_s: list[float] = field(default_factory=list)
    statuses: collections.Counter[int] = field(default_factory=collections.Counter)
    server_errors: list[str] = field(default_factory=list)
    connection_failures: int = 0
    malformed: list[tuple[str, int, int]] = field(default_factory=list)  # (kind, expected, got)
    dropped_acks: list[str] = field(default_factory=list)  # batch ids whose 202 was swallowed
    ack_replays: int = 0  # 202 answers naming a batch id already answered (idempotent retries)
    client_errors: list[str] = field(default_factory=list)
    rigs: list[RigResult] = field(default_factory=list)
    rig_acks: dict[str, set[str]] = field(default_factory=dict)  # rig name -> acknowledged batch ids
    wall_s: float = 0.0
    latencies: dict[str, list[float]] = field(default_factory=lambda: {"ack": [], "read": []})
    races: collections.Counter[tuple[int, int]] = field(default_factory=collections.Counter)
    faults: list[tuple[str, bool, str]] = field(default_factory=list)  # (fault, as documented, what)
    documented_5xx: collections.Counter[int] = field(default_factory=collections.Counter)
    acks_at: list[tuple[float, float]] = field(default_factory=list)  # (start, end) of each 202
    windows: list[tuple[str, float, float]] = field(default_factory=list)  # (fault, start, end)
    full_refusals: int = 0  # uploads answered 507 inside a full-disk window (then sent again)
    episodes: list[dict[str, Any]] = field(default_factory=list)  # each full-disk episode
    slow: list[tuple[str, str, float]] = field(default_factory=list)  # (kind, outcome, seconds)

    def p99_ack_outside_ms(self) -> tuple[float, int]:
        """The p99 of the acknowledgements that overlap no fault window, and how many there were."""
        margin = self.config.fault_margin_s
        spans = [(a - margin, b + margin) for _, a, b in self.windows]
        calm = [e - s for s, e in self.acks_at if not any(s < b and e > a for a, b in spans)]
        return (float(np.percentile(calm, 99) * 1000) if calm else math.nan), len(calm)

    def p99_ms(self, kind: str) -> float:
        values = self.latencies[kind]
        return float(np.percentile(values, 99) * 1000) if values else math.nan

    @property
    def acknowledged(self) -> int:
        return sum(r.acknowledged for r in self.rigs)

    @property
    def stored(self) -> int:
        return sum(r.stored for r in self.rigs)

    @property
    def lost(self) -> int:
        return sum(r.lost for r in self.rigs)

    @property
    def duplicated(self) -> int:
        """Batches stored that no client was acknowledged (a retry stored twice, or an accepted
        malformed request)."""
        return sum(max(0, r.stored - (r.acknowledged - r.lost)) for r in self.rigs)

    @property
    def five_xx(self) -> int:
        """5xx answers, but for the 507s of uploads inside a full-disk window (as documented)."""
        return sum(n for code, n in self.statuses.items() if code >= 500) - self.full_refusals

    @property
    def malformed_4xx(self) -> int:
        return sum(1 for _, _, got in self.malformed if 400 <= got < 500)

    @property
    def problems(self) -> list[str]:
        cfg = self.config
        out = list(self.client_errors)
        if self.kills < cfg.kills:
            out.append(f"kills: {self.kills} done, {cfg.kills} asked")
        if self.five_xx:
            out.append(f"{self.five_xx} response(s) 5xx: {self.server_errors[:5]}")
        received = {b for r in self.rig_acks.values() for b in r}
        for batch_id in self.dropped_acks:
            if batch_id not in received:
                out.append(
                    f"ack-lost kill: batch {batch_id} never acknowledged to its client after the retry"
                )
        for kind, expected, got in self.malformed:
            if got != expected:
                out.append(f"malformed {kind}: answered {got}, expected {expected}")
        for (post, delete), n in sorted(self.races.items()):
            if post not in (202, 404) or delete != 204:
                out.append(f"DELETE racing POST: {n} time(s) POST {post}, DELETE {delete}")
        if sum(self.races.values()) != cfg.races:
            out.append(f"DELETE racing POST: {sum(self.races.values())} done of {cfg.races}")
        for name, ok, what in self.faults:
            if not ok:
                out.append(f"fault {name}: {what}")
        if len(self.slow) < cfg.slow_clients:
            out.append(f"slow clients: {len(self.slow)} sent of {cfg.slow_clients}")
        held = [k for k, outcome, _ in self.slow if outcome == "held"]
        if held:
            out.append(f"slow clients: {len(held)} never cut off within {cfg.slow_cap_s:g} s")
        if len(self.episodes) < cfg.disk_fulls:
            out.append(f"full disk: {len(self.episodes)} episodes of {cfg.disk_fulls}")
        for i, ep in enumerate(self.episodes):
            if not ep.get("readyz_503"):
                out.append(f"full disk episode {i}: /readyz never said 503 (saw {ep.get('readyz')})")
        if len(self.rigs) != cfg.rigs:
            out.append(f"rigs: {len(self.rigs)} verified of {cfg.rigs}")
        for r in self.rigs:
            n = r.acknowledged
            if n != cfg.batches:
                out.append(f"{r.name}: {n} batches acknowledged of {cfg.batches} sent")
            if r.lost:
                out.append(f"{r.name}: {r.lost} acknowledged batch(es) lost")
            if r.stored != n - r.lost:
                out.append(f"{r.name}: {r.stored} stored for {n} acknowledged")
            if r.applied != n or r.failed or r.not_applied:
                out.append(f"{r.name}: {r.applied} applied, {r.failed} failed, {r.not_applied} not applied")
            if r.calib_batches != n or r.calib_version != n:
                out.append(
                    f"{r.name}: calibration stats.batches {r.calib_batches}, version {r.calib_version}, "
                    f"expected {n}"
                )
            if not r.history_ok:
                out.append(f"{r.name}: history is not versions 1..{n}")
            if not r.finite:
                out.append(f"{r.name}: calibration not finite")
            if not (r.rot_deg <= cfg.rot_bound_deg and r.trans_mm <= cfg.trans_bound_mm):
                out.append(
                    f"{r.name}: {r.rot_deg:.3f} deg / {r.trans_mm:.2f} mm from the truth, bound "
                    f"{cfg.rot_bound_deg:g} deg / {cfg.trans_bound_mm:g} mm"
                )
        return out


class Hub:
    """The live server (it changes port at every restart) and every status code seen."""

    def __init__(self, result: SoakResult) -> None:
        self._lock = threading.Lock()
        self.result = result
        self.port = 0
        self.acked = 0  # acknowledgements so far, all rigs (the killer's clock)
        self.up = threading.Event()
        self.malformed_sent = 0
        self._drop_next_ack = False
        self._ack_ids: set[str] = set()
        self.swallowed = threading.Event()  # a 202 was swallowed (an ack-lost kill may go on)
        self.restarted = threading.Event()  # the server killed after a swallowed 202 is back
        self.full = threading.Event()  # a full-disk episode is on (its 507s are documented)
        self.stream_done = threading.Event()

    def set_server(self, server: Server) -> None:
        with self._lock:
            self.port = server.port
        self.up.set()

    def record(self, request: httpx.Request, status: int, seconds: float = 0.0) -> None:
        now = time.monotonic()
        with self._lock:
            upload = request.method == "POST" and request.url.path.endswith("/batches")
            if upload and status == 202:
                self.result.latencies["ack"].append(seconds)
                self.result.acks_at.append((now - seconds, now))
            if upload and status == 507 and self.full.is_set():
                self.result.full_refusals += 1
            elif request.method == "GET" and status == 200:
                self.result.latencies["read"].append(seconds)
            self.result.statuses[status] += 1
            if status >= 500:
                self.result.server_errors.append(f"{status} {request.method} {request.url.path}")

    def acknowledged(self) -> None:
        with self._lock:
            self.acked += 1

    def next_malformed(self) -> int:
        """A counter across clients, so the malformed kinds come in turn."""
        with self._lock:
            self.malformed_sent += 1
            return self.malformed_sent - 1

    def drop_next_ack(self) -> None:
        with self._lock:
            self.swallowed.clear()
            self.restarted.clear()
            self._drop_next_ack = True

    def cancel_drop(self) -> None:
        with self._lock:
            self._drop_next_ack = False
        self.restarted.set()

    def saw_ack(self, batch_id: str) -> bool:
        """Note a 202 for ``batch_id``; True when this one is to be swallowed."""
        with self._lock:
            if batch_id in self._ack_ids:
                self.result.ack_replays += 1
            self._ack_ids.add(batch_id)
            if self._drop_next_ack:
                self._drop_next_ack = False
                self.result.dropped_acks.append(batch_id)
                return True
            return False

    def connection_failed(self) -> None:
        with self._lock:
            self.result.connection_failures += 1


class FollowServer(httpx.BaseTransport):
    """An ``httpx`` transport that sends every request to the live server's port (so the SDK's
    retries follow a restart) and records the status code of every response."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.inner = httpx.HTTPTransport()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        port = self.hub.port
        if request.url.port != port:
            request.url = request.url.copy_with(port=port)
            request.headers["Host"] = f"{request.url.host}:{port}"
        t0 = time.perf_counter()
        try:
            response = self.inner.handle_request(request)
            response.read()
        except httpx.TransportError:
            self.hub.connection_failed()
            raise
        self.hub.record(request, response.status_code, time.perf_counter() - t0)
        if request.method == "POST" and request.url.path.endswith("/batches") and response.status_code == 202:
            response.read()
            if self.hub.saw_ack(json.loads(response.content)["batch_id"]):
                # the batch is committed but its client never hears of it: the server "dies while
                # answering" (the killer kills it now), then the SDK sees a dropped connection
                response.close()
                self.hub.swallowed.set()
                self.hub.restarted.wait(timeout=300)
                raise httpx.ReadError("soak: the acknowledgement was lost to a kill", request=request)
        return response

    def close(self) -> None:
        self.inner.close()


@dataclass
class RigFeed:
    """One rig: its synthetic stream (frames rendered on demand, in order) and what was acknowledged."""

    name: str
    rig_id: str
    stream: SyntheticStream
    cameras: list[dict[str, Any]]
    total: int
    next_k: int = 0
    acked: dict[str, int] = field(default_factory=dict)  # batch_id -> index
    lock: threading.Lock = field(default_factory=threading.Lock)

    def take(self) -> tuple[int, dict[str, Any]] | None:
        """The next frame (index, SDK arguments), or None when every frame was handed out."""
        with self.lock:
            if self.next_k >= self.total:
                return None
            k = self.next_k
            self.next_k += 1
            frame, _gt = self.stream.batch(k)
        ids = [c["id"] for c in self.cameras]
        return k, {
            "images": {c: np.ascontiguousarray(frame.images[c][:, :, ::-1]) for c in ids},
            "depths": {c: frame.depths[c].astype(np.float32) for c in ids},
            "t": float(k),
        }


# ----- malformed requests ------------------------------------------------------------------------


def _png(shape: tuple[int, ...]) -> bytes:
    return bytes(cv2.imencode(".png", np.full(shape, 90, np.uint8))[1].tobytes())


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


Malformed = Callable[[str, str, dict[str, Any], list[Any], SoakConfig], tuple[int, dict[str, Any]]]


def _files_with(files: list[Any], name: str, data: bytes | None) -> list[Any]:
    """``files`` with the part ``name`` replaced by ``data`` (dropped when None)."""
    out = []
    for f in files:
        if f[0] == name:
            if data is not None:
                out.append((name, (f[1][0], data, f[1][2])))
        else:
            out.append(f)
    return out


def _file(files: list[Any], name: str) -> bytes:
    data: bytes = next(f[1][1] for f in files if f[0] == name)
    return data


def _multipart(meta: dict[str, Any] | str, files: list[Any]) -> dict[str, Any]:
    text = meta if isinstance(meta, str) else json.dumps(meta)
    return {"data": {"meta": text}, "files": files}


def _raw_body(meta: dict[str, Any], files: list[Any]) -> tuple[bytes, str]:
    req = httpx.Request("POST", "http://x/", data={"meta": json.dumps(meta)}, files=files)
    return req.read(), req.headers["content-type"]


def m_bad_meta_json(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    return 422, {"url": f"{base}/rigs/{rig}/batches", **_multipart('{"t": 0.0, "depth_scale": {', files)}


def m_meta_without_t(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    return 422, {"url": f"{base}/rigs/{rig}/batches", **_multipart({"depth_scale": {}}, files)}


def m_t_beyond_float(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    return 422, {"url": f"{base}/rigs/{rig}/batches", **_multipart('{"t": 1' + "0" * 400 + "}", files)}


def m_t_too_many_digits(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    return 422, {"url": f"{base}/rigs/{rig}/batches", **_multipart('{"t": 1' + "0" * 4400 + "}", files)}


def m_meta_too_deep(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    deep = '{"t": 0.0, "priors": ' + "[" * 100_000 + "]" * 100_000 + "}"
    return 422, {"url": f"{base}/rigs/{rig}/batches", **_multipart(deep, files)}


def m_prior_beyond_float(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    huge = "1" + "0" * 400
    T = f"[[{huge}, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]"
    cams = sorted({f[0].partition(".")[2] for f in files} - {"c0"})
    text = '{"t": 0.0, "priors": {' + ", ".join(f'"{c}": {T}' for c in cams) + "}}"
    return 422, {"url": f"{base}/rigs/{rig}/batches", **_multipart(text, files)}


def m_npy_huge_shape(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (200000, 200000), }"
    header += " " * (63 - (len(header) + 10) % 64) + "\n"
    npy = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + b"\0" * 64
    return 422, {"url": f"{base}/rigs/{rig}/batches", **_multipart(meta, _files_with(files, "depth.c5", npy))}


def m_truncated_png(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    png = _file(files, "image.c0")
    return 422, {
        "url": f"{base}/rigs/{rig}/batches",
        **_multipart(meta, _files_with(files, "image.c0", png[: len(png) // 2])),
    }


def m_corrupt_png(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    png = bytearray(_file(files, "image.c1"))
    png[len(png) // 2] ^= 0x5A  # inside the image data: its chunk's CRC no longer matches
    return 422, {
        "url": f"{base}/rigs/{rig}/batches",
        **_multipart(meta, _files_with(files, "image.c1", bytes(png))),
    }


def m_wrong_image_size(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    small = _png((cfg.height // 2, cfg.width // 2, 3))
    return 422, {
        "url": f"{base}/rigs/{rig}/batches",
        **_multipart(meta, _files_with(files, "image.c2", small)),
    }


def m_oversize_body(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    junk = b"\0" * (cfg.max_request_bytes + 1024)
    return 413, {
        "url": f"{base}/rigs/{rig}/batches",
        **_multipart(meta, _files_with(files, "image.c0", junk)),
    }


def m_unknown_rig(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    return 404, {"url": f"{base}/rigs/{uuid.uuid4().hex}/batches", **_multipart(meta, files)}


def m_unknown_camera(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    extra = [*files, ("image.nope", ("nope.png", _file(files, "image.c0"), "image/png"))]
    return 422, {"url": f"{base}/rigs/{rig}/batches", **_multipart(meta, extra)}


def m_missing_image(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    return 422, {
        "url": f"{base}/rigs/{rig}/batches",
        **_multipart(meta, _files_with(files, "image.c3", None)),
    }


def m_nan_depth(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    depth = np.full((cfg.height, cfg.width), np.nan, np.float32)
    return 422, {
        "url": f"{base}/rigs/{rig}/batches",
        **_multipart(meta, _files_with(files, "depth.c4", _npy(depth))),
    }


def m_not_multipart(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    return 415, {"url": f"{base}/rigs/{rig}/batches", "json": meta}


def m_truncated_multipart(
    base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig
) -> Any:
    body, ctype = _raw_body(meta, files)
    return 400, {
        "url": f"{base}/rigs/{rig}/batches",
        "content": body[: len(body) // 2],
        "headers": {"content-type": ctype},
    }


def m_bad_rig(base: str, rig: str, meta: dict[str, Any], files: list[Any], cfg: SoakConfig) -> Any:
    cams = [
        {"id": "a", "width": 64, "height": 48, "K": [[0, 0, 32], [0, 0, 24], [0, 0, 1]]},
        {"id": "b", "width": 64, "height": 48, "K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]]},
    ]
    return 422, {"url": f"{base}/rigs", "json": {"cameras": cams, "reference": "a"}}


MALFORMED: dict[str, Malformed] = {
    "bad meta JSON": m_bad_meta_json,
    "truncated PNG": m_truncated_png,
    "wrong image size": m_wrong_image_size,
    "oversize body": m_oversize_body,
    "unknown rig": m_unknown_rig,
    "unknown camera file": m_unknown_camera,
    "missing image": m_missing_image,
    "corrupt PNG (CRC)": m_corrupt_png,
    "not multipart": m_not_multipart,
    "truncated multipart": m_truncated_multipart,
    "NaN depth": m_nan_depth,
    "meta without t": m_meta_without_t,
    "t beyond float range": m_t_beyond_float,
    "t of 4400 digits": m_t_too_many_digits,
    "meta nested too deeply": m_meta_too_deep,
    "prior beyond float range": m_prior_beyond_float,
    ".npy header with a huge shape": m_npy_huge_shape,
    "singular K (POST /rigs)": m_bad_rig,
}


def send_malformed(
    http: httpx.Client, hub: Hub, kind: str, rig: RigFeed, batch: dict[str, Any], cfg: SoakConfig
) -> tuple[int, int]:
    """One malformed request of ``kind`` (sent again while the server is down); (expected, got)."""
    meta, files = encode_batch(rig.cameras, batch["images"], batch["depths"], batch["t"], None)
    expected, request = MALFORMED[kind]("http://127.0.0.1:1", rig.rig_id, meta, files, cfg)
    url = request.pop("url")
    deadline = time.monotonic() + 300
    while True:
        try:
            return expected, http.post(url, **request).status_code
        except httpx.TransportError:
            if time.monotonic() > deadline:
                raise
            hub.up.wait(timeout=30)
            time.sleep(0.2)


# ----- the run -----------------------------------------------------------------------------------


def _client_loop(c: int, feeds: list[RigFeed], hub: Hub, cfg: SoakConfig, result: SoakResult) -> None:
    """Client thread ``c``: feed its rigs in turn; a malformed request after every
    ``malformed_every`` batches."""
    mine = [f for i, f in enumerate(feeds) if i % cfg.clients == c] or [feeds[c % len(feeds)]]
    sent = 0
    kinds = list(MALFORMED)
    with (
        Client("http://127.0.0.1:1", retries=cfg.retries, backoff_s=0.1, timeout=60.0,
               transport=FollowServer(hub)) as client,
        httpx.Client(transport=FollowServer(hub), timeout=60.0) as http,
    ):  # fmt: skip
        while mine:
            for feed in list(mine):
                job = feed.take()
                if job is None:
                    mine.remove(feed)
                    continue
                k, batch = job
                ack = None
                while ack is None:
                    try:
                        ack = client.submit_frames(feed.rig_id, **batch)
                    except GmacError as exc:
                        if exc.status_code == 507 and hub.full.is_set():
                            time.sleep(0.5)  # the disk is full: nothing was stored; send it again
                            continue
                        result.client_errors.append(f"{feed.name} batch {k}: {exc}")
                        break
                if ack is None:
                    continue
                with feed.lock:
                    feed.acked[ack.batch_id] = ack.index
                hub.acknowledged()
                sent += 1
                if cfg.malformed_every and sent % cfg.malformed_every == 0:
                    kind = kinds[hub.next_malformed() % len(kinds)]
                    try:
                        expected, got = send_malformed(http, hub, kind, feed, batch, cfg)
                    except httpx.TransportError as exc:
                        result.client_errors.append(f"malformed {kind}: no answer ({exc})")
                        continue
                    result.malformed.append((kind, expected, got))


def _killer(
    data: Path, env: dict[str, str], box: list[Server], hub: Hub, cfg: SoakConfig, result: SoakResult,
    done: threading.Event, rng: np.random.Generator,
) -> None:  # fmt: skip
    """SIGKILL the server after a random number of acknowledgements, restart it on the same data
    directory, ``cfg.kills`` times: even kills after a random delay of up to 0.5 s, odd ones right
    after the next 202 leaves the server (swallowed by the transport until the restart). The first
    ``cfg.storms`` of the even kills are restart storms: two more kills follow, each 0.2-1.5 s after
    the restarted server answers (while it starts the workers of the queued rigs)."""
    total = cfg.rigs * cfg.batches
    n = min(cfg.kills, max(0, total - 1))
    thresholds = sorted(rng.choice(np.arange(1, total), size=n, replace=False).tolist()) if n else []
    storms = 0

    def kill_and_restart() -> None:
        hub.up.clear()
        t_kill = time.monotonic()
        box[0].kill()
        result.kills += 1
        t0 = time.perf_counter()
        box[0] = Server(data, env=env).start(timeout=300)
        result.restarts_s.append(time.perf_counter() - t0)
        hub.set_server(box[0])
        result.windows.append(("kill", t_kill, time.monotonic()))

    for i, threshold in enumerate(thresholds):
        if result.kills >= cfg.kills:
            return
        while hub.acked < threshold and not done.is_set():
            time.sleep(0.02)
        if done.is_set():
            return
        ack_lost = i % 2 == 1
        if ack_lost:
            hub.drop_next_ack()
            while not hub.swallowed.wait(timeout=0.1):
                if done.is_set():
                    hub.cancel_drop()
                    return
        else:
            time.sleep(float(rng.uniform(0.0, 0.5)))
        kill_and_restart()
        hub.restarted.set()
        if not ack_lost and storms < cfg.storms and result.kills + 2 <= cfg.kills:
            storms += 1
            for _ in range(2):
                time.sleep(float(rng.uniform(0.2, 1.5)))
                kill_and_restart()


def _verify(client: Client, feed: RigFeed, cfg: SoakConfig) -> RigResult:
    rig = client.rig(feed.rig_id)
    n = len(feed.acked)
    lost = not_applied = 0
    for batch_id in feed.acked:
        try:
            status = client.batch(feed.rig_id, batch_id).status
        except GmacError as exc:
            if exc.status_code != 404:
                raise
            lost += 1
            continue
        not_applied += status != "applied"
    try:
        doc = client.calibration(feed.rig_id).model_dump()
    except GmacError:
        doc = None
    history = client.history(feed.rig_id)
    gt = feed.stream.ground_truth()
    finite, rot, trans = False, math.inf, math.inf
    if doc is not None:
        cams = doc["cameras"]
        poses = {c: np.asarray(v["T_ref_cam"], dtype=np.float64) for c, v in cams.items()}
        finite = all(
            np.all(np.isfinite(T))
            and cams[c]["sigma_rot_deg"] is not None
            and cams[c]["sigma_trans_m"] is not None
            and math.isfinite(cams[c]["sigma_rot_deg"])
            and math.isfinite(cams[c]["sigma_trans_m"])
            for c, T in poses.items()
        )
        if set(poses) == set(gt):
            rot = max(rotation_error_deg(gt[c], poses[c]) for c in gt)
            trans = max(translation_error_mm(gt[c], poses[c]) for c in gt)
    return RigResult(
        name=feed.name,
        rig_id=feed.rig_id,
        acknowledged=n,
        stored=rig.batches,
        applied=rig.applied,
        failed=rig.failed,
        lost=lost,
        calib_batches=None if doc is None else int(doc["stats"]["batches"]),
        calib_version=None if doc is None else int(doc["version"]),
        history_ok=[h.version for h in history] == list(range(1, n + 1)),
        not_applied=not_applied,
        finite=finite,
        rot_deg=float(rot),
        trans_mm=float(trans),
    )


# ----- slow clients and full-disk episodes (during the stream) -----------------------------------


SLOW_KINDS = ("headers never finished", "body trickled")


def _slow_client(hub: Hub, kind: str, rig_id: str, cap_s: float) -> tuple[str, float]:
    """One raw socket to the live server that never finishes: its headers (one byte a second, no
    blank line) or its body (full headers, then one byte a second of a 1 MB multipart body).
    Returns how it ended (``408``, ``closed`` by the server, ``reset`` by a kill, ``held`` past
    ``cap_s``) and after how many seconds."""
    import socket

    port = hub.port
    t0 = time.monotonic()
    try:
        sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    except OSError:
        return "refused", 0.0
    sock.settimeout(1.0)
    head = f"POST /rigs/{rig_id}/batches HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n".encode()
    if kind == SLOW_KINDS[0]:
        sock.sendall(head + b"X-Slow: ")
        drip = b"a"
    else:
        sock.sendall(
            head + b"Content-Type: multipart/form-data; boundary=slow\r\n"
            b"Content-Length: 1000000\r\n\r\n--slow\r\n"
        )
        drip = b"x"
    try:
        while time.monotonic() - t0 < cap_s:
            try:
                got = sock.recv(4096)
            except TimeoutError:
                got = None
            if got is not None:
                if got.startswith(b"HTTP/1.1 408") or got.startswith(b"HTTP/1.0 408"):
                    return "408", time.monotonic() - t0
                if not got:
                    return ("reset" if hub.port != port else "closed"), time.monotonic() - t0
                return got.split(b"\r\n", 1)[0].decode(errors="replace")[9:12], time.monotonic() - t0
            try:
                sock.sendall(drip)
            except OSError:
                return ("reset" if hub.port != port else "closed"), time.monotonic() - t0
        return "held", time.monotonic() - t0
    except ConnectionResetError:
        return ("reset" if hub.port != port else "closed"), time.monotonic() - t0
    finally:
        sock.close()


def _slow_clients(hub: Hub, feeds: list[RigFeed], cfg: SoakConfig, result: SoakResult) -> None:
    """``cfg.slow_clients`` slow clients, 10 at a time, kinds in turn, while the stream runs (and
    after it, until all were sent)."""
    sent = 0
    lock = threading.Lock()

    def one(k: int) -> None:
        kind = SLOW_KINDS[k % 2]
        outcome, seconds = _slow_client(hub, kind, feeds[k % len(feeds)].rig_id, cfg.slow_cap_s)
        with lock:
            result.slow.append((kind, outcome, seconds))

    while sent < cfg.slow_clients:
        hub.up.wait(timeout=300)
        group = [
            threading.Thread(target=one, args=(sent + j,), daemon=True)
            for j in range(min(10, cfg.slow_clients - sent))
        ]
        sent += len(group)
        for t in group:
            t.start()
        for t in group:
            t.join()


def _fill(folder: Path, leave: int) -> Path:
    """A ballast file that leaves about ``leave`` bytes free on ``folder``'s file system (the server
    writes meanwhile, so a refused size is tried again 1 MiB smaller)."""
    import os

    ballast = folder / "ballast"
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        st = os.statvfs(folder)
        size = st.f_bavail * st.f_frsize - leave
        while size > 0:
            try:
                os.posix_fallocate(fd, 0, size)
                break
            except OSError:
                size -= 1024 * 1024
    finally:
        os.close(fd)
    return ballast


def _disk_fuller(disk: Path, hub: Hub, cfg: SoakConfig, result: SoakResult) -> None:
    """``cfg.disk_fulls`` episodes spread over the stream: the data directory's tmpfs filled to
    64 KiB short for ``cfg.disk_full_s`` seconds, /readyz asked every 0.25 s meanwhile (it must say
    503, naming the disk), then the space given back."""
    total = cfg.rigs * cfg.batches
    marks = [int(total * (i + 1) / (cfg.disk_fulls + 1)) for i in range(cfg.disk_fulls)]
    for mark in marks:
        while hub.acked < mark and not hub.stream_done.is_set():
            time.sleep(0.1)
        hub.up.wait(timeout=300)
        t0 = time.monotonic()
        hub.full.set()
        episode: dict[str, Any] = {"readyz": collections.Counter(), "readyz_503": False, "detail": ""}
        ballast = disk / "ballast"
        try:
            ballast = _fill(disk, 64 * 1024)
            episode["free_bytes"] = _free(disk)
            # the episode lasts disk_full_s, and until /readyz answered once (a loaded machine)
            while time.monotonic() - t0 < cfg.disk_full_s or (
                not episode["readyz"] and time.monotonic() - t0 < 120
            ):
                try:
                    r = httpx.get(f"http://127.0.0.1:{hub.port}/readyz", timeout=60)
                    episode["readyz"][r.status_code] += 1
                    if r.status_code == 503 and "disk" in r.text:
                        episode["readyz_503"] = True
                        episode["detail"] = r.json().get("detail", "")[:160]
                except httpx.HTTPError as exc:
                    episode["readyz"][type(exc).__name__] += 1
                time.sleep(0.25)
        finally:
            ballast.unlink(missing_ok=True)
            time.sleep(1.0)  # an upload answered 507 just now is still in its window
            hub.full.clear()
        result.windows.append(("full disk", t0, time.monotonic()))
        episode["readyz"] = dict(episode["readyz"])
        result.episodes.append(episode)


def _free(folder: Path) -> int:
    import os

    st = os.statvfs(folder)
    return int(st.f_bavail * st.f_frsize)


@contextlib.contextmanager
def _tmpfs(where: Path, size_mb: int) -> Iterator[Path]:
    """A tmpfs of ``size_mb`` at ``where`` (root only), unmounted at the end."""
    import subprocess

    where.mkdir(parents=True, exist_ok=True)
    got = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(where)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    if got.returncode != 0:
        raise RuntimeError(f"full-disk episodes need a tmpfs (root): mount said {got.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


# ----- faults (after the stream, on rigs of their own) ------------------------------------------


def _metric(http: httpx.Client, url: str, name: str) -> float:
    for line in http.get(url + "/metrics").text.splitlines():
        sample, _, value = line.rpartition(" ")
        if sample == name:
            return float(value)
    return math.nan


def _poll(what: Callable[[], Any], timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = what()
        if got:
            return got
        time.sleep(0.1)
    return None


def _plain_cameras(w: int, h: int) -> list[dict[str, Any]]:
    K = [[250.0, 0.0, (w - 1) / 2], [0.0, 250.0, (h - 1) / 2], [0.0, 0.0, 1.0]]
    return [{"id": f"c{k}", "width": w, "height": h, "K": K} for k in range(3)]


def _noise_png(rng: np.random.Generator, w: int, h: int) -> bytes:
    return bytes(cv2.imencode(".png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))[1].tobytes())


def _races(
    http: httpx.Client, srv: Server, cfg: SoakConfig, result: SoakResult, rng: np.random.Generator
) -> None:
    """DELETE of a rig 0-120 ms after a POST of a batch to it starts, ``cfg.races`` times: the POST
    answers 202 or 404, the DELETE 204, never a 5xx, and no queued row outlives its rig."""
    w, h = 320, 240
    cams = _plain_cameras(w, h)
    files = [(f"image.c{k}", (f"c{k}.png", _noise_png(rng, w, h), "image/png")) for k in range(3)]
    for _ in range(cfg.races):
        rig_id = http.post(srv.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
        got: dict[str, int] = {}
        delay = float(rng.uniform(0.0, 0.12))

        def upload(rig_id: str = rig_id, got: dict[str, int] = got) -> None:
            r = httpx.post(
                f"{srv.url}/rigs/{rig_id}/batches", data={"meta": '{"t": 0}'}, files=files, timeout=60
            )
            got["post"] = r.status_code

        def delete(rig_id: str = rig_id, got: dict[str, int] = got, delay: float = delay) -> None:
            time.sleep(delay)
            got["delete"] = httpx.delete(f"{srv.url}/rigs/{rig_id}", timeout=60).status_code

        threads = [threading.Thread(target=upload), threading.Thread(target=delete)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        result.races[(got.get("post", 0), got.get("delete", 0))] += 1
    import sqlite3

    with sqlite3.connect(srv.data_dir / "gmac.sqlite3") as db:
        dangling = db.execute(
            "SELECT COUNT(*) FROM batches WHERE rig_id NOT IN (SELECT id FROM rigs)"
        ).fetchone()[0]
    result.faults.append(("race rows", dangling == 0, f"{dangling} batch row(s) outlive their rig"))
    starts = _metric(http, srv.url, "gmac_worker_starts_total")
    time.sleep(2.5)
    later = _metric(http, srv.url, "gmac_worker_starts_total")
    result.faults.append(("race workers", later == starts, f"{later - starts:g} worker starts while idle"))


def _second_server(data: Path, env: dict[str, str], result: SoakResult) -> None:
    """A second ``gmac serve`` on the live data directory must refuse to start (and sweep nothing)."""
    second = Server(data, env={**env, "GMAC_ORPHAN_AGE_S": "0"})
    try:
        second.start(timeout=300)
    except RuntimeError as exc:
        ok = "in use by another gmac server" in str(exc)
        result.faults.append(
            ("second server", ok, "refused" if ok else f"failed otherwise: {str(exc)[-300:]}")
        )
        return
    second.stop()
    result.faults.append(("second server", False, "a second server started on the same data directory"))


def _write_then_crash(http: httpx.Client, srv: Server, cfg: SoakConfig, result: SoakResult) -> None:
    """A rig of its own: its first record cannot be written (the records folder is a file), so the
    batch stays queued with the error shown, then is applied once the folder is back; then its
    record is truncated, so the next batch crashes every worker that rebuilds the engine: it must
    be failed with the error (API, events, metrics) within the attempt cap, and ``wait`` says so."""
    from gmac_client import BatchFailedError

    stream = SyntheticStream(
        SyntheticOptions(kind="bar", seed=4242, n_frames=1, width=cfg.width, height=cfg.height, fx=cfg.fx)
    )
    try:
        scene = stream.scene()
        cams = [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()} for c in scene.cameras]
        frames = [stream.batch(k)[0] for k in range(2)]
    finally:
        stream.close()
    ids = [c["id"] for c in cams]
    with Client(srv.url, retries=20) as client:
        rig = client.create_rig(cameras=cams, reference=scene.reference, name="soak-faults")
        records = srv.data_dir / "rigs" / rig.id / "records"
        records.rmdir()
        records.write_bytes(b"")
        ack = client.submit_frames(
            rig.id, images={c: frames[0].images[c] for c in ids}, t=0.0, color_order="bgr"
        )
        noted = _poll(lambda: client.batch(rig.id, ack.batch_id).error, 120)
        records.unlink()
        records.mkdir()
        status = _poll(lambda: (b := client.batch(rig.id, ack.batch_id)).status != "queued" and b, 120)
        ok = bool(noted) and status is not None and status.status == "applied"
        result.faults.append(
            ("write failure", ok, f"noted {noted!r}, then {getattr(status, 'status', None)}")
        )
        # the idle worker exits (GMAC_WORKER_IDLE_S), then the record it would rebuild from is cut
        _poll(lambda: _metric(http, srv.url, "gmac_workers") == 0, 60)
        record = records / "record-000000.npz"
        record.write_bytes(record.read_bytes()[:64])
        crashes = _metric(http, srv.url, "gmac_worker_crashes_total")
        bad = client.submit_frames(
            rig.id, images={c: frames[1].images[c] for c in ids}, t=1.0, color_order="bgr"
        )
        try:
            client.wait(rig.id, timeout=600)
            raised = ""
        except BatchFailedError as exc:
            raised = exc.message
        final = client.batch(rig.id, bad.batch_id)
        events = [e.type for e in client.events(rig.id)]
    ok = (
        final.status == "failed"
        and "engine rebuild failed" in (final.error or "")
        and final.attempts <= 3
        and "engine rebuild failed" in raised
        and events == ["batch_failed"]
        and _metric(http, srv.url, "gmac_worker_crashes_total") > crashes
    )
    result.faults.append(
        (
            "crashing batch",
            ok,
            f"{final.status} after {final.attempts} attempts: {final.error}; wait: {raised!r}",
        )
    )


def _full_disk(root: Path, cfg: SoakConfig, result: SoakResult, rng: np.random.Generator) -> None:
    """A server whose files may not exceed 512 KiB (RLIMIT_FSIZE: EFBIG, as ENOSPC on a full disk):
    a bigger upload is answered 507 with a JSON detail and nothing stored."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (512 * 1024, 512 * 1024))

    srv = Server(root / "full-disk", preexec=limit).start(timeout=300)
    try:
        w, h = 320, 240
        cams = _plain_cameras(w, h)
        rig_id = httpx.post(srv.url + "/rigs", json={"cameras": cams, "reference": "c0"}).json()["id"]
        files = [(f"image.c{k}", (f"c{k}.png", _noise_png(rng, w, h), "image/png")) for k in range(3)]
        r = httpx.post(f"{srv.url}/rigs/{rig_id}/batches", data={"meta": '{"t": 0}'}, files=files, timeout=60)
        result.documented_5xx[r.status_code] += r.status_code >= 500
        stored = httpx.get(f"{srv.url}/rigs/{rig_id}").json()["batches"]
        ok = r.status_code == 507 and "disk is full" in r.json().get("detail", "") and stored == 0
        result.faults.append(("full disk", ok, f"{r.status_code} {r.text[:120]}; {stored} stored"))
    finally:
        srv.stop()


def run_faults(
    data: Path,
    env: dict[str, str],
    srv: Server,
    cfg: SoakConfig,
    result: SoakResult,
    rng: np.random.Generator,
) -> None:
    """The races and faults of :class:`SoakConfig` against the live server."""
    with httpx.Client(timeout=60) as http:
        _races(http, srv, cfg, result, rng)
        if cfg.faults:
            _second_server(data, env, result)
            _write_then_crash(http, srv, cfg, result)
            _full_disk(data.parent.parent if cfg.disk_fulls else data.parent, cfg, result, rng)


def run_soak(
    cfg: SoakConfig, workdir: Path | None = None, log: Callable[[str], None] | None = None
) -> SoakResult:
    """Run the soak (see the module docstring) in ``workdir`` (a temporary folder by default)."""
    say = log or (lambda _msg: None)
    result = SoakResult(config=cfg)
    hub = Hub(result)
    rng = np.random.default_rng(cfg.seed)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gmac-soak-") as tmp, contextlib.ExitStack() as stack:
        root = workdir or Path(tmp)
        disk = stack.enter_context(_tmpfs(root / "disk", cfg.tmpfs_mb)) if cfg.disk_fulls else root
        data = disk / "data"
        env = {
            "GMAC_MAX_REQUEST_BYTES": str(cfg.max_request_bytes),
            "GMAC_WORKER_IDLE_S": str(cfg.worker_idle_s),
        }
        box = [Server(data, env=env).start(timeout=300)]
        hub.set_server(box[0])
        feeds: list[RigFeed] = []
        try:
            with Client("http://127.0.0.1:1", retries=cfg.retries, transport=FollowServer(hub)) as admin:
                for r in range(cfg.rigs):
                    kind = KINDS[r % len(KINDS)]
                    opts = SyntheticOptions(
                        kind=kind,  # type: ignore[arg-type]
                        seed=cfg.seed * 1000 + 17 * r + 1,
                        n_frames=1,
                        width=cfg.width,
                        height=cfg.height,
                        fx=cfg.fx,
                    )
                    stream = SyntheticStream(opts)
                    scene = stream.scene()
                    cams = [
                        {"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist()}
                        for c in scene.cameras
                    ]
                    rig = admin.create_rig(cameras=cams, reference=scene.reference, name=f"soak-{r}-{kind}")
                    feeds.append(RigFeed(f"rig {r} ({kind})", rig.id, stream, cams, cfg.batches))
                say(
                    f"{cfg.rigs} rigs created; {cfg.clients} clients, {cfg.kills} kills "
                    f"({cfg.storms} storms), {cfg.slow_clients} slow clients, "
                    f"{cfg.disk_fulls} full disks to come"
                )
                done = threading.Event()
                killer = threading.Thread(
                    target=_killer, args=(data, env, box, hub, cfg, result, done, rng), daemon=True
                )
                clients = [
                    threading.Thread(target=_client_loop, args=(c, feeds, hub, cfg, result), daemon=True)
                    for c in range(cfg.clients)
                ]
                extras = []
                if cfg.slow_clients:
                    extras.append(threading.Thread(target=_slow_clients, args=(hub, feeds, cfg, result)))
                if cfg.disk_fulls:
                    extras.append(threading.Thread(target=_disk_fuller, args=(disk, hub, cfg, result)))
                killer.start()
                for t in clients + extras:
                    t.start()
                for t in clients:
                    t.join()
                hub.stream_done.set()
                done.set()
                killer.join()
                for t in extras:
                    t.join()
                say(f"stream done: {hub.acked} acknowledged, {result.kills} kills; waiting for the workers")
                for feed in feeds:
                    try:
                        admin.wait(feed.rig_id, timeout=cfg.wait_timeout_s)
                    except GmacError as exc:
                        result.client_errors.append(f"{feed.name}: {exc}")
                for feed in feeds:
                    result.rig_acks[feed.name] = set(feed.acked)
                    result.rigs.append(_verify(admin, feed, cfg))
                say(f"verified; {cfg.races} DELETE/POST races" + (" and the faults" if cfg.faults else ""))
                run_faults(data, env, box[0], cfg, result, rng)
        finally:
            box[0].stop()
            for feed in feeds:
                feed.stream.close()
    result.wall_s = time.perf_counter() - t_start
    return result


def table(result: SoakResult) -> str:
    """The run as a plain-text table."""
    cfg = result.config
    codes = ", ".join(f"{code}: {n}" for code, n in sorted(result.statuses.items()))
    kinds = collections.Counter(kind for kind, _, _ in result.malformed)
    restarts = result.restarts_s
    received = {b for ids in result.rig_acks.values() for b in ids}
    same = sum(1 for b in result.dropped_acks if b in received)
    rows: list[tuple[str, str, str]] = [
        (
            "run",
            f"{cfg.rigs} rigs x {cfg.batches} batches, {cfg.clients} clients, {cfg.width}x{cfg.height}, "
            f"malformed every {cfg.malformed_every}",
            "",
        ),
        (
            "kills (SIGKILL) done",
            str(result.kills)
            + (
                f" (restart to /healthz: median {np.median(restarts):.1f} s, max {max(restarts):.1f} s)"
                if restarts
                else ""
            ),
            f">= {cfg.kills}",
        ),
        ("batches acknowledged (distinct ids)", str(result.acknowledged), str(cfg.rigs * cfg.batches)),
        (
            "acks lost to a kill, then retried",
            f"{len(result.dropped_acks)} ({same} answered with the same batch id by the restarted server; "
            f"{result.ack_replays} idempotent replays)",
            "all, same id",
        ),
        ("batches stored (GET /rigs/{id})", str(result.stored), "= acknowledged"),
        ("lost", str(result.lost), "0"),
        ("duplicated", str(result.duplicated), "0"),
        ("responses 5xx (507 in full-disk windows apart)", str(result.five_xx), "0"),
        ("responses by status", codes, ""),
        ("connection failures (server down)", str(result.connection_failures), "not responses"),
        (
            "malformed answered 4xx (as expected)",
            f"{result.malformed_4xx} of {len(result.malformed)} "
            f"({sum(1 for _, e, g in result.malformed if e == g)} with the expected code; "
            f"{len(kinds)} kinds)",
            "all",
        ),
    ]
    races = ", ".join(f"POST {p} / DELETE {d}: {n}" for (p, d), n in sorted(result.races.items()))
    calm_p99, calm_n = result.p99_ack_outside_ms()
    rows += [
        (
            "ack latency p99 outside fault windows",
            f"{calm_p99:.1f} ms of {calm_n} (windows: {len(result.windows)}, +-{cfg.fault_margin_s:g} s)",
            "<= 100 ms",
        ),
    ]
    if cfg.storms:
        rows.append(("restart storms (3 kills while workers start)", str(cfg.storms), ""))
    if cfg.slow_clients:
        outcomes = collections.Counter(o for _, o, _ in result.slow)
        cut = [t for _, o, t in result.slow if o in ("408", "closed")]
        rows.append(
            (
                "slow clients (raw sockets)",
                f"{len(result.slow)}: "
                + ", ".join(f"{o} {n}" for o, n in sorted(outcomes.items()))
                + (f"; cut off after median {np.median(cut):.1f} s, max {max(cut):.1f} s" if cut else ""),
                f">= {cfg.slow_clients}, none held",
            )
        )
    if cfg.disk_fulls:
        ready = sum(1 for ep in result.episodes if ep["readyz_503"])
        rows.append(
            (
                "full-disk episodes (tmpfs)",
                f"{len(result.episodes)} of {cfg.disk_full_s:g} s; /readyz 503 in {ready}; "
                f"uploads answered 507 then sent again: {result.full_refusals}",
                f">= {cfg.disk_fulls}, 503 in each",
            )
        )
        if result.episodes:
            rows.append(("full-disk /readyz said", str(result.episodes[0]["detail"])[:150], ""))
    rows += [
        ("ack latency p99 (202s)", f"{result.p99_ms('ack'):.1f} ms of {len(result.latencies['ack'])}",
         "< 100 ms"),
        ("read latency p99 (GET 200s)", f"{result.p99_ms('read'):.1f} ms of {len(result.latencies['read'])}",
         "< 20 ms"),
        ("DELETE racing POST", races or "none", "202|404 / 204"),
    ]  # fmt: skip
    for name, ok, what in result.faults:
        rows.append((f"fault: {name}", what[:150], "as documented" if ok else "FAILED"))
    if result.documented_5xx:
        rows.append(
            (
                "documented 5xx (full disk)",
                ", ".join(f"{c}: {n}" for c, n in result.documented_5xx.items()),
                "",
            )
        )
    for r in result.rigs:
        rows.append(
            (
                f"{r.name}",
                f"{r.acknowledged} acked, {r.stored} stored, {r.applied} applied, calib batches "
                f"{r.calib_batches} v{r.calib_version}; {r.rot_deg:.4f} deg, {r.trans_mm:.2f} mm",
                f"<= {cfg.rot_bound_deg:g} deg, {cfg.trans_bound_mm:g} mm",
            )
        )
    rows.append(("wall time", f"{result.wall_s:.1f} s", ""))
    problems = result.problems
    rows.append(("result", "PASS" if not problems else f"FAIL ({len(problems)} problem(s))", ""))
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    head = ("quantity", "value", "target")
    widths = [max(w, len(h)) for w, h in zip(widths, head, strict=True)]
    lines = [
        "  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)),
        "  ".join("-" * w for w in widths),
    ]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in rows]
    lines += [f"  problem: {p}" for p in problems]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rigs", type=int, default=SoakConfig.rigs)
    p.add_argument("--batches", type=int, default=SoakConfig.batches, help="batches per rig")
    p.add_argument("--kills", type=int, default=SoakConfig.kills)
    p.add_argument("--clients", type=int, default=SoakConfig.clients)
    p.add_argument("--malformed-every", type=int, default=SoakConfig.malformed_every)
    p.add_argument("--width", type=int, default=SoakConfig.width)
    p.add_argument("--height", type=int, default=SoakConfig.height)
    p.add_argument("--seed", type=int, default=SoakConfig.seed)
    p.add_argument("--races", type=int, default=SoakConfig.races, help="DELETE-racing-POST tries")
    p.add_argument("--storms", type=int, default=0, help="restart storms (3 kills each) among the kills")
    p.add_argument("--slow-clients", type=int, default=0, help="raw sockets trickling or never finishing")
    p.add_argument("--disk-fulls", type=int, default=0, help="full-disk episodes (data on a tmpfs; root)")
    p.add_argument("--disk-full-s", type=float, default=SoakConfig.disk_full_s)
    p.add_argument("--tmpfs-mb", type=int, default=SoakConfig.tmpfs_mb)
    p.add_argument(
        "--no-faults", action="store_true", help="skip the write failure, crash, 2nd server, full disk"
    )
    p.add_argument("--workdir", type=Path, default=None, help="keep the data and server logs here")
    p.add_argument(
        "--quick",
        action="store_true",
        help="2 rigs x 8 batches, 3 kills, 2 clients, 320x240, a malformed request after every batch",
    )
    args = p.parse_args(argv)
    if args.quick:
        cfg = SoakConfig(**{**QUICK.__dict__, "seed": args.seed})
    else:
        cfg = SoakConfig(
            rigs=args.rigs,
            batches=args.batches,
            kills=args.kills,
            clients=args.clients,
            malformed_every=args.malformed_every,
            width=args.width,
            height=args.height,
            seed=args.seed,
            races=args.races,
            faults=not args.no_faults,
            storms=args.storms,
            slow_clients=args.slow_clients,
            disk_fulls=args.disk_fulls,
            disk_full_s=args.disk_full_s,
            tmpfs_mb=args.tmpfs_mb,
        )
    if args.workdir is not None:
        args.workdir.mkdir(parents=True, exist_ok=True)
    result = run_soak(
        cfg, args.workdir, log=lambda msg: print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)
    )
    print(table(result))
    return 0 if not result.problems else 1


if __name__ == "__main__":
    sys.exit(main())
