"""The asyncio client of the GMAC service (``httpx.AsyncClient``); it mirrors :class:`Client`."""

from __future__ import annotations

import asyncio
import json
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
from gmac_client.client import WAIT_TRANSIENT, check_wait_args
from gmac_client.encoding import (
    ColorOrder,
    PreparedBatch,
    check_against_rig,
    encode_prepared,
    new_idempotency_key,
    prepare_batch,
)
from gmac_client.errors import GmacError
from gmac_client.models import BatchAck, BatchStatus, Calibration, Event, HistoryEntry, Rig, RigCamera


class AsyncClient(ClientBase):
    """Asyncio client of the GMAC calibration service: every method of :class:`Client` as a
    coroutine, with the same arguments, retries and errors. Use ``async with AsyncClient(...) as c:``
    or ``await c.close()``. PNG encoding and scene loading run in a worker thread."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | None = 30.0,
        retries: int = 5,
        backoff_s: float = 0.2,
        *,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        super().__init__(base_url, api_key, timeout, retries, backoff_s)
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=self._headers, timeout=timeout, transport=transport
        )

    # -- plumbing --------------------------------------------------------------------------------
    async def _request(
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
                response = await self._http.request(method, path, **kwargs)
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
            await asyncio.sleep(delay)
            attempt += 1

    async def _get_rig(self, rig_id: str, **kwargs: Any) -> Rig:
        path = f"/rigs/{segment('rig_id', rig_id)}"
        response = await self._request("GET", path, **kwargs)
        rig = parse_model(Rig, parse_json(response, f"GET {path}"), response, f"GET {path}")
        self.remember_rig(rig)
        return rig

    async def _rig_for_upload(self, rig_id: str) -> Rig:
        cached = self._cached_rig(rig_id)
        return cached if cached is not None else await self._get_rig(rig_id)

    async def _upload(self, rig_id: str, batch: PreparedBatch) -> BatchAck:
        path = f"/rigs/{segment('rig_id', rig_id)}/batches"
        key = new_idempotency_key()  # one per batch, the same across its retries
        meta, files = await asyncio.to_thread(encode_prepared, batch, key)
        try:
            response = await self._request("POST", path, data={"meta": json.dumps(meta)}, files=files)
        except GmacError as exc:
            if exc.status_code == 404:
                self.forget_rig(rig_id)
            raise
        ack = parse_model(BatchAck, parse_json(response, f"POST {path}"), response, f"POST {path}")
        self.note_ack(rig_id, ack.index)
        return ack

    async def _pages(self, model: type[M], path: str, key: str, after: int) -> list[M]:
        """Every row of a paginated list, following ``next``."""
        out: list[M] = []
        while True:
            response = await self._request("GET", path, params={"after": after})
            out += parse_list(model, response, key, f"GET {path}")
            nxt = parse_json(response, f"GET {path}").get("next")
            if not isinstance(nxt, int) or isinstance(nxt, bool) or nxt <= after:
                return out
            after = nxt

    # -- routes ----------------------------------------------------------------------------------
    async def healthz(self) -> bool:
        """True when ``GET /healthz`` answers 200 ``{"status": "ok"}``; False otherwise (one try)."""
        try:
            response = await self._request("GET", "/healthz", retries=0)
            body = response.json()
        except (GmacError, ValueError):
            return False
        return isinstance(body, dict) and body.get("status") == "ok"

    async def create_rig(
        self,
        cameras: Sequence[RigCamera | Mapping[str, Any]],
        reference: str,
        prior: str = "features",
        name: str | None = None,
    ) -> Rig:
        """Create a rig (``POST /rigs``); see :meth:`Client.create_rig`."""
        body = rig_create_body(cameras, reference, prior, name)
        response = await self._request("POST", "/rigs", json=body)
        rig = parse_model(Rig, parse_json(response, "POST /rigs"), response, "POST /rigs")
        self.remember_rig(rig)
        return rig

    async def rigs(self) -> list[Rig]:
        """Every rig (``GET /rigs``)."""
        response = await self._request("GET", "/rigs")
        out = parse_list(Rig, response, "rigs", "GET /rigs")
        for rig in out:
            self.remember_rig(rig)
        return out

    async def rig(self, rig_id: str) -> Rig:
        """One rig (``GET /rigs/{rig_id}``)."""
        return await self._get_rig(rig_id)

    async def delete_rig(self, rig_id: str) -> None:
        """Delete a rig (``DELETE /rigs/{rig_id}``)."""
        await self._request("DELETE", f"/rigs/{segment('rig_id', rig_id)}")
        self.forget_rig(rig_id)

    async def submit_frames(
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
        """Upload one synchronized capture; see :meth:`Client.submit_frames`."""
        segment("rig_id", rig_id)
        batch = prepare_batch(images, depths, t, priors, color_order=color_order, depth_scale=depth_scale)
        rig = await self._rig_for_upload(rig_id)
        check_against_rig(batch, rig.cameras, rig_id)
        return await self._upload(rig_id, batch)

    async def submit_scene(self, rig_id: str, path: str | os.PathLike[str]) -> list[BatchAck]:
        """Upload every frame of a ``gmac-scene/1`` folder, in order; see :meth:`Client.submit_scene`."""
        segment("rig_id", rig_id)
        rig = await self._rig_for_upload(rig_id)
        batches = await asyncio.to_thread(prepare_scene, path, rig)
        return [await self._upload(rig_id, batch) for batch in batches]

    async def batch(self, rig_id: str, batch_id: str) -> BatchStatus:
        """Where one batch stands (``GET /rigs/{rig_id}/batches/{batch_id}``)."""
        path = f"/rigs/{segment('rig_id', rig_id)}/batches/{segment('batch_id', batch_id)}"
        response = await self._request("GET", path)
        return parse_model(BatchStatus, parse_json(response, f"GET {path}"), response, f"GET {path}")

    async def calibration(self, rig_id: str) -> Calibration:
        """The rig's current calibration (``GET /rigs/{rig_id}/calibration``)."""
        path = f"/rigs/{segment('rig_id', rig_id)}/calibration"
        response = await self._request("GET", path)
        return parse_model(Calibration, parse_json(response, f"GET {path}"), response, f"GET {path}")

    async def history(self, rig_id: str) -> list[HistoryEntry]:
        """Every calibration version of the rig."""
        path = f"/rigs/{segment('rig_id', rig_id)}/calibration/history"
        return await self._pages(HistoryEntry, path, "versions", 0)

    async def events(self, rig_id: str) -> list[Event]:
        """What the service noticed about the rig."""
        path = f"/rigs/{segment('rig_id', rig_id)}/events"
        return await self._pages(Event, path, "events", 0)

    async def wait(
        self, rig_id: str, timeout: float = 120.0, poll_s: float = 0.2, raise_on_failure: bool = True
    ) -> Calibration:
        """Wait (``asyncio.sleep``) until the rig is settled, then return its calibration; see
        :meth:`Client.wait`. Raises ``GmacError(408, "wait: ...")`` after ``timeout`` seconds."""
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
                rig = await self._get_rig(rig_id, retries=0, timeout=per_request)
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
                        response = await self._request(
                            "GET", path, params=params, retries=0, timeout=per_request
                        )
                    except GmacError as exc:
                        if exc.status_code != 404:  # 404: a service without the batch listing
                            raise
                    else:
                        failure = failed_batch_error(rig_id, parse_json(response, f"GET {path}"), since)
                        if failure is not None:
                            raise failure
                if rig.settled:
                    return await self.calibration(rig_id)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise wait_timeout_error(rig_id, timeout, rig, last_error)
            await asyncio.sleep(min(poll_s, remaining))

    # -- lifetime --------------------------------------------------------------------------------
    async def close(self) -> None:
        """Close the connection pool."""
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    def __repr__(self) -> str:
        return f"AsyncClient({self.base_url!r})"
