"""The store by URL: ``sqlite:///DIR`` (or a plain path: the data directory, today's default) or
``postgresql://...``; blobs by URL (:func:`service.blobs.open_blobs`)."""

from __future__ import annotations

from pathlib import Path

from service.blobs import open_blobs
from service.store import Store
from service.store.db import PG_SCHEMES


def sqlite_dir(url: str | Path) -> Path | None:
    """The data directory of a SQLite store URL or path (None for another scheme)."""
    text = str(url)
    if text.startswith("sqlite://"):
        return Path(text.removeprefix("sqlite://"))
    if "://" not in text:
        return Path(text)
    return None


def open_store(url: str | Path, blobs: str | Path | None = None, data_dir: Path | None = None) -> Store:
    """A store for ``url``; ``blobs`` is where payloads and records go (default: the SQLite data
    directory, or ``data_dir`` for PostgreSQL)."""
    text = str(url)
    folder = sqlite_dir(text)
    if folder is not None:
        return Store(str(folder), open_blobs(blobs) if blobs is not None else None, None)
    if text.startswith(PG_SCHEMES):
        blob_store = open_blobs(blobs if blobs is not None else (data_dir or Path("gmac-data")))
        return Store(text, blob_store, data_dir)
    raise ValueError(f"store: {text}: expected sqlite:///DIR, a directory, or postgresql://...")
