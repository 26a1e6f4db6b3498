"""Independent check of an ONNX file edge-depth wrote: onnx.checker, then ONNX Runtime on the
same input tract saw, compared with tract's output.

Inputs and outputs are raw little-endian float32 files; the shapes come from the model.
Prints one JSON object: checker result, max/mean absolute and relative differences.
"""
import argparse
import json
import sys

import numpy as np
import onnx
import onnxruntime as ort


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--input", required=True, help="raw f32 NCHW input")
    ap.add_argument("--tract-output", required=True, help="raw f32 output from tract")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--as-written",
        action="store_true",
        help="no graph optimisation: Q/DQ nodes run one by one around float ops (no fused int8 "
        "kernel, whose u8 x s8 sums saturate on x86 CPUs without VNNI), so the result is the "
        "file's QDQ semantics on every CPU",
    )
    args = ap.parse_args()

    # Full check includes shape inference, which catches wrong static shapes in the builder.
    onnx.checker.check_model(args.model, full_check=True)

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = args.threads
    if args.as_written:
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(args.model, opts, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    shape = [d if isinstance(d, int) else None for d in inp.shape]
    x = np.fromfile(args.input, dtype="<f4")
    if None in shape:
        print(json.dumps({"error": f"symbolic input shape {inp.shape}"}))
        return 2
    x = x.reshape(shape)
    (y,) = sess.run(None, {inp.name: x})
    t = np.fromfile(args.tract_output, dtype="<f4")
    if t.size != y.size:
        print(json.dumps({"error": f"tract output has {t.size} values, ORT {y.size}"}))
        return 1
    t = t.reshape(y.shape)
    diff = np.abs(t - y)
    scale = float(np.max(np.abs(y))) or 1.0
    print(json.dumps({
        "checker": "ok",
        "optimization": "disabled" if args.as_written else "all",
        "ort_version": ort.__version__,
        "onnx_version": onnx.__version__,
        "shape": list(y.shape),
        "max_abs_diff": float(diff.max()),
        "mean_abs_diff": float(diff.mean()),
        "max_rel_diff": float(diff.max()) / scale,
        "ort_mean": float(y.mean()),
        "ort_std": float(y.std()),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
