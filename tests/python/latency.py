"""The timing loop the peer benchmarks share: warm-up runs, then timed runs, summarised as the
JSON object `edge-depth bench --json` is compared with."""
import resource
import time

import numpy as np


def cpu_model() -> str:
    """The CPU's model name, as `edge-depth cpu` prints it."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def measure(run, warmup: int, iters: int) -> dict:
    for _ in range(warmup):
        run()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        run()
        times.append((time.perf_counter() - t) * 1e3)
    # Peak resident memory of this process (Linux reports KiB), as `edge-depth bench` does.
    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"iters": iters, "median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)),
            "min_ms": float(np.min(times)), "times_ms": times, "peak_rss_mb": peak_rss_mb, "cpu": cpu_model()}
