"""Python SDK of the GMAC calibration service (``service/API.md``).

>>> from gmac_client import Client
>>> with Client("http://127.0.0.1:8000") as client:  # doctest: +SKIP
...     rig = client.create_rig(cameras=[...], reference="cam0", prior="scene")
...     client.submit_frames(rig.id, images={"cam0": rgb0, "cam1": rgb1}, depths={...}, t=0.0)
...     cal = client.wait(rig.id, timeout=120)
...     T = cal.T_ref_cam("cam1")

:class:`AsyncClient` offers the same methods as coroutines.
"""

from gmac_client.aio import AsyncClient
from gmac_client.client import Client
from gmac_client.encoding import encode_batch
from gmac_client.errors import BatchFailedError, GmacArgumentError, GmacError
from gmac_client.models import (
    BatchAck,
    BatchStatus,
    Calibration,
    CameraCalibration,
    Event,
    HistoryCamera,
    HistoryEntry,
    Rig,
    RigCamera,
)

__all__ = [
    "AsyncClient",
    "BatchAck",
    "BatchFailedError",
    "BatchStatus",
    "Calibration",
    "CameraCalibration",
    "Client",
    "Event",
    "GmacArgumentError",
    "GmacError",
    "HistoryCamera",
    "HistoryEntry",
    "Rig",
    "RigCamera",
    "encode_batch",
]
__version__ = "0.1.0"
