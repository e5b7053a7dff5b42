"""Shared timing helper of the benchmark scripts."""
from __future__ import annotations

import time

import numpy as np


def median_ms(fn, runs: int) -> tuple[float, float]:
    """(median, min) wall-clock ms of ``runs`` calls of ``fn`` after 3 warm-up calls."""
    for _ in range(3):
        fn()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(ts)), 1000.0 * float(np.min(ts))
