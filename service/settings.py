"""The service's settings: the one place that reads the environment (prefix ``GMAC_``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """``GMAC_DATA_DIR``, ``GMAC_API_KEY``, ``GMAC_MAX_REQUEST_BYTES``, ``GMAC_MAX_CAMERAS``,
    ``GMAC_MAX_PIXELS``, ``GMAC_QUEUE_LENGTH``, ``GMAC_WORKER_POLL_S``; command-line flags of
    ``gmac serve`` override them."""

    model_config = SettingsConfigDict(env_prefix="GMAC_", extra="ignore")

    data_dir: Path = Field(default=Path("gmac-data"), description="SQLite database and payload files")
    api_key: str | None = Field(default=None, description="when set, every route but /healthz needs it")
    max_request_bytes: int = Field(default=64 * 1024 * 1024, gt=0, description="bytes per request body")
    max_cameras: int = Field(default=16, ge=2, description="cameras per rig")
    max_pixels: int = Field(default=4096 * 3072, gt=0, description="pixels per image (width x height)")
    queue_length: int = Field(default=32, ge=1, description="batches waiting per rig before 429")
    worker_poll_s: float = Field(default=0.05, gt=0, description="how often an idle worker looks for work")
