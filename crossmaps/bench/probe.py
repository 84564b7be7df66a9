"""`machine_probe_ms`: how fast this machine is right now, printed beside every timing figure.

Targets are stated for a probe of 16 ms (a quiet day on the project's 2-core VM) and scale
linearly with it."""

from __future__ import annotations

import math
import time

import numpy as np
import torch


def machine_probe_ms(repeats: int = 5) -> float:
    """The best of `repeats` timings of one fixed piece of a query pass: 8 questions' float32
    products with 100 chunks of 1024 float16 vectors of 384, on one thread.

    The VM this project measures on changes speed by tens of percent from one half hour to
    the next (the same probe has read 15 ms and 25 ms). Benchmarks that depend on it report
    this figure beside theirs, so that runs are compared at the same speed."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rng = np.random.default_rng(0)
        chunks = [torch.from_numpy(rng.normal(size=(1024, 384)).astype(np.float16))
                  for _ in range(100)]
        queries = torch.from_numpy(rng.normal(size=(8, 384)).astype(np.float32))
        buffer = torch.empty((1024, 384))
        best = math.inf
        for _ in range(repeats):
            start = time.perf_counter()
            for chunk in chunks:
                torch.mm(queries, buffer.copy_(chunk).T)
            best = min(best, time.perf_counter() - start)
        return round(best * 1e3, 2)
    finally:
        torch.set_num_threads(previous)
