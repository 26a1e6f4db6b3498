"""Median latency of ONNX Runtime on an ONNX file, for side-by-side comparison with
`edge-depth bench` in one run. Prints one JSON object."""
import argparse
import json
import time

import numpy as np
from latency import measure
import onnxruntime as ort


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    a = ap.parse_args()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = a.threads
    opts.inter_op_num_threads = 1
    t0 = time.perf_counter()
    sess = ort.InferenceSession(a.model, opts, providers=["CPUExecutionProvider"])
    load_ms = (time.perf_counter() - t0) * 1e3
    inp = sess.get_inputs()[0]
    x = np.random.default_rng(0).random(inp.shape, dtype=np.float32)
    result = measure(lambda: sess.run(None, {inp.name: x}), a.warmup, a.iters)
    print(json.dumps({
        "runtime": f"onnxruntime {ort.__version__}",
        "threads": a.threads,
        **result,
        "load_ms": load_ms,
    }))


if __name__ == "__main__":
    main()
