"""Process settings for the solves: one BLAS thread, and freed memory kept for reuse.

Every matrix product in a GMAC solve is small (a few hundred to a few thousand rows by at most a
few dozen columns). OpenBLAS splits such products across its threads anyway, and on a machine
whose cores are busy the waiting threads spin: measured on the 2-core development machine, the
sandwich covariance of a 6-camera solve took 0.44-1.19 s of CPU with the default two BLAS threads
and 0.11-0.15 s with one (a (400, 48) ``A.T @ A`` 12-18 ms instead of 0.1 ms).

The solves also make many image-sized temporaries (a band-passed 640x480 pair of frames is 2.4 MB).
glibc's malloc hands memory above its trim threshold back to the kernel as soon as it is freed,
and every new temporary then pays a page fault per 4 KiB page: a 6-camera solve took 115,000 page
faults and 0.34-0.47 s of system time by default, 58,000 and 0.16-0.21 s with freed memory kept
(up to 64 MiB) and arrays up to 32 MiB taken from the heap (``mallopt``; glibc only).

OpenCV's own thread pool (band-passing, ORB) is held to the calling thread as well: its
image-sized operations split across two threads cost more CPU than they save wall time on a
shared 2-core machine (a 6-camera batch solve, five alternating pairs at load 0.7: 1.32-1.60 s
of CPU with OpenCV's two threads, 1.26-1.42 s with one, the same poses; wall 1.21-1.46 against
1.26-1.42 s).

The batch solve, the stream engine and the moving-rig solve (and its initialization) call
:func:`tune_process`; the first call sets all three for the whole process. Results are the same to rounding.
"""

from __future__ import annotations

import ctypes
import sys
from typing import Any

import cv2

_limited: Any = None  # the threadpoolctl limit once set (kept alive: it holds the setting)
M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
TRIM_THRESHOLD_BYTES = 64 << 20
MMAP_THRESHOLD_BYTES = 32 << 20


def tune_process() -> None:
    """Limit the BLAS libraries loaded in this process (numpy's, OpenCV's) and OpenCV's own
    thread pool to one thread and, on glibc, keep freed memory for reuse; the first call sets
    them, later calls do nothing."""
    global _limited
    if _limited is not None:
        return
    from threadpoolctl import threadpool_limits

    _limited = threadpool_limits(limits=1, user_api="blas")
    cv2.setNumThreads(1)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None)
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # not glibc (musl has no mallopt): nothing to tune
            return
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
