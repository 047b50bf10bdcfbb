"""Every SDK call, written once, for both :class:`~gmac_client.Client` and
:class:`~gmac_client.AsyncClient`.

Each call is a generator that builds its requests, reads the answers and keeps the client's state,
and does no I/O itself: it yields what it needs done, one operation at a time, and is sent the
outcome back (or has the transport's exception thrown in at the ``yield``):

- :class:`Send`: one HTTP request (the outcome is the ``httpx.Response``);
- :class:`Sleep`: a pause between retries or polls;
- :class:`Offload`: CPU work (PNG encoding, reading a scene folder) that the async client runs in a
  worker thread so that it does not block the event loop.

The sync client performs these with ``httpx.Client`` and ``time.sleep``, the async one with
``httpx.AsyncClient``, ``asyncio.sleep`` and ``asyncio.to_thread`` (:func:`drive` and
``AsyncClient._run``). So the retry policy, the pagination, ``wait`` and every route's request and
parsing exist once; the two clients only carry the public signatures.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import httpx

from gmac_client._base import (
    ClientBase,
    M,
    connection_error,
    error_from_response,
    failed_batch_error,
    parse_json,
    parse_list,
    parse_model,
    rig_create_body,
    segment,
    wait_timeout_error,
)
from gmac_client._scene import prepare_scene
from gmac_client.encoding import (
    ColorOrder,
    PreparedBatch,
    check_against_rig,
    encode_prepared,
    new_idempotency_key,
    prepare_batch,
)
from gmac_client.errors import GmacArgumentError, GmacError
from gmac_client.models import BatchAck, BatchStatus, Calibration, Event, HistoryEntry, Rig, RigCamera

T = TypeVar("T")

#: Statuses that ``wait`` rides out until its deadline (the service restarting or busy).
WAIT_TRANSIENT = frozenset({0, 429, 502, 503, 504})


@dataclass(frozen=True)
class Send:
    """One HTTP request: ``httpx.Client.request(method, path, **kwargs)``."""

    method: str
    path: str
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Sleep:
    """Pause for ``seconds``."""

    seconds: float


@dataclass(frozen=True)
class Offload:
    """``fn(*args)``: CPU-bound work, run in a worker thread by the async client."""

    fn: Callable[..., Any]
    args: tuple[Any, ...]


Op = Send | Sleep | Offload
#: A call: yields operations, is sent their outcomes, returns the call's result.
Call = Generator[Op, Any, T]


def drive(call: Call[T], perform: Callable[[Op], Any]) -> T:
    """Run ``call`` to its result with a blocking ``perform`` (the sync client's driver).

    An exception raised by ``perform`` is thrown into the call at its ``yield``, so the call's own
    ``try`` (the retry policy) sees transport errors exactly as a direct ``request`` would."""
    outcome: Any = None
    error: Exception | None = None
    while True:
        try:
            op = call.throw(error) if error is not None else call.send(outcome)
        except StopIteration as stop:
            result: T = stop.value
            return result
        outcome, error = None, None
        try:
            outcome = perform(op)
        except Exception as exc:  # handed to the call, which decides
            error = exc


# -- plumbing ------------------------------------------------------------------------------------
def check_wait_args(timeout: float, poll_s: float) -> None:
    """Refuse a negative or non-finite ``timeout`` and a non-positive ``poll_s``."""
    if (
        isinstance(timeout, bool)
        or not isinstance(timeout, int | float)
        or not math.isfinite(timeout)
        or timeout < 0
    ):
        raise GmacArgumentError(f"timeout: expected a finite number of seconds >= 0, got {timeout!r}")
    if (
        isinstance(poll_s, bool)
        or not isinstance(poll_s, int | float)
        or not math.isfinite(poll_s)
        or poll_s <= 0
    ):
        raise GmacArgumentError(f"poll_s: expected a positive number of seconds, got {poll_s!r}")


def request(
    c: ClientBase,
    method: str,
    path: str,
    *,
    retries: int | None = None,
    timeout: float | None = None,
    **kwargs: Any,
) -> Call[httpx.Response]:
    """Send one request with the retry policy; a 2xx answer, or :class:`GmacError`."""
    what = f"{method} {path}"
    budget = c.retries if retries is None else retries
    if timeout is not None:
        kwargs["timeout"] = timeout
    attempt = 0
    while True:
        try:
            response: httpx.Response = yield Send(method, path, kwargs)
        except httpx.TransportError as exc:
            delay = c.retry_delay(attempt, budget, None, exc)
            if delay is None:
                raise connection_error(exc, what, c.base_url, attempt + 1) from exc
        else:
            if response.is_success:
                return response
            delay = c.retry_delay(attempt, budget, response, None)
            if delay is None:
                raise error_from_response(response)
        yield Sleep(delay)
        attempt += 1


def get_model(c: ClientBase, model: type[M], path: str, **kwargs: Any) -> Call[M]:
    """``GET path``, its JSON answer validated as ``model``."""
    response = yield from request(c, "GET", path, **kwargs)
    return parse_model(model, parse_json(response, f"GET {path}"), response, f"GET {path}")


def get_rig(c: ClientBase, rig_id: str, **kwargs: Any) -> Call[Rig]:
    rig = yield from get_model(c, Rig, f"/rigs/{segment('rig_id', rig_id)}", **kwargs)
    c.remember_rig(rig)
    return rig


def rig_for_upload(c: ClientBase, rig_id: str) -> Call[Rig]:
    cached = c._cached_rig(rig_id)
    if cached is not None:
        return cached
    return (yield from get_rig(c, rig_id))


def upload(c: ClientBase, rig_id: str, batch: PreparedBatch) -> Call[BatchAck]:
    path = f"/rigs/{segment('rig_id', rig_id)}/batches"
    key = new_idempotency_key()  # one per batch, the same across its retries
    meta, files = yield Offload(encode_prepared, (batch, key))
    try:
        response = yield from request(c, "POST", path, data={"meta": json.dumps(meta)}, files=files)
    except GmacError as exc:
        if exc.status_code == 404:
            c.forget_rig(rig_id)
        raise
    ack = parse_model(BatchAck, parse_json(response, f"POST {path}"), response, f"POST {path}")
    c.note_ack(rig_id, ack.index)
    return ack


def pages(c: ClientBase, model: type[M], path: str, key: str, after: int = 0) -> Call[list[M]]:
    """Every row of a paginated list, following ``next``."""
    out: list[M] = []
    while True:
        response = yield from request(c, "GET", path, params={"after": after})
        out += parse_list(model, response, key, f"GET {path}")
        nxt = parse_json(response, f"GET {path}").get("next")
        if not isinstance(nxt, int) or isinstance(nxt, bool) or nxt <= after:
            return out
        after = nxt


# -- the routes ----------------------------------------------------------------------------------
def healthz(c: ClientBase) -> Call[bool]:
    try:
        response = yield from request(c, "GET", "/healthz", retries=0)
        body = response.json()
    except (GmacError, ValueError):
        return False
    return isinstance(body, dict) and body.get("status") == "ok"


def create_rig(
    c: ClientBase,
    cameras: Sequence[RigCamera | Mapping[str, Any]],
    reference: str,
    prior: str,
    name: str | None,
) -> Call[Rig]:
    body = rig_create_body(cameras, reference, prior, name)
    response = yield from request(c, "POST", "/rigs", json=body)
    rig = parse_model(Rig, parse_json(response, "POST /rigs"), response, "POST /rigs")
    c.remember_rig(rig)
    return rig


def rigs(c: ClientBase) -> Call[list[Rig]]:
    response = yield from request(c, "GET", "/rigs")
    out = parse_list(Rig, response, "rigs", "GET /rigs")
    for rig in out:
        c.remember_rig(rig)
    return out


def delete_rig(c: ClientBase, rig_id: str) -> Call[None]:
    yield from request(c, "DELETE", f"/rigs/{segment('rig_id', rig_id)}")
    c.forget_rig(rig_id)


def submit_frames(
    c: ClientBase,
    rig_id: str,
    images: Mapping[str, Any],
    depths: Mapping[str, Any] | None,
    t: float,
    priors: Mapping[str, Any] | None,
    color_order: ColorOrder,
    depth_scale: Mapping[str, float] | None,
) -> Call[BatchAck]:
    segment("rig_id", rig_id)
    batch = prepare_batch(images, depths, t, priors, color_order=color_order, depth_scale=depth_scale)
    rig = yield from rig_for_upload(c, rig_id)
    check_against_rig(batch, rig.cameras, rig_id)
    return (yield from upload(c, rig_id, batch))


def submit_scene(c: ClientBase, rig_id: str, path: str | os.PathLike[str]) -> Call[list[BatchAck]]:
    segment("rig_id", rig_id)
    rig = yield from rig_for_upload(c, rig_id)
    batches = yield Offload(prepare_scene, (path, rig))
    acks: list[BatchAck] = []
    for batch in batches:
        acks.append((yield from upload(c, rig_id, batch)))
    return acks


def batch(c: ClientBase, rig_id: str, batch_id: str) -> Call[BatchStatus]:
    path = f"/rigs/{segment('rig_id', rig_id)}/batches/{segment('batch_id', batch_id)}"
    return (yield from get_model(c, BatchStatus, path))


def calibration(c: ClientBase, rig_id: str) -> Call[Calibration]:
    return (yield from get_model(c, Calibration, f"/rigs/{segment('rig_id', rig_id)}/calibration"))


def history(c: ClientBase, rig_id: str) -> Call[list[HistoryEntry]]:
    path = f"/rigs/{segment('rig_id', rig_id)}/calibration/history"
    return (yield from pages(c, HistoryEntry, path, "versions"))


def events(c: ClientBase, rig_id: str) -> Call[list[Event]]:
    return (yield from pages(c, Event, f"/rigs/{segment('rig_id', rig_id)}/events", "events"))


def wait(
    c: ClientBase, rig_id: str, timeout: float, poll_s: float, raise_on_failure: bool
) -> Call[Calibration]:
    """Poll ``GET /rigs/{rig_id}`` until every acknowledged batch is folded in and a calibration
    exists; see :meth:`gmac_client.Client.wait`."""
    segment("rig_id", rig_id)
    check_wait_args(timeout, poll_s)
    deadline = time.monotonic() + timeout
    rig: Rig | None = None
    last_error: GmacError | None = None
    since: int | None = None
    failed_seen = -1
    while True:
        remaining = deadline - time.monotonic()
        per_request = max(0.05, min(remaining, c.timeout if c.timeout is not None else remaining))
        try:
            rig = yield from get_rig(c, rig_id, retries=0, timeout=per_request)
            last_error = None
        except GmacError as exc:
            if exc.status_code not in WAIT_TRANSIENT:
                raise
            last_error = exc
        else:
            if since is None:
                since = c.watch_from(rig_id, rig.batches)
            if raise_on_failure and rig.failed != failed_seen and rig.failed > 0:
                failed_seen = rig.failed
                path = f"/rigs/{rig_id}/batches"
                params = {"status": "failed", "after": since - 1}
                try:
                    response = yield from request(
                        c, "GET", path, params=params, retries=0, timeout=per_request
                    )
                except GmacError as exc:
                    if exc.status_code != 404:  # 404: a service without the batch listing
                        raise
                else:
                    failure = failed_batch_error(rig_id, parse_json(response, f"GET {path}"), since)
                    if failure is not None:
                        raise failure
            if rig.settled:
                return (yield from calibration(c, rig_id))
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise wait_timeout_error(rig_id, timeout, rig, last_error)
        yield Sleep(min(poll_s, remaining))
