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
    ap.add_argument("--float-precision", choices=["f32", "default"], default="f32",
                    help="f32: float layers in f32; default: the plugin's choice (bf16 on AMX CPUs)")
    a = ap.parse_args()
    core = ov.Core()
    t0 = time.perf_counter()
    # Latency mode and a fixed thread count. f32 inference precision by default: the plugin
    # would otherwise pick bf16 on AMX CPUs for the float layers (as edge-depth's int8 plans do
    # for attention); `--float-precision default` measures that choice too.
    config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": str(a.threads)}
    if a.float_precision == "f32":
        config["INFERENCE_PRECISION_HINT"] = "f32"
    compiled = core.compile_model(a.model, "CPU", config)
    load_ms = (time.perf_counter() - t0) * 1e3
    request = compiled.create_infer_request()
    shape = list(compiled.input(0).shape)
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    result = measure(lambda: request.infer({0: x}), a.warmup, a.iters)
    print(json.dumps({
        "runtime": f"openvino {ov.__version__}",
        "threads": a.threads,
        "float_precision": a.float_precision,
        **result,
        "load_ms": load_ms,
    }))


if __name__ == "__main__":
    main()
