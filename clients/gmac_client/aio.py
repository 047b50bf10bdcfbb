"""The asyncio client of the GMAC service (``httpx.AsyncClient``): the calls of
:mod:`gmac_client._core`, performed with asyncio; it mirrors :class:`~gmac_client.Client`."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any

import httpx

from gmac_client import _core
from gmac_client._base import ClientBase
from gmac_client._core import Call, Op, Send, Sleep, T
from gmac_client.encoding import ColorOrder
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
    async def _perform(self, op: Op) -> Any:
        if isinstance(op, Send):
            return await self._http.request(op.method, op.path, **op.kwargs)
        if isinstance(op, Sleep):
            await asyncio.sleep(op.seconds)
            return None
        return await asyncio.to_thread(op.fn, *op.args)

    async def _run(self, call: Call[T]) -> T:
        """The async twin of :func:`gmac_client._core.drive`: an exception of ``_perform`` is
        thrown into the call at its ``yield``."""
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
                outcome = await self._perform(op)
            except Exception as exc:  # handed to the call, which decides
                error = exc

    # -- routes ----------------------------------------------------------------------------------
    async def healthz(self) -> bool:
        """True when ``GET /healthz`` answers 200 ``{"status": "ok"}``; False otherwise (one try)."""
        return await self._run(_core.healthz(self))

    async def create_rig(
        self,
        cameras: Sequence[RigCamera | Mapping[str, Any]],
        reference: str,
        prior: str = "features",
        name: str | None = None,
    ) -> Rig:
        """Create a rig (``POST /rigs``): ``cameras`` are ``{"id", "width", "height", "K"}`` objects,
        ``reference`` one of their ids, ``prior`` ``"features"`` or ``"scene"``."""
        return await self._run(_core.create_rig(self, cameras, reference, prior, name))

    async def rigs(self) -> list[Rig]:
        """Every rig (``GET /rigs``)."""
        return await self._run(_core.rigs(self))

    async def rig(self, rig_id: str) -> Rig:
        """One rig with its batch counters and calibration version (``GET /rigs/{rig_id}``)."""
        return await self._run(_core.get_rig(self, rig_id))

    async def delete_rig(self, rig_id: str) -> None:
        """Delete a rig and everything stored for it (``DELETE /rigs/{rig_id}``)."""
        await self._run(_core.delete_rig(self, rig_id))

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
        """Upload one synchronized capture (``POST /rigs/{rig_id}/batches``).

        ``images``: per camera of the rig a ``uint8`` (H, W, 3) array in ``color_order`` (RGB by
        default) or (H, W) gray, or PNG/JPEG bytes sent as they are; ``depths`` (optional): float
        (H, W) metres, 0 = no depth (or 16-bit PNG / ``.npy`` float32 bytes; ``depth_scale`` gives the
        units per metre of 16-bit PNGs); ``priors`` (optional): 4x4 ``T_ref_cam`` per camera; ``t``:
        the capture time in seconds. Everything is checked against the rig's cameras before sending
        (the rig is fetched once and cached). Retries reuse one idempotency key, so the batch is
        stored once.
        """
        return await self._run(
            _core.submit_frames(self, rig_id, images, depths, t, priors, color_order, depth_scale)
        )

    async def submit_scene(self, rig_id: str, path: str | os.PathLike[str]) -> list[BatchAck]:
        """Upload every frame of a ``gmac-scene/1`` folder, in order (the scene's priors go with the
        first frame). Every frame is checked against the rig before the first is sent."""
        return await self._run(_core.submit_scene(self, rig_id, path))

    async def batch(self, rig_id: str, batch_id: str) -> BatchStatus:
        """Where one batch stands (``GET /rigs/{rig_id}/batches/{batch_id}``)."""
        return await self._run(_core.batch(self, rig_id, batch_id))

    async def calibration(self, rig_id: str) -> Calibration:
        """The rig's current calibration (``GET /rigs/{rig_id}/calibration``; 404 before any)."""
        return await self._run(_core.calibration(self, rig_id))

    async def history(self, rig_id: str) -> list[HistoryEntry]:
        """Every calibration version of the rig (``GET /rigs/{rig_id}/calibration/history``)."""
        return await self._run(_core.history(self, rig_id))

    async def events(self, rig_id: str) -> list[Event]:
        """What the service noticed about the rig, e.g. cameras that moved (``GET .../events``)."""
        return await self._run(_core.events(self, rig_id))

    async def wait(
        self, rig_id: str, timeout: float = 120.0, poll_s: float = 0.2, raise_on_failure: bool = True
    ) -> Calibration:
        """Wait (``asyncio.sleep``) until every acknowledged batch is folded in (``applied + failed ==
        batches``) and a calibration exists (``version >= 1``), then return it.

        Polls ``GET /rigs/{rig_id}`` every ``poll_s`` seconds; connection failures and 429/502/503/504
        are ridden out until the deadline. Raises ``GmacError(408, "wait: ...")`` after ``timeout``
        seconds, and (``raise_on_failure``) :class:`BatchFailedError` as soon as a batch fails that
        this client sent since its last ``wait`` on the rig (without one: sent after this wait
        began), with the service's error.
        """
        return await self._run(_core.wait(self, rig_id, timeout, poll_s, raise_on_failure))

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
