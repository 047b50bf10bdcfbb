"""What :class:`Client` and :class:`AsyncClient` share: settings, the rig camera cache, the retry
policy, request bodies and the reading of answers. No I/O happens here."""

from __future__ import annotations

import email.utils
import json
import math
import numbers
import re
import time
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar
from urllib.parse import quote

import httpx
import numpy as np
from pydantic import BaseModel, ValidationError

from gmac_client.errors import BatchFailedError, GmacArgumentError, GmacError
from gmac_client.models import BatchStatus, Rig, RigCamera

M = TypeVar("M", bound=BaseModel)

#: Transport failures retried with exponential backoff (the request may not have reached the
#: service, or its answer was lost; batch uploads carry an idempotency key, so this is safe).
RETRYABLE_ERRORS: tuple[type[Exception], ...] = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.ReadError,
    httpx.RemoteProtocolError,
    httpx.WriteError,
    httpx.PoolTimeout,
    httpx.ReadTimeout,
)
MAX_BACKOFF_S = 5.0
DEFAULT_RETRY_AFTER_S = 1.0
MAX_RETRY_AFTER_S = 10.0
PRIORS = ("features", "scene")
_CAMERA_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def retry_after_s(response: httpx.Response) -> float:
    """Seconds to wait before retrying a 429: its ``Retry-After`` (seconds or an HTTP date),
    1 when absent or unreadable, at most 10."""
    raw = response.headers.get("Retry-After")
    if raw is None:
        return DEFAULT_RETRY_AFTER_S
    raw = raw.strip()
    try:
        seconds = float(raw)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(raw)
        except (TypeError, ValueError, IndexError):
            return DEFAULT_RETRY_AFTER_S
        if when is None:
            return DEFAULT_RETRY_AFTER_S
        seconds = when.timestamp() - time.time()
    if not math.isfinite(seconds):
        return DEFAULT_RETRY_AFTER_S
    return min(max(seconds, 0.0), MAX_RETRY_AFTER_S)


def error_from_response(response: httpx.Response) -> GmacError:
    """The :class:`GmacError` of a non-2xx answer; its message is the service's ``detail``."""
    message: str
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and "detail" in body:
        detail = body["detail"]
        message = detail if isinstance(detail, str) else json.dumps(detail)
    else:
        text = response.text.strip()
        message = text[:500] if text else (response.reason_phrase or "error")
    return GmacError(response.status_code, message)


def connection_error(exc: Exception, what: str, base_url: str, attempts: int) -> GmacError:
    """The :class:`GmacError` (status 0) of a transport failure after ``attempts`` attempts."""
    tries = "1 attempt" if attempts == 1 else f"{attempts} attempts"
    detail = str(exc) or type(exc).__name__
    return GmacError(0, f"{what}: could not reach {base_url} ({type(exc).__name__}: {detail}) after {tries}")


def parse_json(response: httpx.Response, what: str) -> Any:
    """The JSON body of a successful answer, or :class:`GmacError` if it is not JSON."""
    try:
        return response.json()
    except ValueError as exc:
        raise GmacError(
            response.status_code, f"{what}: expected a JSON answer, got {response.text!r:.80}"
        ) from exc


