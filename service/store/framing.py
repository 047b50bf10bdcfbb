"""What the blobs hold: a batch's payload (every upload in one file, so one fsync), a measurement
record framed with its format byte, and the digest an idempotent replay must match."""

from __future__ import annotations

import hashlib
import json
from typing import Any

BUNDLE_MAGIC = b"GMACPAY1"
RECORD_MAGIC = b"GMACREC"
RECORD_FORMAT = 1


def payload_digest(meta: dict[str, Any], files: dict[str, bytes]) -> str:
    """What an idempotent replay must match: the batch's meta and every file, by name."""
    h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(files):
        h.update(b"\0" + name.encode() + b"\0" + len(files[name]).to_bytes(8, "big"))
        h.update(files[name])
    return h.hexdigest()


def bundle(files: dict[str, bytes]) -> bytes:
    """Several named blobs in one: magic, header length, a JSON header {name: [offset, size]}."""
    header: dict[str, list[int]] = {}
    offset = 0
    for name, data in files.items():
        header[name] = [offset, len(data)]
        offset += len(data)
    head = json.dumps(header).encode()
    return b"".join([BUNDLE_MAGIC, len(head).to_bytes(4, "big"), head, *files.values()])


def unbundle(data: bytes) -> dict[str, bytes]:
    if not data.startswith(BUNDLE_MAGIC):
        raise ValueError("payload: not a GMAC payload bundle")
    n = int.from_bytes(data[8:12], "big")
    header = json.loads(data[12 : 12 + n])
    base = 12 + n
    return {name: data[base + off : base + off + size] for name, (off, size) in header.items()}


def frame_record(data: bytes) -> bytes:
    """A measurement record file: ``GMACREC`` + one format-version byte + the engine's bytes, so a
    later GMAC can tell which layout it reads."""
    return RECORD_MAGIC + bytes([RECORD_FORMAT]) + data


def unframe_record(data: bytes, where: str) -> bytes:
    """The engine's bytes of a record file (files from before the format byte are read as they are)."""
    if not data.startswith(RECORD_MAGIC):
        return data
    version = data[len(RECORD_MAGIC)] if len(data) > len(RECORD_MAGIC) else -1
    if version != RECORD_FORMAT:
        raise ValueError(f"{where}: record format {version} unknown (this GMAC reads {RECORD_FORMAT})")
    return data[len(RECORD_MAGIC) + 1 :]
