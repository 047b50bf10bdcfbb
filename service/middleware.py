"""The service's pure ASGI layers, outermost first (the pages' :class:`service.api.pages.BrowserKey`
sits outside them all):

* :class:`AccessLog`: a request id (the client's ``X-Request-ID`` if it is a plain token, else a
  new one; echoed back), one JSON log line and the metrics per request, and a JSON 500 for anything
  a route let escape, so a server error is both counted and shaped like every other error;
* :class:`Auth`: the key is resolved and the role the matched route declares is checked *before*
  any body is read, on every route but ``/healthz`` and ``/readyz``, documentation included;
* :class:`BodyLimit`: 413 for oversize bodies, 408 for stalled ones.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import math
import re
import time
import uuid
from typing import Any

from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.deps import BOOTSTRAP, OPEN, OPEN_PATHS, Principal, Runtime, refusal, route_role
from service.errors import BodyTimeoutError, BodyTooLargeError, caused_by, error_response
from service.metrics import Metrics
from service.routing import matched_route
from service.store import hash_key

access_log = logging.getLogger("gmac.access")
log = logging.getLogger("gmac.service")
REQUEST_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")
OPEN_RECHECK_S = 1.0


SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
]
# the pages: their own script, style and images only, never framed
PAGE_CSP = (
    b"default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
    b"connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
# FastAPI's /docs and /redoc load their viewer from a CDN and start it with an inline script
DOCS_PATHS = {"/docs", "/redoc", "/docs/oauth2-redirect"}
DOCS_CSP = (
    b"default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
    b"style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net https://fonts.googleapis.com; "
    b"font-src 'self' https://fonts.gstatic.com; img-src 'self' data: https://fastapi.tiangolo.com "
    b"https://cdn.redoc.ly; worker-src 'self' blob:; object-src 'none'; base-uri 'none'; "
    b"frame-ancestors 'none'"
)
OPEN_WARN_EVERY_S = 60.0


def is_loopback_client(scope: Scope) -> bool:
    """Whether the caller is on this machine (its address is loopback)."""
    host = (scope.get("client") or ("", 0))[0]
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


async def drain(receive: Receive, timeout: float, deadline_s: float) -> None:
    """Read and discard the rest of a body (nothing kept), so a refused upload's client reads the
    answer instead of a reset connection; a body that stalls for ``timeout`` or is still coming
    after ``deadline_s`` is left unread."""
    end = time.monotonic() + deadline_s
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return
        try:
            msg = await asyncio.wait_for(receive(), min(timeout, left))
        except (TimeoutError, BodyTooLargeError, BodyTimeoutError):
            return
        if msg["type"] != "http.request" or not msg.get("more_body", False):
            return


class BodyLimit:
    """413 for bodies over the limit (by ``Content-Length`` up front, and by counting otherwise);
    a body that sends nothing for ``timeout_s``, or is not in full ``deadline_s`` after the request
    began, raises :class:`BodyTimeoutError` (408, counted in ``gmac_slow_clients_total``)."""

    def __init__(
        self, app: ASGIApp, max_bytes: int, timeout_s: float, deadline_s: float, metrics: Metrics
    ) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s
        self.deadline_s = deadline_s
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None:
            if not length.isdigit():
                await error_response(400, "Content-Length: expected a number of bytes")(scope, receive, send)
                return
            if int(length) > self.max_bytes:
                await error_response(413, f"body: {int(length)} bytes exceeds the limit of {self.max_bytes}")(
                    scope, receive, send
                )
                return
        seen = 0
        end = time.monotonic() + self.deadline_s
        late: BodyTimeoutError | None = None
        done = False

        async def counted() -> Message:
            nonlocal seen, late, done
            if late is not None:
                raise late
            if done:  # the body is in: what comes next is the disconnect, whenever it comes
                return await receive()
            left = end - time.monotonic()
            try:
                msg = await asyncio.wait_for(receive(), max(0.0, min(self.timeout_s, left)))
            except TimeoutError as exc:
                if left <= self.timeout_s:
                    late = BodyTimeoutError(
                        f"body: not received in full within the deadline of {self.deadline_s:g} s",
                        "body_deadline",
                    )
                else:
                    stalled = f"body: the upload stalled (nothing received for {self.timeout_s:g} s)"
                    late = BodyTimeoutError(stalled, "body_stalled")
                self.metrics.slow.labels(late.reason).inc()
                raise late from exc
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLargeError()
                done = not msg.get("more_body", False)
            return msg

        await self.app(scope, counted, send)


class Auth:
    """Resolves ``X-API-Key`` to a :class:`Principal` (in ``scope["gmac.principal"]``) and checks
    the role the matched route declares (:func:`service.deps.route_role`) before the route runs, so
    nothing of the body is parsed for a caller who may not send it. Keys: the bootstrap key of the
    settings (admin) and the hashed keys in the database; with neither, the service is open (every
    caller an admin). The matched route's path is put in ``scope["gmac.route"]`` so that a refused
    request is logged and counted under its route."""

    def __init__(
        self,
        app: ASGIApp,
        runtime: Runtime,
        bootstrap_key: str | None,
        timeout_s: float,
        deadline_s: float,
        insecure_open: bool,
        router: Any,
    ) -> None:
        self.app = app
        self.runtime = runtime
        self.router = router
        self.bootstrap_hash = hash_key(bootstrap_key) if bootstrap_key else None
        self.timeout_s = timeout_s
        self.deadline_s = deadline_s
        self.insecure_open = insecure_open
        self._open_until = 0.0  # monotonic time until which "no keys anywhere" is taken as known
        self._warned = -math.inf

    def resolve(self, given: str | None) -> Principal | None:
        if given:
            if self.bootstrap_hash is not None and hmac.compare_digest(hash_key(given), self.bootstrap_hash):
                return BOOTSTRAP
            row = self.runtime.store.key_by_secret(given)
            return Principal(row.id, row.tenant, row.role) if row is not None else None
        if self.bootstrap_hash is None and self.runtime.store.active_keys() == 0:
            self._open_until = time.monotonic() + OPEN_RECHECK_S
            return OPEN
        return None

    def open_known(self) -> bool:
        """No key anywhere, as checked less than OPEN_RECHECK_S ago (a laptop's requests then skip
        the database and the thread hop; a first key made with `gmac keys` applies within it)."""
        return self.bootstrap_hash is None and time.monotonic() < self._open_until

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        route = matched_route(self.router.routes, scope)
        if route is None or scope["path"] in OPEN_PATHS:
            await self.app(scope, receive, send)  # open, or a 404/405 that reads no body
            return
        scope["gmac.route"] = getattr(route, "path", None)
        headers = dict(scope["headers"])
        given = headers.get(b"x-api-key", b"").decode("latin-1") or None
        principal = (
            OPEN if given is None and self.open_known() else await run_in_threadpool(self.resolve, given)
        )
        denied: tuple[int, str] | None = None
        if principal is OPEN and not is_loopback_client(scope):
            if not self.insecure_open:
                denied = (
                    401,
                    "X-API-Key: this service has no keys, so it serves callers on its own machine "
                    "(loopback) only; make a key with `gmac keys create --role admin` and send it",
                )
            elif time.monotonic() - self._warned > OPEN_WARN_EVERY_S:
                self._warned = time.monotonic()
                log.warning(
                    "insecure open mode: %s %s from %s served without a key as admin (--insecure-open)",
                    scope["method"],
                    scope["path"],
                    (scope.get("client") or ("?", 0))[0],
                )
        if denied is None and principal is None:
            denied = (401, "X-API-Key: missing or wrong (this service needs an API key)")
        elif denied is None and principal is not None:
            why = refusal(principal, route_role(route, scope["method"]), scope["path"])
            if why is not None:
                denied = (403, why)
        if denied is not None:
            if headers.get(b"content-length", b"0") != b"0" or b"transfer-encoding" in headers:
                await drain(receive, self.timeout_s, self.deadline_s)
            await error_response(*denied)(scope, receive, send)
            return
        scope["gmac.principal"] = principal
        await self.app(scope, receive, send)


class AccessLog:
    """Outermost layer: a request id (the client's ``X-Request-ID`` if it is a plain token, else a
    new one; echoed back), one structured log line and a metrics observation per request, and a
    JSON 500 for an exception no route handled (logged with its traceback and the request id)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        given = dict(scope["headers"]).get(b"x-request-id", b"").decode("latin-1")
        rid = given if REQUEST_ID.fullmatch(given) else uuid.uuid4().hex[:16]
        scope["gmac.request_id"] = rid
        status = 0
        sent = 0
        started = False

        async def send_with_id(msg: Message) -> None:
            nonlocal status, sent, started
            if msg["type"] == "http.response.start":
                started = True
                status = int(msg["status"])
                extra = [(b"x-request-id", rid.encode()), *SECURITY_HEADERS]
                if scope["path"] in DOCS_PATHS:
                    extra.append((b"content-security-policy", DOCS_CSP))
                msg = {**msg, "headers": [*msg.get("headers", []), *extra]}
            elif msg["type"] == "http.response.body":
                sent += len(msg.get("body", b""))
            await send(msg)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception as exc:
            if started:
                raise
            if caused_by(exc, BodyTooLargeError):
                response = error_response(413, "body: exceeds the size limit")
            elif caused_by(exc, BodyTimeoutError):
                response = error_response(
                    408, "body: the upload stalled (nothing received within the request timeout)"
                )
            else:
                log.exception("request %s: %s %s failed", rid, scope["method"], scope["path"])
                response = error_response(
                    500, f"internal error (request id {rid}); the server log has the details"
                )
            await response(scope, receive, send_with_id)
        finally:
            seconds = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", None) or scope.get("gmac.route") or "unmatched"
            self.metrics.observe(scope["method"], route, status or 500, seconds)
            principal = scope.get("gmac.principal")
            if access_log.isEnabledFor(logging.INFO):
                access_log.info(
                    json.dumps(
                        {
                            "ts": round(time.time(), 3),
                            "request_id": rid,
                            "method": scope["method"],
                            "path": scope["path"],
                            "route": route,
                            "status": status or 500,
                            "ms": round(seconds * 1000, 2),
                            "bytes_out": sent,
                            "key": getattr(principal, "key_id", None),
                            "client": (scope.get("client") or ("", 0))[0],
                        }
                    )
                )
