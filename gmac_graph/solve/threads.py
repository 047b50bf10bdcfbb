"""One BLAS thread for the solves.

Every matrix product in a GMAC solve is small (a few hundred to a few thousand rows by at most a
few dozen columns). OpenBLAS splits such products across its threads anyway, and on a machine
whose cores are busy the waiting threads spin: measured on the 2-core development machine, the
sandwich covariance of a 6-camera solve took 0.44-1.19 s of CPU with the default two BLAS threads
and 0.11-0.15 s with one (a (400, 48) ``A.T @ A`` 12-18 ms instead of 0.1 ms). The batch solve and
the stream engine therefore run BLAS on one thread, set once for the process
(:func:`one_blas_thread`, through threadpoolctl) the first time either runs; the results are the
same to rounding.
"""

from __future__ import annotations

from typing import Any

_limited: Any = None  # the threadpoolctl limit once set (kept alive: it holds the setting)


def one_blas_thread() -> None:
    """Limit the BLAS libraries loaded in this process (numpy's, OpenCV's) to one thread; the
    first call sets it, later calls do nothing."""
    global _limited
    if _limited is None:
        from threadpoolctl import threadpool_limits

        _limited = threadpool_limits(limits=1, user_api="blas")
