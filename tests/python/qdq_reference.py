"""QDQ semantics in float64: an oracle that cannot depend on the CPU.

Runs a small ONNX graph (QuantizeLinear, DequantizeLinear, Conv, MatMul, Gemm, Add, Mul, Relu,
Reshape, Identity) with numpy. QuantizeLinear rounds float32(x) / float32(scale) half to even
and saturates, as the ONNX definition says; every other op computes in float64, so the only
rounding left is the quantizers' own. ONNX Runtime's int8 kernels on x86 CPUs without VNNI
accumulate u8 x s8 pairs in saturating 16-bit sums (vpmaddubsw): a reference there would
depend on the machine; this one does not.

Inputs are raw little-endian float32 (shape from the model); the output is written as raw
float64. Prints one JSON line: output shape and the ops it ran.
"""
import argparse
import json
import sys

import numpy as np
import onnx
from onnx import numpy_helper


def attr(node, name, default=None):
    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


def quantize(x, scale, zero_point):
    dtype = zero_point.dtype if zero_point is not None else np.uint8
    zp = np.int64(0) if zero_point is None else zero_point.astype(np.int64)
    q = np.rint(np.float32(x) / np.float32(scale)).astype(np.float64) + zp
    info = np.iinfo(dtype)
    return np.clip(q, info.min, info.max).astype(dtype)


def dequantize(q, scale, zero_point, axis):
    q = q.astype(np.float64)
    scale = np.asarray(scale, dtype=np.float64)
    zp = np.zeros_like(scale) if zero_point is None else zero_point.astype(np.float64)
    if scale.ndim == 1 and scale.size > 1:
        shape = [1] * q.ndim
        shape[axis] = scale.size
        scale, zp = scale.reshape(shape), zp.reshape(shape)
    return (q - zp) * scale


def conv(x, w, b, node):
    n, c, h, wd = x.shape
    co, ci, kh, kw = w.shape
    if attr(node, "group", 1) != 1 or ci != c:
        raise ValueError(f"{node.name}: only group 1 convolutions")
    sh, sw = attr(node, "strides", [1, 1])
    dh, dw = attr(node, "dilations", [1, 1])
    top, left, bottom, right = attr(node, "pads", [0, 0, 0, 0])
    xp = np.zeros((n, c, h + top + bottom, wd + left + right))
    xp[:, :, top:top + h, left:left + wd] = x
    oh = (xp.shape[2] - (kh - 1) * dh - 1) // sh + 1
    ow = (xp.shape[3] - (kw - 1) * dw - 1) // sw + 1
    out = np.zeros((n, co, oh, ow))
    for ky in range(kh):
        for kx in range(kw):
            patch = xp[:, :, ky * dh:ky * dh + (oh - 1) * sh + 1:sh, kx * dw:kx * dw + (ow - 1) * sw + 1:sw]
            out += np.einsum("nchw,oc->nohw", patch, w[:, :, ky, kx])
    if b is not None:
        out += b.reshape(1, co, 1, 1)
    return out


def run(model, x):
    g = model.graph
    values = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    inputs = [i for i in g.input if i.name not in values]
    values[inputs[0].name] = x.astype(np.float64)
    ran = set()
    for node in g.node:
        get = lambda i: values[node.input[i]] if i < len(node.input) and node.input[i] else None
        op = node.op_type
        if op == "QuantizeLinear":
            y = quantize(get(0), get(1), get(2))
        elif op == "DequantizeLinear":
            y = dequantize(get(0), get(1), get(2), attr(node, "axis", 1))
        elif op == "Conv":
            y = conv(get(0).astype(np.float64), get(1).astype(np.float64), get(2), node)
        elif op == "MatMul":
            y = np.matmul(get(0).astype(np.float64), get(1).astype(np.float64))
        elif op == "Gemm":
            a, b = get(0).astype(np.float64), get(1).astype(np.float64)
            a = a.T if attr(node, "transA", 0) else a
            b = b.T if attr(node, "transB", 0) else b
            y = attr(node, "alpha", 1.0) * (a @ b)
            if get(2) is not None:
                y = y + attr(node, "beta", 1.0) * get(2)
        elif op == "Add":
            y = get(0) + get(1)
        elif op == "Mul":
            y = get(0) * get(1)
        elif op == "Relu":
            y = np.maximum(get(0), 0)
        elif op == "Reshape":
            y = get(0).reshape([int(d) for d in get(1)])
        elif op == "Identity":
            y = get(0)
        else:
            raise ValueError(f"{node.name}: {op} is not in this reference")
        values[node.output[0]] = y
        ran.add(op)
    return values[g.output[0].name], sorted(ran)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--input", required=True, help="raw f32 input")
    ap.add_argument("--output", required=True, help="raw f64 output to write")
    args = ap.parse_args()
    model = onnx.load(args.model)
    inp = [i for i in model.graph.input if i.name not in {t.name for t in model.graph.initializer}][0]
    shape = [d.dim_value for d in inp.type.tensor_type.shape.dim]
    x = np.fromfile(args.input, dtype="<f4").reshape(shape)
    y, ran = run(model, x)
    np.asarray(y, dtype="<f8").tofile(args.output)
    print(json.dumps({"shape": list(np.shape(y)), "ops": ran}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
