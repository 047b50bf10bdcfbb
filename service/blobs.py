"""Where payloads and measurement records live: a small blob store chosen by URL.

Keys are ``/``-separated relative names (``rigs/<rig_id>/batches/<batch_id>.payload``,
``rigs/<rig_id>/records/record-<version>.npz``), so the local layout is the one the data directory
has always had. Two implementations:

- :class:`LocalBlobs` (a plain path or ``file://``): a local or shared (NFS) directory; every put is
  fsynced, file and folder, before it returns (a batch is acknowledged only after its payload is
  durable).
- :class:`FsspecBlobs` (any other scheme, e.g. ``s3://bucket/prefix``, ``memory://``): through
  fsspec and whatever driver the user installed for the scheme (``s3fs`` for ``s3://``). Durability
  is the backend's: an object store's PUT is durable when it answers. Tested here with fsspec's
  ``memory://`` and ``file://`` drivers only; ``s3://`` was not tested (no object store on this
  machine).
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol


class BlobStore(Protocol):
    """Named byte blobs. ``put`` is durable when it returns; ``get`` raises ``FileNotFoundError``
    for a missing key."""

    url: str

    def put(self, key: str, data: bytes) -> None: ...

    def get(self, key: str) -> bytes: ...

    def delete(self, key: str) -> None: ...

    def delete_prefix(self, prefix: str) -> None: ...

    def list(self, prefix: str) -> Iterator[tuple[str, float]]:
        """``(key, modified time in epoch seconds)`` of every blob under ``prefix``."""
        ...

    def local_dir(self, prefix: str) -> Path | None:
        """The folder of ``prefix`` on this machine's file system, where there is one (for locks)."""
        ...

    def free_bytes(self) -> int | None:
        """Bytes free for new blobs, where the backend can tell (None otherwise)."""
        ...


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class LocalBlobs:
    """Blobs as files under ``root`` (fsynced). A put under a folder that does not exist raises
    ``FileNotFoundError`` unless ``create`` is set: a rig's folders are made with the rig, so an
    upload racing the rig's deletion does not bring its folder back."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.url = f"file://{self.root.resolve()}"

    def path(self, key: str) -> Path:
        return self.root / key

    def makedirs(self, prefix: str) -> None:
        self.path(prefix).mkdir(parents=True, exist_ok=True)

    def put(self, key: str, data: bytes) -> None:
        """Write and fsync the file and its folder; a write the disk refused leaves no partial file
        (its space is given back at once, for the writes that follow)."""
        path = self.path(key)
        try:
            with open(path, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        except FileNotFoundError:  # no folder: nothing was written
            raise
        except OSError:
            path.unlink(missing_ok=True)
            raise
        _fsync_dir(path.parent)

    def free_bytes(self) -> int | None:
        """Bytes free to this process on the file system of ``root``."""
        st = os.statvfs(self.root)
        return int(st.f_bavail * st.f_frsize)

    def get(self, key: str) -> bytes:
        return self.path(key).read_bytes()

    def delete(self, key: str) -> None:
        self.path(key).unlink(missing_ok=True)

    def delete_prefix(self, prefix: str) -> None:
        shutil.rmtree(self.path(prefix), ignore_errors=True)

    def list(self, prefix: str) -> Iterator[tuple[str, float]]:
        base = self.path(prefix)
        if not base.is_dir():
            return
        for dirpath, _dirs, names in os.walk(base):
            for name in names:
                p = Path(dirpath) / name
                try:
                    mtime = p.stat().st_mtime
                except FileNotFoundError:
                    continue
                yield p.relative_to(self.root).as_posix(), mtime

    def local_dir(self, prefix: str) -> Path | None:
        return self.path(prefix)


class FsspecBlobs:
    """Blobs through fsspec (``s3://bucket/prefix``, ``gs://``, ``memory://`` ...); the scheme's
    driver must be installed (``pip install s3fs`` for S3)."""

    def __init__(self, url: str) -> None:
        try:
            import fsspec
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ValueError(f"blobs: {url}: needs fsspec (pip install 'gmac[cluster]')") from exc
        self.url = url.rstrip("/")
        self.fs: Any
        self.fs, self.base = fsspec.core.url_to_fs(self.url)
        self.base = self.base.rstrip("/")

    def _p(self, key: str) -> str:
        return f"{self.base}/{key}"

    def makedirs(self, prefix: str) -> None:
        """Nothing to make on an object store (folders are only prefixes)."""

    def put(self, key: str, data: bytes) -> None:
        path = self._p(key)
        parent = path.rsplit("/", 1)[0]
        self.fs.makedirs(parent, exist_ok=True)
        self.fs.pipe_file(path, data)

    def get(self, key: str) -> bytes:
        data: bytes = self.fs.cat_file(self._p(key))
        return data

    def delete(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm_file(self._p(key))

    def delete_prefix(self, prefix: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm(self._p(prefix), recursive=True)

    def list(self, prefix: str) -> Iterator[tuple[str, float]]:
        try:
            found = self.fs.find(self._p(prefix), detail=True)
        except FileNotFoundError:
            return
        for path, info in found.items():
            key = str(path).removeprefix(self.base.lstrip("/")).removeprefix(self.base).lstrip("/")
            mtime = info.get("mtime") or info.get("LastModified") or info.get("created") or 0.0
            yield key, float(mtime.timestamp() if hasattr(mtime, "timestamp") else mtime)

    def local_dir(self, prefix: str) -> Path | None:
        return None

    def free_bytes(self) -> int | None:
        """Unknown for an object store (None)."""
        return None


def open_blobs(url: str | Path) -> LocalBlobs | FsspecBlobs:
    """The blob store for ``url``: a path or ``file://`` is a :class:`LocalBlobs`, any other scheme
    goes through fsspec."""
    text = str(url)
    if text.startswith("file://"):
        return LocalBlobs(text.removeprefix("file://"))
    if "://" not in text:
        return LocalBlobs(text)
    return FsspecBlobs(text)
