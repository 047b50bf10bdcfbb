"""Tasks run in threads where their work lets the GIL go (OpenCV's, numpy's on large arrays)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


def map_ordered(fn: Callable[[T], R], items: Sequence[T], workers: int) -> list[R]:
    """``[fn(x) for x in items]``, in ``workers`` threads when there are more than one and more
    than one item (in order, so that a caller gathering them gets what one thread gives); inline
    otherwise, with no thread started: the streams call this on every batch with one worker."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=min(workers, len(items))) as pool:
        return list(pool.map(fn, items))
