"""Wall-clock timing shared by the bench scripts (run as ``python bench/<name>.py``)."""

import statistics
import time
from typing import Callable, Tuple


def timed(fn: Callable[[], object], repeats: int) -> Tuple[float, float]:
    """``(median, least)`` seconds of ``fn()`` over ``repeats`` calls, after one warm-up call.

    On a shared machine the least-disturbed run is the most repeatable number; the median says
    what a user sees.
    """
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), min(times)
