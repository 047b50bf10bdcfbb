"""The blocking client of the GMAC service (``httpx.Client``)."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any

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

#: Statuses that ``wait`` rides out until its deadline (the service restarting or busy).
WAIT_TRANSIENT = frozenset({0, 429, 502, 503, 504})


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


class Client(ClientBase):
    """Blocking client of the GMAC calibration service.

    ``Client("http://127.0.0.1:8000", api_key=None, timeout=30.0, retries=5, backoff_s=0.2)``:
    ``timeout`` is per request (seconds); a request is retried at most ``retries`` times, on 429
    after the answer's ``Retry-After`` (default 1 s, at most 10 s) and on connection failures after
    an exponential backoff from ``backoff_s`` (at most 5 s). ``transport`` (optional) is handed to
    ``httpx.Client``, e.g. an ``httpx.WSGITransport`` or a custom one.

    Every method raises :class:`GmacError` for an error answer (``status_code`` the HTTP status,
    ``message`` the service's ``detail``) or for a service it could not reach (``status_code`` 0),
    and :class:`GmacArgumentError` for arguments refused before sending.
    """

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | None = 30.0,
        retries: int = 5,
        backoff_s: float = 0.2,
        *,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        super().__init__(base_url, api_key, timeout, retries, backoff_s)
        self._http = httpx.Client(
            base_url=self.base_url, headers=self._headers, timeout=timeout, transport=transport
        )

    # -- plumbing --------------------------------------------------------------------------------
    def _request(
        self,
        method: str,
        path: str,
        *,
        retries: int | None = None,
        timeout: float | None = None,
        **kwargs: Any,
    ) -> httpx.Response:
        """Send one request with the retry policy; a 2xx answer, or :class:`GmacError`."""
        what = f"{method} {path}"
        budget = self.retries if retries is None else retries
        if timeout is not None:
            kwargs["timeout"] = timeout
        attempt = 0
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                delay = self.retry_delay(attempt, budget, None, exc)
                if delay is None:
                    raise connection_error(exc, what, self.base_url, attempt + 1) from exc
            else:
                if response.is_success:
                    return response
                delay = self.retry_delay(attempt, budget, response, None)
                if delay is None:
                    raise error_from_response(response)
            time.sleep(delay)
            attempt += 1

    def _get_rig(self, rig_id: str, **kwargs: Any) -> Rig:
        path = f"/rigs/{segment('rig_id', rig_id)}"
        response = self._request("GET", path, **kwargs)
        rig = parse_model(Rig, parse_json(response, f"GET {path}"), response, f"GET {path}")
        self.remember_rig(rig)
        return rig

    def _rig_for_upload(self, rig_id: str) -> Rig:
        cached = self._cached_rig(rig_id)
        return cached if cached is not None else self._get_rig(rig_id)

    def _upload(self, rig_id: str, batch: PreparedBatch) -> BatchAck:
        path = f"/rigs/{segment('rig_id', rig_id)}/batches"
        key = new_idempotency_key()  # one per batch, the same across its retries
        meta, files = encode_prepared(batch, key)
        try:
            response = self._request("POST", path, data={"meta": json.dumps(meta)}, files=files)
        except GmacError as exc:
            if exc.status_code == 404:
                self.forget_rig(rig_id)
            raise
        ack = parse_model(BatchAck, parse_json(response, f"POST {path}"), response, f"POST {path}")
        self.note_ack(rig_id, ack.index)
        return ack

    def _pages(self, model: type[M], path: str, key: str, after: int) -> list[M]:
        """Every row of a paginated list, following ``next``."""
        out: list[M] = []
        while True:
            response = self._request("GET", path, params={"after": after})
            out += parse_list(model, response, key, f"GET {path}")
            nxt = parse_json(response, f"GET {path}").get("next")
            if not isinstance(nxt, int) or isinstance(nxt, bool) or nxt <= after:
                return out
            after = nxt

    # -- routes ----------------------------------------------------------------------------------
    def healthz(self) -> bool:
        """True when ``GET /healthz`` answers 200 ``{"status": "ok"}``; False otherwise (one try)."""
        try:
            response = self._request("GET", "/healthz", retries=0)
            body = response.json()
        except (GmacError, ValueError):
            return False
        return isinstance(body, dict) and body.get("status") == "ok"

    def create_rig(
        self,
        cameras: Sequence[RigCamera | Mapping[str, Any]],
        reference: str,
        prior: str = "features",
        name: str | None = None,
    ) -> Rig:
        """Create a rig (``POST /rigs``): ``cameras`` are ``{"id", "width", "height", "K"}`` objects,
        ``reference`` one of their ids, ``prior`` ``"features"`` or ``"scene"``."""
        body = rig_create_body(cameras, reference, prior, name)
        response = self._request("POST", "/rigs", json=body)
        rig = parse_model(Rig, parse_json(response, "POST /rigs"), response, "POST /rigs")
        self.remember_rig(rig)
        return rig

    def rigs(self) -> list[Rig]:
        """Every rig (``GET /rigs``)."""
        response = self._request("GET", "/rigs")
        out = parse_list(Rig, response, "rigs", "GET /rigs")
        for rig in out:
            self.remember_rig(rig)
        return out

    def rig(self, rig_id: str) -> Rig:
        """One rig with its batch counters and calibration version (``GET /rigs/{rig_id}``)."""
        return self._get_rig(rig_id)

    def delete_rig(self, rig_id: str) -> None:
        """Delete a rig and everything stored for it (``DELETE /rigs/{rig_id}``)."""
        self._request("DELETE", f"/rigs/{segment('rig_id', rig_id)}")
        self.forget_rig(rig_id)

    def submit_frames(
        self,
        rig_id: str,
        images: Mapping[str, Any],
        depths: Mapping[str, Any] | None = None,
        t: float = 0.0,
        priors: Mapping[str, Any] | None = None,
        *,
        color_order: ColorOrder = "rgb",
        depth_scale: Mapping[str, float] | None = None,
    ) -> BatchAck:
        """Upload one synchronized capture (``POST /rigs/{rig_id}/batches``).

        ``images``: per camera of the rig a ``uint8`` (H, W, 3) array in ``color_order`` (RGB by
        default) or (H, W) gray, or PNG/JPEG bytes sent as they are; ``depths`` (optional): float
        (H, W) metres, 0 = no depth (or 16-bit PNG / ``.npy`` float32 bytes; ``depth_scale`` gives the
        units per metre of 16-bit PNGs); ``priors`` (optional): 4x4 ``T_ref_cam`` per camera; ``t``:
        the capture time in seconds. Everything is checked against the rig's cameras before sending
        (the rig is fetched once and cached). Retries reuse one idempotency key, so the batch is
        stored once.
        """
        segment("rig_id", rig_id)
        batch = prepare_batch(images, depths, t, priors, color_order=color_order, depth_scale=depth_scale)
        rig = self._rig_for_upload(rig_id)
        check_against_rig(batch, rig.cameras, rig_id)
        return self._upload(rig_id, batch)

    def submit_scene(self, rig_id: str, path: str | os.PathLike[str]) -> list[BatchAck]:
        """Upload every frame of a ``gmac-scene/1`` folder, in order (the scene's priors go with the
        first frame). Every frame is checked against the rig before the first is sent."""
        segment("rig_id", rig_id)
        rig = self._rig_for_upload(rig_id)
        batches = prepare_scene(path, rig)
        return [self._upload(rig_id, batch) for batch in batches]

    def batch(self, rig_id: str, batch_id: str) -> BatchStatus:
        """Where one batch stands (``GET /rigs/{rig_id}/batches/{batch_id}``)."""
        path = f"/rigs/{segment('rig_id', rig_id)}/batches/{segment('batch_id', batch_id)}"
        response = self._request("GET", path)
        return parse_model(BatchStatus, parse_json(response, f"GET {path}"), response, f"GET {path}")

    def calibration(self, rig_id: str) -> Calibration:
        """The rig's current calibration (``GET /rigs/{rig_id}/calibration``; 404 before any)."""
        path = f"/rigs/{segment('rig_id', rig_id)}/calibration"
        response = self._request("GET", path)
        return parse_model(Calibration, parse_json(response, f"GET {path}"), response, f"GET {path}")

    def history(self, rig_id: str) -> list[HistoryEntry]:
        """Every calibration version of the rig (``GET /rigs/{rig_id}/calibration/history``)."""
        path = f"/rigs/{segment('rig_id', rig_id)}/calibration/history"
        return self._pages(HistoryEntry, path, "versions", 0)

    def events(self, rig_id: str) -> list[Event]:
        """What the service noticed about the rig, e.g. cameras that moved (``GET .../events``)."""
        path = f"/rigs/{segment('rig_id', rig_id)}/events"
        return self._pages(Event, path, "events", 0)

    def wait(
        self, rig_id: str, timeout: float = 120.0, poll_s: float = 0.2, raise_on_failure: bool = True
    ) -> Calibration:
        """Block until every acknowledged batch is folded in (``applied + failed == batches``) and a
        calibration exists (``version >= 1``), then return it.

        Polls ``GET /rigs/{rig_id}`` every ``poll_s`` seconds; connection failures and 429/502/503/504
        are ridden out until the deadline. Raises ``GmacError(408, "wait: ...")`` after ``timeout``
        seconds, and (``raise_on_failure``) :class:`BatchFailedError` as soon as a batch fails that
        this client sent since its last ``wait`` on the rig (without one: sent after this wait
        began), with the service's error.
        """
        segment("rig_id", rig_id)
        check_wait_args(timeout, poll_s)
        deadline = time.monotonic() + timeout
        rig: Rig | None = None
        last_error: GmacError | None = None
        since: int | None = None
        failed_seen = -1
        while True:
            remaining = deadline - time.monotonic()
            per_request = max(0.05, min(remaining, self.timeout if self.timeout is not None else remaining))
            try:
                rig = self._get_rig(rig_id, retries=0, timeout=per_request)
                last_error = None
            except GmacError as exc:
                if exc.status_code not in WAIT_TRANSIENT:
                    raise
                last_error = exc
            else:
                if since is None:
                    since = self.watch_from(rig_id, rig.batches)
                if raise_on_failure and rig.failed != failed_seen and rig.failed > 0:
                    failed_seen = rig.failed
                    path = f"/rigs/{rig_id}/batches"
                    params = {"status": "failed", "after": since - 1}
                    try:
                        response = self._request("GET", path, params=params, retries=0, timeout=per_request)
                    except GmacError as exc:
                        if exc.status_code != 404:  # 404: a service without the batch listing
                            raise
                    else:
                        failure = failed_batch_error(rig_id, parse_json(response, f"GET {path}"), since)
                        if failure is not None:
                            raise failure
                if rig.settled:
                    return self.calibration(rig_id)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise wait_timeout_error(rig_id, timeout, rig, last_error)
            time.sleep(min(poll_s, remaining))

    # -- lifetime --------------------------------------------------------------------------------
    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.base_url!r})"