def parse_model(model: type[M], data: Any, response: httpx.Response, what: str) -> M:
    """``data`` validated as ``model``, or :class:`GmacError` naming what did not match."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise GmacError(
            response.status_code, f"{what}: unexpected answer for {model.__name__}: {exc}"
        ) from exc


def parse_list(model: type[M], response: httpx.Response, key: str, what: str) -> list[M]:
    """The list under ``key`` of a JSON answer, each item validated as ``model``."""
    body = parse_json(response, what)
    if not isinstance(body, dict) or not isinstance(body.get(key), list):
        raise GmacError(response.status_code, f"{what}: expected an object with a list '{key}'")
    return [parse_model(model, item, response, what) for item in body[key]]


def segment(name: str, value: Any) -> str:
    """A path segment (rig or batch id), checked and percent-encoded."""
    if not isinstance(value, str) or not value:
        raise GmacArgumentError(f"{name}: expected a non-empty string, got {value!r:.60}")
    return quote(value, safe="")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _check_K(name: str, K: Any) -> list[list[float]]:
    try:
        arr = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GmacArgumentError(f"{name}: expected a 3x3 numeric matrix [[f,0,cx],[0,f,cy],[0,0,1]]") from exc
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        raise GmacArgumentError(
            f"{name}: expected a 3x3 matrix of finite numbers [[f,0,cx],[0,f,cy],[0,0,1]], "
            f"got shape {arr.shape}"
        )
    out: list[list[float]] = arr.tolist()
    return out


def rig_create_body(
    cameras: Sequence[RigCamera | Mapping[str, Any]], reference: str, prior: str, name: str | None
) -> dict[str, Any]:
    """The ``RigCreate`` JSON body, after checking what can be checked locally."""
    if isinstance(cameras, str | bytes) or not isinstance(cameras, Sequence) or not cameras:
        raise GmacArgumentError("cameras: expected a non-empty list of {id, width, height, K} objects")
    body_cams: list[dict[str, Any]] = []
    seen: set[str] = set()
    for n, cam in enumerate(cameras):
        where = f"cameras[{n}]"
        doc = cam.model_dump() if isinstance(cam, RigCamera) else cam
        if not isinstance(doc, Mapping):
            raise GmacArgumentError(f"{where}: expected an object with id, width, height and K")
        for key in ("id", "width", "height", "K"):
            if key not in doc:
                raise GmacArgumentError(f"{where}: missing required field '{key}'")
        cid = doc["id"]
        if not isinstance(cid, str) or not _CAMERA_ID.fullmatch(cid):
            raise GmacArgumentError(
                f"{where}.id: expected 1-64 characters of [A-Za-z0-9_.-], got {cid!r:.70}"
            )
        if cid in seen:
            raise GmacArgumentError(f"{where}.id: duplicate camera id {cid!r}")
        seen.add(cid)
        for key in ("width", "height"):
            v = doc[key]
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or int(v) < 1:
                raise GmacArgumentError(f"{where}.{key}: expected a positive integer, got {v!r:.60}")
        entry = {str(k): _jsonable(v) for k, v in doc.items()}
        entry.update(id=cid, width=int(doc["width"]), height=int(doc["height"]))
        entry["K"] = _check_K(f"{where}.K", doc["K"])
        body_cams.append(entry)
    if reference not in seen:
        raise GmacArgumentError(
            f"reference: expected one of the camera ids {sorted(seen)}, got {reference!r:.70}"
        )
    if prior not in PRIORS:
        raise GmacArgumentError(f"prior: expected one of {list(PRIORS)}, got {prior!r:.70}")
    body: dict[str, Any] = {"cameras": body_cams, "reference": reference, "prior": prior}
    if name is not None:
        if not isinstance(name, str):
            raise GmacArgumentError(f"name: expected a string or None, got {name!r:.60}")
        body["name"] = name
    return body


def failed_batch_error(rig_id: str, body: Any, since: int) -> BatchFailedError | None:
    """The error for the first failed batch at index ``since`` or later in a ``GET .../batches``
    answer, or None."""
    rows = body.get("batches") if isinstance(body, dict) else None
    for row in rows or []:
        if isinstance(row, dict) and row.get("status") == "failed" and int(row.get("index", -1)) >= since:
            status = BatchStatus.model_validate(row)
            return BatchFailedError(rig_id, status, status.index, status.error)
    return None


def wait_timeout_error(
    rig_id: str, timeout: float, rig: Rig | None, last_error: GmacError | None
) -> GmacError:
    """The :class:`GmacError` (408) raised when ``wait`` runs out of time."""
    if rig is None:
        state = "no answer from the service"
    else:
        state = (
            f"{rig.applied} applied + {rig.failed} failed of {rig.batches} acknowledged batches, "
            f"calibration version {rig.version}"
        )
        if rig.batches and rig.applied == 0 and rig.failed == rig.batches:
            state += " (every batch failed; see client.batch(...) for the errors)"
    if last_error is not None:
        state += f"; last error: {last_error}"
    return GmacError(408, f"wait: rig {rig_id!r} not settled within {timeout:g} s ({state})")


class ClientBase:
    """Settings and the rig camera cache of a client."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | None = 30.0,
        retries: int = 5,
        backoff_s: float = 0.2,
    ) -> None:
        if not isinstance(base_url, str) or not base_url.startswith(("http://", "https://")):
            raise GmacArgumentError(f"base_url: expected an http:// or https:// URL, got {base_url!r:.80}")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise GmacArgumentError(f"retries: expected an integer >= 0, got {retries!r}")
        if not isinstance(backoff_s, int | float) or not math.isfinite(backoff_s) or backoff_s < 0:
            raise GmacArgumentError(f"backoff_s: expected a finite number >= 0, got {backoff_s!r}")
        if timeout is not None and (not isinstance(timeout, int | float) or not timeout > 0):
            raise GmacArgumentError(
                f"timeout: expected a positive number of seconds or None, got {timeout!r}"
            )
        if api_key is not None and (not isinstance(api_key, str) or not api_key):
            raise GmacArgumentError("api_key: expected a non-empty string or None")
        self.base_url: str = base_url.rstrip("/")
        self.retries: int = retries
        self.backoff_s: float = float(backoff_s)
        self.timeout: float | None = timeout
        self._headers: dict[str, str] = {"X-API-Key": api_key} if api_key else {}
        self._rigs: dict[str, Rig] = {}
        self._unwaited: dict[str, int] = {}  # rig id -> lowest batch index sent since the last wait

    def note_ack(self, rig_id: str, index: int) -> None:
        """Remember that this client sent batch ``index`` of ``rig_id`` (``wait`` watches it)."""
        self._unwaited[rig_id] = min(index, self._unwaited.get(rig_id, index))

    def watch_from(self, rig_id: str, rig_batches: int) -> int:
        """The lowest batch index whose failure ``wait`` reports: the first this client sent since
        its last wait, else the first one sent from now on."""
        return self._unwaited.pop(rig_id, rig_batches)

    # -- rig camera cache ------------------------------------------------------------------------
    def remember_rig(self, rig: Rig) -> None:
        """Cache ``rig``'s cameras (and reference), used to check uploads before sending them.

        The client fills this cache itself (``create_rig``, ``rig``, ``rigs``, and the first upload
        to a rig it does not know yet fetches ``GET /rigs/{id}``); a rig's cameras never change."""
        if not isinstance(rig, Rig):
            raise GmacArgumentError(f"rig: expected a gmac_client.Rig, got {type(rig).__name__}")
        self._rigs[rig.id] = rig.model_copy(deep=True)

    def forget_rig(self, rig_id: str) -> None:
        """Drop ``rig_id`` from the camera cache (``delete_rig`` does this)."""
        self._rigs.pop(rig_id, None)

    def cached_cameras(self, rig_id: str) -> list[RigCamera] | None:
        """The cached cameras of ``rig_id``, or None when the client has not seen that rig."""
        rig = self._rigs.get(rig_id)
        return None if rig is None else list(rig.cameras)

    def _cached_rig(self, rig_id: str) -> Rig | None:
        return self._rigs.get(rig_id)

    # -- retry policy ----------------------------------------------------------------------------
    def backoff(self, attempt: int) -> float:
        """Seconds to sleep after failed attempt number ``attempt`` (0-based): exponential, capped."""
        return min(MAX_BACKOFF_S, self.backoff_s * (2.0**attempt))

    def retry_delay(
        self, attempt: int, retries: int, response: httpx.Response | None, exc: Exception | None
    ) -> float | None:
        """Seconds to sleep before retrying, or None when the outcome is final."""
        if attempt >= retries:
            return None
        if exc is not None:
            return self.backoff(attempt) if isinstance(exc, RETRYABLE_ERRORS) else None
        if response is not None and response.status_code == 429:
            return retry_after_s(response)
        return None
