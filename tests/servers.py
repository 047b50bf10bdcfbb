"""The real ``gmac serve`` (uvicorn) on 127.0.0.1 in a subprocess: the service's own launcher."""

from __future__ import annotations

import sys
from pathlib import Path

from service.launcher import Server, ServerError, free_port

GMAC = Path(sys.executable).parent / "gmac"  # the console script (tests skip without an install)

__all__ = ["GMAC", "Server", "ServerError", "free_port"]
