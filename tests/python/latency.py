"""The timing loop the peer benchmarks share: warm-up runs, then timed runs, summarised as the
JSON object `edge-depth bench --json` is compared with."""
import time

import numpy as np


def measure(run, warmup: int, iters: int) -> dict:
    for _ in range(warmup):
        run()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        run()
        times.append((time.perf_counter() - t) * 1e3)
    return {"iters": iters, "median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)),
            "min_ms": float(np.min(times)), "times_ms": times}
