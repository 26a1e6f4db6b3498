"""Median latency of OpenVINO's CPU plugin on an ONNX file (fp32, or a QDQ int8 file, which
OpenVINO runs on its own int8 kernels), for side-by-side comparison with `edge-depth bench` in
one run. Prints one JSON object. A benchmark tool only: nothing in the project depends on it."""
import argparse
import json
import time

import numpy as np
from latency import measure
import openvino as ov


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    a = ap.parse_args()
    core = ov.Core()
    t0 = time.perf_counter()
    # Latency mode, a fixed thread count and f32 inference precision: the plugin would otherwise
    # pick bf16 on AMX CPUs for float layers, which is not what the other runtimes compute.
    compiled = core.compile_model(a.model, "CPU", {
        "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_NUM_THREADS": str(a.threads),
        "INFERENCE_PRECISION_HINT": "f32",
    })
    load_ms = (time.perf_counter() - t0) * 1e3
    request = compiled.create_infer_request()
    shape = list(compiled.input(0).shape)
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    result = measure(lambda: request.infer({0: x}), a.warmup, a.iters)
    print(json.dumps({
        "runtime": f"openvino {ov.__version__}",
        "threads": a.threads,
        **result,
        "load_ms": load_ms,
    }))


if __name__ == "__main__":
    main()
