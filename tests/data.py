"""Where the tests and benchmarks find the real RGB-D scenes.

The environment variable ``GMAC_REAL_DATA`` names the folder that holds the real scenes, laid out as
``tum_fr3_cabinet/seg_a``, ``tum_fr3_cabinet/seg_b``, ``tum_fr3_cabinet/seg_c`` and
``icl_nuim_livingroom/lr5`` (each a ``gmac-scene/1`` folder with its ``scene.json``). The segment
``tum_fr3_cabinet/seg_a`` also ships in the repository (``data/tum_fr3_cabinet_seg_a``), so what
needs only that segment runs from a bare clone. A test that needs a scene neither holds skips and
says what to set.

This module imports no test framework at import time: the benchmarks use it too.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

ENV = "GMAC_REAL_DATA"
REPO = Path(__file__).resolve().parents[1]
# scenes that ship in the repository, by their name under GMAC_REAL_DATA
SHIPPED = {"tum_fr3_cabinet/seg_a": REPO / "data" / "tum_fr3_cabinet_seg_a"}
TUM = "tum_fr3_cabinet"


def data_root() -> Path | None:
    """The folder named by ``GMAC_REAL_DATA``, or None where it is unset or empty."""
    value = os.environ.get(ENV, "").strip()
    return Path(value).expanduser() if value else None


def scene_dir(name: str) -> Path | None:
    """The folder of scene ``name`` (for instance ``"tum_fr3_cabinet/seg_b"``) holding its
    ``scene.json``: under ``GMAC_REAL_DATA`` first, else the copy shipped in ``data/``; None where
    neither has it."""
    root = data_root()
    candidates = ([root / name] if root is not None else []) + ([SHIPPED[name]] if name in SHIPPED else [])
    for path in candidates:
        if (path / "scene.json").is_file():
            return path
    return None


def tum(segment: str) -> Path | None:
    """The TUM fr3/cabinet segment ``segment`` (``"seg_a"``, ``"seg_b"`` or ``"seg_c"``), or None."""
    return scene_dir(f"{TUM}/{segment}")


def missing_reason(name: str) -> str:
    """Why scene ``name`` is not available, and what to set."""
    root = data_root()
    where = f"{ENV}={root} has no {name}/scene.json" if root is not None else f"{ENV} is not set"
    return (
        f"real data not available: scene {name!r} is absent ({where}); "
        f"set {ENV} to the folder holding {TUM}/seg_a, {TUM}/seg_b, ..."
    )


def require(name: str) -> Path:
    """The folder of scene ``name``, or skip the calling test with the reason."""
    path = scene_dir(name)
    if path is None:
        import pytest

        pytest.skip(missing_reason(name))
    return path


def needs(name: str) -> Any:
    """A ``pytest.mark.skipif`` for tests that need scene ``name``."""
    import pytest

    return pytest.mark.skipif(scene_dir(name) is None, reason=missing_reason(name))
