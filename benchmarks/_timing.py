"""Timing helper shared by the benchmark scripts (run as ``python benchmarks/bench_*.py``)."""

from __future__ import annotations

import time
from collections.abc import Callable

import torch as th


def time_calls(fn: Callable[[], object], repeats: int, device: th.device, warmup: int = 1) -> list[float]:
    """Wall times (ms) of ``repeats`` calls of ``fn`` after ``warmup`` warm-up calls, synchronising CUDA."""
    def synchronize() -> None:
        if device.type == "cuda":
            th.cuda.synchronize(device)

    for _ in range(warmup):
        fn()
    synchronize()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        synchronize()
        times.append(1000 * (time.perf_counter() - start))
    return times
