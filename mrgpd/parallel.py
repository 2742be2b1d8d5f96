"""Work split over threads: numpy, scipy's KD-tree and torch release the GIL in their
heavy calls, so on a few cores independent parts of one stage run side by side."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable, TypeVar

T = TypeVar("T")


def map_in_threads(fn: Callable[[int], T], count: int, threads: int) -> list[T]:
    """[fn(0), ..., fn(count - 1)], run in up to `threads` threads (in order; serial when 1)."""
    if threads <= 1 or count <= 1:
        return [fn(k) for k in range(count)]
    with ThreadPoolExecutor(max_workers=min(threads, count)) as pool:
        return list(pool.map(fn, range(count)))


def split_ranges(n: int, threads: int, min_part: int = 64) -> list[tuple[int, int]]:
    """Contiguous (start, stop) parts covering range(n): one per thread, each at least
    `min_part` long (fewer parts for small n; [(0, n)] when serial)."""
    parts = max(1, min(int(threads), n // max(1, min_part)))
    bounds = [round(k * n / parts) for k in range(parts + 1)]
    return [(bounds[k], bounds[k + 1]) for k in range(parts)]
