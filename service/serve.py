"""``gmac serve``'s server: uvicorn with the limits a hostile network needs.

uvicorn alone cuts off an idle keep-alive connection but neither a client whose request headers
never finish nor one that holds more connections than the server can take. The protocol here (the
httptools one, extended) adds both: a deadline per header block (``header_timeout_s``, from the
connection's first byte or the request's first byte on a kept-alive one: answered 408 and
closed) and a cap on open connections (``max_connections``: one more is answered 503 and closed at
once). Each is counted in ``gmac_slow_clients_total``. The body's deadlines are the app's
(:class:`service.middleware.BodyLimit`). uvicorn's own access log is off: it prints the query
string, which may hold a browser's ``?key=``; the service's JSON access line (path only) replaces it.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
from typing import Any

import uvicorn
from fastapi import FastAPI
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.metrics import Metrics

log = logging.getLogger("gmac.service")


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` serves this machine only (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _answer(status: bytes, text: bytes) -> bytes:
    return (
        b"HTTP/1.1 "
        + status
        + b"\r\ncontent-type: application/json\r\ncontent-length: "
        + str(len(text)).encode()
        + b"\r\nconnection: close\r\n\r\n"
        + text
    )


def guarded_protocol(
    metrics: Metrics, header_timeout_s: float, max_connections: int
) -> type[asyncio.Protocol]:
    """The httptools protocol with a header deadline and a connection cap, counting in ``metrics``."""
    timeout_body = (
        b'{"detail":"headers: the request headers did not arrive within '
        + f"{header_timeout_s:g}".encode()
        + b' s"}'
    )
    busy_body = (
        b'{"detail":"connections: the server has ' + str(max_connections).encode() + b' open; retry later"}'
    )

    class GuardedProtocol(HttpToolsProtocol):
        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                metrics.slow.labels("connection_limit").inc()
                transport.write(_answer(b"503 Service Unavailable", busy_body))
                transport.close()
                return
            self._arm()

        def _arm(self) -> None:
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(header_timeout_s, self._headers_late)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_late(self) -> None:
            self._header_timer = None
            if self.transport.is_closing():
                return
            metrics.slow.labels("header_timeout").inc()
            self.transport.write(_answer(b"408 Request Timeout", timeout_body))
            self.transport.close()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm()  # a kept-alive connection's next request: its own deadline

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

    return GuardedProtocol


def run(app: FastAPI, host: str, port: int, log_level: str) -> None:
    """Serve ``app`` with uvicorn under its settings' limits (``app.state.runtime.settings``)."""
    cfg = app.state.runtime.settings
    protocol = guarded_protocol(app.state.metrics, cfg.header_timeout_s, cfg.max_connections)
    uvicorn.run(
        app,
        host=host,
        port=port,
        log_level=log_level,
        access_log=False,
        http=protocol,
    )
