"""Timing helper shared by the benchmarks (run as scripts: ``python benchmarks/bench_x.py``)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def per_call_ms(fn: Callable[[], object], n: int, repeats: int) -> float:
    """Median over ``repeats`` of the mean wall time of ``n`` calls [ms]."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n)
    return 1e3 * float(np.median(runs))
