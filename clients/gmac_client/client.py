"""The blocking client of the GMAC service (``httpx.Client``): the calls of
:mod:`gmac_client._core`, performed with blocking I/O."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any

import httpx

from gmac_client import _core
from gmac_client._base import ClientBase
from gmac_client._core import WAIT_TRANSIENT, Call, Op, Send, Sleep, T, check_wait_args
from gmac_client.encoding import ColorOrder
from gmac_client.models import BatchAck, BatchStatus, Calibration, Event, HistoryEntry, Rig, RigCamera

__all__ = ["WAIT_TRANSIENT", "Client", "check_wait_args"]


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
    def _perform(self, op: Op) -> Any:
        if isinstance(op, Send):
            return self._http.request(op.method, op.path, **op.kwargs)
        if isinstance(op, Sleep):
            time.sleep(op.seconds)
            return None
        return op.fn(*op.args)

    def _run(self, call: Call[T]) -> T:
        return _core.drive(call, self._perform)

    # -- routes ----------------------------------------------------------------------------------
    def healthz(self) -> bool:
        """True when ``GET /healthz`` answers 200 ``{"status": "ok"}``; False otherwise (one try)."""
        return self._run(_core.healthz(self))

    def create_rig(
        self,
        cameras: Sequence[RigCamera | Mapping[str, Any]],
        reference: str,
        prior: str = "features",
        name: str | None = None,
    ) -> Rig:
        """Create a rig (``POST /rigs``): ``cameras`` are ``{"id", "width", "height", "K"}`` objects,
        ``reference`` one of their ids, ``prior`` ``"features"`` or ``"scene"``."""
        return self._run(_core.create_rig(self, cameras, reference, prior, name))

    def rigs(self) -> list[Rig]:
        """Every rig (``GET /rigs``)."""
        return self._run(_core.rigs(self))

    def rig(self, rig_id: str) -> Rig:
        """One rig with its batch counters and calibration version (``GET /rigs/{rig_id}``)."""
        return self._run(_core.get_rig(self, rig_id))

    def delete_rig(self, rig_id: str) -> None:
        """Delete a rig and everything stored for it (``DELETE /rigs/{rig_id}``)."""
        self._run(_core.delete_rig(self, rig_id))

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
        return self._run(
            _core.submit_frames(self, rig_id, images, depths, t, priors, color_order, depth_scale)
        )

    def submit_scene(self, rig_id: str, path: str | os.PathLike[str]) -> list[BatchAck]:
        """Upload every frame of a ``gmac-scene/1`` folder, in order (the scene's priors go with the
        first frame). Every frame is checked against the rig before the first is sent."""
        return self._run(_core.submit_scene(self, rig_id, path))

    def batch(self, rig_id: str, batch_id: str) -> BatchStatus:
        """Where one batch stands (``GET /rigs/{rig_id}/batches/{batch_id}``)."""
        return self._run(_core.batch(self, rig_id, batch_id))

    def calibration(self, rig_id: str) -> Calibration:
        """The rig's current calibration (``GET /rigs/{rig_id}/calibration``; 404 before any)."""
        return self._run(_core.calibration(self, rig_id))

    def history(self, rig_id: str) -> list[HistoryEntry]:
        """Every calibration version of the rig (``GET /rigs/{rig_id}/calibration/history``)."""
        return self._run(_core.history(self, rig_id))

    def events(self, rig_id: str) -> list[Event]:
        """What the service noticed about the rig, e.g. cameras that moved (``GET .../events``)."""
        return self._run(_core.events(self, rig_id))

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
        return self._run(_core.wait(self, rig_id, timeout, poll_s, raise_on_failure))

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
