"""What the stream engine stores per batch: the replayable record (``gmac-batch/2``), the variable
keys that its factors bind, and the engine's error type."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from gmac_graph.measure.association import Rows

FloatArray = NDArray[np.float64]

RECORD_FORMAT = "gmac-batch/2"  # /2 adds the photometric rows; /1 records (depth rows only) still load
_RECORD_FORMATS = ("gmac-batch/1", RECORD_FORMAT)


class EngineError(Exception):
    """A batch or record that does not fit the engine (names the field)."""


def camera_key(camera: int, epoch: int) -> int:
    """The variable of camera ``camera`` in epoch ``epoch`` (a new one after each move)."""
    return int(gtsam.symbol("x", epoch * 10000 + camera))


@dataclass
class BatchRecord:
    """Everything one batch added to the engine, in replayable form.

    Point arrays are float32 (the engine builds its factors from the stored values, so a replay is
    exact): for point n, camera ``source[n]``'s point ``X[n]`` lands in camera ``target[n]`` at
    ``uv0[n]`` on the plane ``z0 + grad . (uv - uv0)``.
    """

    index: int
    t: float
    epochs: list[int]  # each camera's epoch after this batch (its factors bind these)
    kernel_scale: float  # the Huber threshold's scale for this batch (robust residual spread)
    new_values: list[tuple[int, int, FloatArray]]  # (camera, epoch, T_ref_cam) inserted
    # ("gauge"|"prior", camera, epoch, T_ref_cam, sigma scale of the weak prior): the gauge and each
    # new variable's prior stay in the graph; the batch's own priors (the last stats["batch_prior"]
    # of them) are summarized with it
    priors: list[tuple[str, int, int, FloatArray, float]]
    source: NDArray[np.int16]
    target: NDArray[np.int16]
    X: NDArray[np.float32]
    uv0: NDArray[np.float32]
    z0: NDArray[np.float32]
    grad: NDArray[np.float32]
    inv_sigma: NDArray[np.float32]
    stats: dict[str, Any] = field(default_factory=dict)
    photo: Rows | None = None  # the batch's photometric rows (None in gmac-batch/1 records)

    def depth_rows(self) -> Rows:
        return Rows("depth", self.source, self.target, self.X, self.uv0, self.z0, self.grad, self.inv_sigma)

    def to_bytes(self) -> bytes:
        meta = {
            "format": RECORD_FORMAT,
            "index": self.index,
            "t": self.t,
            "epochs": self.epochs,
            "kernel_scale": self.kernel_scale,
            "new_values": [[c, e, T.tolist()] for c, e, T in self.new_values],
            "priors": [[k, c, e, T.tolist(), sc] for k, c, e, T, sc in self.priors],
            "stats": self.stats,
        }
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            meta=np.array(json.dumps(meta)),
            source=self.source,
            target=self.target,
            X=self.X,
            uv0=self.uv0,
            z0=self.z0,
            grad=self.grad,
            inv_sigma=self.inv_sigma,
            **self._photo_arrays(),
        )
        return buf.getvalue()

    def _photo_arrays(self) -> dict[str, Any]:
        p = self.photo if self.photo is not None else Rows.empty("photo")
        return {
            "p_source": p.source.astype(np.int16),
            "p_target": p.target.astype(np.int16),
            "p_X": np.asarray(p.X, dtype=np.float32),
            "p_uv0": np.asarray(p.uv0, dtype=np.float32),
            "p_d0": np.asarray(p.level, dtype=np.float32),
            "p_grad": np.asarray(p.grad, dtype=np.float32),
            "p_inv_sigma": np.asarray(p.inv_sigma, dtype=np.float32),
        }

    @staticmethod
    def from_bytes(data: bytes, where: str = "record") -> BatchRecord:
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in ("source", "target", "X", "uv0", "z0", "grad", "inv_sigma")}
                names = ("p_source", "p_target", "p_X", "p_uv0", "p_d0", "p_grad", "p_inv_sigma")
                photo = {k: z[k] for k in names} if "p_source" in z.files else None
        except (OSError, ValueError, KeyError) as exc:
            raise EngineError(f"{where}: not a {RECORD_FORMAT} file ({exc})") from exc
        if meta.get("format") not in _RECORD_FORMATS:
            raise EngineError(f"{where}: format: expected one of {list(_RECORD_FORMATS)}")
        return BatchRecord(
            index=int(meta["index"]),
            t=float(meta["t"]),
            epochs=[int(e) for e in meta["epochs"]],
            kernel_scale=float(meta["kernel_scale"]),
            new_values=[(int(c), int(e), np.asarray(T, dtype=np.float64)) for c, e, T in meta["new_values"]],
            priors=[
                (str(k), int(c), int(e), np.asarray(T, dtype=np.float64), float(sc))
                for k, c, e, T, sc in meta["priors"]
            ],
            stats=meta["stats"],
            source=arrays["source"].astype(np.int16),
            target=arrays["target"].astype(np.int16),
            X=arrays["X"].astype(np.float32),
            uv0=arrays["uv0"].astype(np.float32),
            z0=arrays["z0"].astype(np.float32),
            grad=arrays["grad"].astype(np.float32),
            inv_sigma=arrays["inv_sigma"].astype(np.float32),
            photo=None
            if photo is None
            else Rows(
                "photo",
                photo["p_source"].astype(np.int16),
                photo["p_target"].astype(np.int16),
                photo["p_X"].astype(np.float32),
                photo["p_uv0"].astype(np.float32),
                photo["p_d0"].astype(np.float32),
                photo["p_grad"].astype(np.float32),
                photo["p_inv_sigma"].astype(np.float32),
            ),
        )
