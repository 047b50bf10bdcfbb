"""Faults injected into a real server's data directory: since every image is decoded before 202,
a batch that fails in the worker is made by damaging its stored payload after the acknowledgement
(bit rot), while the rig's worker is held off by its lock."""

from __future__ import annotations

import fcntl
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np


@contextmanager
def held_worker(data_dir: Path, rig_id: str) -> Iterator[None]:
    """Hold the rig's worker lock: its worker starts but waits until the block ends."""
    rig_dir = data_dir / "rigs" / rig_id
    rig_dir.mkdir(parents=True, exist_ok=True)
    with open(rig_dir / "worker.lock", "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


def rot_payload(data_dir: Path, rig_id: str, batch_id: str, part: str, seed: int = 0) -> None:
    """Overwrite the middle of the stored file ``part`` (for instance ``image.c0.png``) of a batch's
    payload with random bytes, its size kept."""
    path = data_dir / "rigs" / rig_id / "batches" / f"{batch_id}.payload"
    data = bytearray(path.read_bytes())
    n = int.from_bytes(data[8:12], "big")
    offset, size = json.loads(data[12 : 12 + n])[part]
    start = 12 + n + offset + size // 4
    data[start : start + size // 2] = np.random.default_rng(seed).bytes(size // 2)
    path.write_bytes(bytes(data))
