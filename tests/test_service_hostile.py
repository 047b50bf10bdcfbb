"""Issue 23, against the real ``gmac serve``: the service on a hostile network. Open mode only on
loopback; no key in any log line; slow clients cut off (raw sockets: a trickled body, header
blocks that never finish, more connections than the cap), answered 408/503, closed and counted;
corrupt images refused before 202; refused requests counted under their route; admin keys not
given a tenant; security headers on the pages and static files."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.servers import GMAC, Server
from tests.test_service_defects import metric, png, until

pytestmark = pytest.mark.skipif(not GMAC.is_file(), reason=f"console script {GMAC} not installed")

W, H = 64, 48
K = [[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]
RIG = {"cameras": [{"id": f"c{k}", "width": W, "height": H, "K": K} for k in range(2)], "reference": "c0"}
KEY = "hostile-secret-0123456789"


def gmac(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def garbage_png(w: int, h: int, bit_depth: int, colour: int, seed: int) -> bytes:
    """Valid PNG structure and chunk CRCs, garbage pixel data (not a zlib stream)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([bit_depth, colour, 0, 0, 0])
    idat = np.random.default_rng(seed).bytes(300)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def truncated_zlib_png(img: np.ndarray) -> bytes:
    """A real PNG whose IDAT holds only the first half of its zlib stream, CRCs recomputed."""
    data = png(img)
    pos, out = 8, [data[:8]]
    while pos < len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        if kind == b"IDAT":
            body = body[: len(body) // 2]
        out.append(len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big"))
        pos += 12 + length
    return b"".join(out)


def post_batch(url: str, rig_id: str, files: dict[str, bytes], **kw: Any) -> httpx.Response:
    parts = [(name, (f"{name}.png", data, "image/png")) for name, data in files.items()]
    return httpx.post(
        f"{url}/rigs/{rig_id}/batches", data={"meta": json.dumps({"t": 0.0})}, files=parts, timeout=60, **kw
    )


def recv_all(sock: socket.socket, timeout: float) -> bytes:
    """What the server sends until it closes the connection (or ``timeout`` passes: then what came)."""
    sock.settimeout(timeout)
    got = b""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            chunk = sock.recv(65536)
            if not chunk:
                break
            got += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    return got


@pytest.fixture
def slow_server(tmp_path: Path) -> Iterator[Server]:
    env = {"GMAC_HEADER_TIMEOUT_S": "2", "GMAC_BODY_DEADLINE_S": "4", "GMAC_MAX_CONNECTIONS": "40"}
    srv = Server(tmp_path / "data", env=env).start()
    yield srv
    srv.stop()


# ----- 1: open mode only on loopback --------------------------------------------------------------


def test_open_mode_off_loopback_refuses_to_start_or_needs_insecure_open(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", args=["--host", "0.0.0.0"])
    with pytest.raises(RuntimeError, match="gmac keys create") as refused:
        srv.start()
    assert srv.proc is not None and srv.proc.returncode == 2
    assert "0.0.0.0" in str(refused.value) and "--insecure-open" in str(refused.value)
    # with a key it starts, and a caller without one is refused
    keyed = Server(tmp_path / "data", api_key=KEY, args=["--host", "0.0.0.0"]).start()
    try:
        assert httpx.get(keyed.url + "/rigs").status_code == 401
        assert httpx.get(keyed.url + "/rigs", headers={"X-API-Key": KEY}).status_code == 200
    finally:
        keyed.stop()
    # --insecure-open: starts open, with a warning in the log
    opened = Server(tmp_path / "data", args=["--host", "0.0.0.0", "--insecure-open"]).start()
    try:
        assert httpx.get(opened.url + "/audit").status_code == 200
        until(lambda: "insecure" in opened.log_text().lower(), 30, "the warning logged")
    finally:
        opened.stop()


def non_loopback_address() -> str | None:
    """An address of this machine that is not loopback (None if it has none)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.123", 9))  # no packet is sent: this only picks the outgoing interface
            addr = str(s.getsockname()[0])
        except OSError:
            return None
    return None if addr.startswith("127.") or addr == "0.0.0.0" else addr


def test_open_mode_serves_only_loopback_clients_once_the_last_key_is_revoked(tmp_path: Path) -> None:
    addr = non_loopback_address()
    if addr is None:
        pytest.skip("this machine has no non-loopback address to call the server from")
    data = tmp_path / "data"
    refused = gmac("serve", "--host", "0.0.0.0", "--port", "1", "--data-dir", str(data))
    assert refused.returncode == 2 and "gmac keys create --role admin" in refused.stderr, refused.stderr
    made = gmac("keys", "--data-dir", str(data), "create", "--role", "admin")  # as the message says
    assert made.returncode == 0, made.stderr
    key = made.stdout.strip()
    key_id = made.stderr.split()[1]
    srv = Server(data, args=["--host", "0.0.0.0"]).start()
    try:
        remote = f"http://{addr}:{srv.port}"
        assert httpx.get(remote + "/rigs", headers={"X-API-Key": key}).status_code == 200
        assert gmac("keys", "--data-dir", str(data), "revoke", key_id).returncode == 0
        # no key left: a loopback caller is an admin (a laptop), a caller over the network is not
        until(lambda: httpx.get(srv.url + "/audit").status_code == 200, 30, "open mode on loopback")
        r = httpx.get(remote + "/rigs")
        assert r.status_code == 401 and "loopback" in r.json()["detail"], r.text
    finally:
        srv.stop()


# ----- 2: no key in any log line ------------------------------------------------------------------


def test_no_key_in_any_log_line(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", api_key=KEY, log_level="info").start()
    try:
        assert httpx.get(f"{srv.url}/?key={KEY}").status_code == 200
        assert httpx.get(f"{srv.url}/rigs/nope/view?key={KEY}").status_code == 404
        assert httpx.get(f"{srv.url}/rigs", headers={"X-API-Key": KEY}).status_code == 200
        assert httpx.get(f"{srv.url}/rigs?key=wrong-{KEY}").status_code == 401
        # the service's own access line is there (one per request), path only
        until(lambda: srv.log_text().count('{"ts"') >= 4, 30, "four access lines")
    finally:
        srv.stop()
    text = srv.log_text()
    assert KEY not in text, [line for line in text.splitlines() if KEY in line]
    assert '"path": "/"' in text


# ----- 3: slow clients ----------------------------------------------------------------------------


def test_a_trickled_body_is_answered_408_at_its_deadline_and_counted(slow_server: Server) -> None:
    srv = slow_server
    body = json.dumps(RIG).encode()
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", srv.port)) as sock:
        sock.sendall(
            b"POST /rigs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {len(body)}\r\n\r\n".encode()
        )
        sock.settimeout(0.5)
        answer = b""
        for k in range(len(body)):  # one byte every 0.3 s: never idle for the 30 s stall timeout
            try:
                sock.sendall(body[k : k + 1])
            except (BrokenPipeError, ConnectionResetError):
                break
            with contextlib.suppress(TimeoutError):
                answer += sock.recv(65536)
            if answer or time.monotonic() - t0 > 30:
                break
            time.sleep(0.3)
        answer += recv_all(sock, 10)
    took = time.monotonic() - t0
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b"deadline" in answer and b"4 s" in answer, answer
    # not before the 4 s deadline; that it was the deadline, not the 30 s stall timeout, the answer
    # and the metric below say (no upper bound on the time: a loaded machine answers late)
    print(f"trickled body answered 408 after {took:.1f} s")
    assert took > 3.5, took
    assert metric(srv.url, 'gmac_slow_clients_total{reason="body_deadline"}') == 1
    assert metric(srv.url, 'gmac_http_requests_total{method="POST",route="/rigs",status="408"}') == 1
    assert httpx.get(srv.url + "/rigs").json()["rigs"] == []


def test_header_blocks_that_never_finish_are_closed_and_the_cap_holds(slow_server: Server) -> None:
    srv = slow_server
    socks = []
    try:
        for _ in range(50):  # ten more than the cap of 40
            s = socket.create_connection(("127.0.0.1", srv.port))
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # never the blank line
            socks.append(s)
        t0 = time.monotonic()
        end = t0 + 30  # one deadline for all: without a header timeout this fails in 30 s, not 25 min
        answers = [recv_all(s, max(0.1, end - time.monotonic())) for s in socks]
        took = time.monotonic() - t0
    finally:
        for s in socks:
            s.close()
    late = [a for a in answers if a.startswith(b"HTTP/1.1 408")]
    busy = [a for a in answers if a.startswith(b"HTTP/1.1 503")]
    assert len(late) + len(busy) == 50, [a[:40] for a in answers]
    assert len(busy) >= 10 and len(late) >= 30, (len(late), len(busy))
    # every one answered 408 or 503 within the one 30 s deadline above (a server without a header
    # timeout answers none of them), counted by reason below
    print(f"50 unfinished header blocks answered in {took:.1f} s")
    assert httpx.get(srv.url + "/healthz").status_code == 200  # the server still answers
    assert metric(srv.url, 'gmac_slow_clients_total{reason="header_timeout"}') == len(late)
    assert metric(srv.url, 'gmac_slow_clients_total{reason="connection_limit"}') == len(busy)


def test_a_kept_alive_connection_gets_a_header_deadline_per_request(slow_server: Server) -> None:
    srv = slow_server
    with socket.create_connection(("127.0.0.1", srv.port)) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        sock.settimeout(60)
        first = b""
        while b'{"status":"ok"}' not in first:  # the whole first answer (headers and body)
            chunk = sock.recv(65536)
            assert chunk, first
            first += chunk
        assert first.startswith(b"HTTP/1.1 200") and first.endswith(b'{"status":"ok"}'), first
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # the second request never finishes
        t0 = time.monotonic()
        answer = recv_all(sock, 30)
    assert answer.startswith(b"HTTP/1.1 408"), answer  # within recv_all's 30 s, not a stall's
    print(f"kept-alive connection's second request answered 408 after {time.monotonic() - t0:.1f} s")


def test_a_30_mb_upload_at_a_slow_steady_rate_meets_the_default_deadline() -> None:
    from service.settings import Settings

    cfg = Settings()
    mb = 1024 * 1024
    # 30 MB at 1 Mbit/s (125 kB/s) takes 252 s: within the body deadline, and the headers of a
    # request are a few hundred bytes (a second at the slowest link)
    assert cfg.body_deadline_s >= 30 * mb / 125_000 * 1.5
    assert cfg.header_timeout_s >= 5 and cfg.max_connections >= 100


# ----- 4: every image decoded before 202 ----------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "files", "field"),
    [
        ("colour, garbage pixels", {"image.c1": garbage_png(W, H, 8, 2, 1)}, "image.c1"),
        (
            "colour, half a zlib stream",
            {"image.c1": truncated_zlib_png(np.full((H, W, 3), 90, np.uint8))},
            "image.c1",
        ),
        ("16-bit depth, garbage pixels", {"depth.c1": garbage_png(W, H, 16, 0, 2)}, "depth.c1"),
        (
            "16-bit depth, half a zlib stream",
            {"depth.c1": truncated_zlib_png(np.random.default_rng(3).integers(0, 9000, (H, W), np.uint16))},
            "depth.c1",
        ),
    ],
    ids=lambda v: v if isinstance(v, str) else "",
)
def test_a_png_with_valid_crcs_but_bad_pixels_is_refused_before_202(
    tmp_path: Path, name: str, files: dict[str, bytes], field: str
) -> None:
    srv = Server(tmp_path / "data").start()
    try:
        rig_id = httpx.post(srv.url + "/rigs", json=RIG).json()["id"]
        good = png(np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8))
        r = post_batch(srv.url, rig_id, {"image.c0": good, "image.c1": good, **files})
        assert r.status_code == 422, r.text
        assert r.json()["detail"].startswith(field), r.json()
        assert httpx.get(f"{srv.url}/rigs/{rig_id}").json()["batches"] == 0
        assert not list((srv.data_dir / "rigs" / rig_id / "batches").glob("*.payload"))
    finally:
        srv.stop()


# ----- 7: refused uploads counted, admin tenant, security headers ---------------------------------


def test_refused_uploads_are_counted_under_their_route(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", api_key=KEY).start()
    admin = {"X-API-Key": KEY}
    try:
        rig_id = httpx.post(srv.url + "/rigs", json=RIG, headers=admin).json()["id"]
        good = png(np.zeros((H, W, 3), np.uint8))
        refused = post_batch(
            srv.url, rig_id, {"image.c0": good, "image.c1": good}, headers={"X-API-Key": "no"}
        )
        assert refused.status_code == 401
        route = "/rigs/{rig_id}/batches"
        assert metric(srv.url, "gmac_batches_rejected_total", admin) == 1
        name = f'gmac_http_requests_total{{method="POST",route="{route}",status="401"}}'
        assert metric(srv.url, name, admin) == 1
    finally:
        srv.stop()


def test_an_admin_key_cannot_be_given_a_tenant(tmp_path: Path) -> None:
    data = tmp_path / "data"
    Server(data).start().stop()  # a data directory with its database
    refused = gmac("keys", "--data-dir", str(data), "create", "--role", "admin", "--tenant", "A")
    assert refused.returncode == 2, refused
    assert "--tenant" in refused.stderr and "admin" in refused.stderr
    listed = gmac("keys", "--data-dir", str(data), "list").stdout
    assert " admin " not in listed  # nothing was made
    assert gmac("keys", "--data-dir", str(data), "create", "--role", "write", "--tenant", "A").returncode == 0


def test_security_headers_on_every_page_and_static_file(tmp_path: Path) -> None:
    srv = Server(tmp_path / "data", api_key=KEY).start()
    admin = {"X-API-Key": KEY}
    try:
        rig_id = httpx.post(srv.url + "/rigs", json=RIG, headers=admin).json()["id"]
        for path, status in [
            ("/", 200),
            (f"/rigs/{rig_id}/view", 200),
            ("/view/static/view.js", 200),
            ("/view/static/view.css", 200),
            ("/view/static/nope.js", 404),
        ]:
            r = httpx.get(srv.url + path, headers=admin)
            assert r.status_code == status, (path, r.status_code)
            csp = r.headers.get("content-security-policy", "")
            assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp, (path, csp)
            assert r.headers.get("x-frame-options") == "DENY", path
            assert r.headers.get("referrer-policy") == "no-referrer", path
            assert r.headers.get("x-content-type-options") == "nosniff", path
        # the key form (401) too
        asked = httpx.get(srv.url + "/")
        assert asked.status_code == 401 and asked.headers.get("x-frame-options") == "DENY"
        assert "default-src 'self'" in asked.headers.get("content-security-policy", "")
    finally:
        srv.stop()
