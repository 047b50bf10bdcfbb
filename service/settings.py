"""The service's settings: the one place that reads the environment (prefix ``GMAC_``)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """``GMAC_DATA_DIR``, ``GMAC_API_KEY`` / ``GMAC_API_KEY_FILE``, ``GMAC_MAX_REQUEST_BYTES``,
    ``GMAC_MAX_CAMERAS``, ``GMAC_MAX_PIXELS``, ``GMAC_QUEUE_LENGTH``, ``GMAC_WORKER_POLL_S``,
    ``GMAC_WORKER_IDLE_S``, ``GMAC_MAX_ATTEMPTS``, ``GMAC_ORPHAN_AGE_S``,
    ``GMAC_PAYLOAD_RETENTION_S``, ``GMAC_REQUEST_TIMEOUT_S``, ``GMAC_BODY_DEADLINE_S``,
    ``GMAC_HEADER_TIMEOUT_S``, ``GMAC_MAX_CONNECTIONS``, ``GMAC_INSECURE_OPEN``, and for cluster
    mode ``GMAC_STORE``, ``GMAC_BLOBS``, ``GMAC_WORKERS``, ``GMAC_RAY_ADDRESS``,
    ``GMAC_RAY_NAMESPACE``, ``GMAC_RAY_CPUS``;
    command-line flags of ``gmac serve`` override them."""

    model_config = SettingsConfigDict(env_prefix="GMAC_", extra="ignore")

    data_dir: Path = Field(default=Path("gmac-data"), description="SQLite database and payload files")
    api_key: str | None = Field(
        default=None,
        description="the bootstrap admin key: with it (or with keys made by `gmac keys create`) every "
        "route but /healthz and /readyz needs X-API-Key",
    )
    api_key_file: Path | None = Field(default=None, description="a file whose first line is the admin key")
    max_request_bytes: int = Field(default=64 * 1024 * 1024, gt=0, description="bytes per request body")
    max_cameras: int = Field(default=16, ge=2, description="cameras per rig")
    max_pixels: int = Field(default=4096 * 3072, gt=0, description="pixels per image (width x height)")
    queue_length: int = Field(default=32, ge=1, description="batches waiting per rig before 429")
    worker_poll_s: float = Field(default=0.05, gt=0, description="how often a busy worker looks for work")
    worker_idle_s: float = Field(
        default=60.0, gt=0, description="an idle worker exits after this long; it comes back on demand"
    )
    max_attempts: int = Field(default=3, ge=1, description="attempts at a batch before it is failed")
    orphan_age_s: float = Field(
        default=3600.0, ge=0, description="payload files with no row are removed once this old"
    )
    payload_retention_s: float = Field(
        default=0.0, ge=-1, description="seconds a finished batch's payload is kept (-1: forever)"
    )
    request_timeout_s: float = Field(
        default=30.0, gt=0, description="an upload that sends nothing for this long is answered 408"
    )
    body_deadline_s: float = Field(
        default=600.0,
        gt=0,
        description="a request body not received in full within this long is answered 408 (600 s: "
        "30 MB at 0.4 Mbit/s)",
    )
    header_timeout_s: float = Field(
        default=10.0, gt=0, description="a request whose headers have not all arrived by then: 408, closed"
    )
    max_connections: int = Field(
        default=512, ge=1, description="open connections; one more is answered 503 and closed at once"
    )
    insecure_open: bool = Field(
        default=False,
        description="serve without keys on a non-loopback address (every caller an admin; a warning "
        "is logged): without it, open mode serves loopback callers only",
    )
    min_free_bytes: int = Field(
        default=16 * 1024 * 1024,
        ge=0,
        description="/readyz answers 503 when the data directory's (or blobs') disk has less free",
    )
    store: str | None = Field(
        default=None,
        description="sqlite:///DIR or postgresql://... (default: SQLite in data_dir, one server on it)",
    )
    blobs: str | None = Field(
        default=None,
        description="payloads and records: a (shared) directory or an fsspec URL (default: data_dir)",
    )
    workers: Literal["local", "ray"] = Field(
        default="local", description="local: a process per rig here; ray: a named Ray actor per rig"
    )
    ray_address: str | None = Field(default=None, description="the Ray cluster (default: a local one)")
    ray_namespace: str = Field(default="gmac", description="Ray namespace of the rigs' actors")
    ray_cpus: float = Field(default=1.0, gt=0, description="CPUs a rig's actor reserves in Ray")

    @property
    def store_url(self) -> str:
        return self.store or f"sqlite://{self.data_dir}"

    @property
    def blobs_url(self) -> str:
        """Where payloads and records go: ``blobs``, else the SQLite data directory, else data_dir."""
        if self.blobs:
            return self.blobs
        if self.store_url.startswith("sqlite://"):
            return self.store_url.removeprefix("sqlite://")
        return str(self.data_dir)

    @property
    def embedded(self) -> bool:
        """SQLite: one server owns the data directory (and holds its lock)."""
        return self.store_url.startswith("sqlite://") or "://" not in self.store_url

    @field_validator("store")
    @classmethod
    def _store_url(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("sqlite://", "postgresql://", "postgres://")):
            raise ValueError(f"GMAC_STORE: {value}: expected sqlite:///DIR or postgresql://...")
        return value

    @field_validator("api_key")
    @classmethod
    def _not_empty(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("GMAC_API_KEY is set but empty (unset it for a service without keys)")
        return value

    @model_validator(mode="after")
    def _key_from_file(self) -> Settings:
        if self.api_key_file is not None:
            try:
                text = self.api_key_file.read_text().strip().splitlines()
            except OSError as exc:
                raise ValueError(
                    f"GMAC_API_KEY_FILE: {self.api_key_file}: cannot read ({exc.strerror})"
                ) from exc
            if not text or not text[0].strip():
                raise ValueError(f"GMAC_API_KEY_FILE: {self.api_key_file}: empty")
            self.api_key = text[0].strip()
        return self
