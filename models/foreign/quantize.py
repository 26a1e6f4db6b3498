"""Quantizes an ONNX model the way other tools' users do, for edge-depth's foreign-file tests.

  python quantize.py ort MODEL.onnx FRAMES_DIR OUT.onnx [--method minmax|percentile|entropy]
                                                     [--activations uint8|int16] [--weights int8|int16]
  python quantize.py nncf MODEL.onnx FRAMES_DIR OUT.onnx

`ort` is ONNX Runtime's `quantize_static` with its defaults (QDQ format, per-channel weights,
QUInt8 activations, QInt8 weights); `--activations int16` asks it for QInt16 activations, which
it writes as contrib-domain (`com.microsoft`) Q/DQ pairs, as its documentation says for 16-bit
types, and `--weights int16` QInt16 weights (contrib-domain DequantizeLinear of int16 codes); `nncf` is `nncf.quantize` on the ONNX model with its defaults. Frames are read with OpenCV, resized bilinearly to the model's input size and normalised
with the ImageNet mean and deviation, as edge-depth's preprocessing does.
"""

import argparse
import pathlib
import sys

import cv2
import numpy as np
import onnx

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def input_shape(model):
    inp = model.graph.input[0]
    dims = [d.dim_value for d in inp.type.tensor_type.shape.dim]
    if len(dims) != 4 or any(d <= 0 for d in dims[1:]):
        sys.exit(f"{inp.name}: expected a fixed N x 3 x H x W input, got {dims}")
    return inp.name, dims[2], dims[3]


def frames(folder, height, width):
    paths = sorted(p for p in pathlib.Path(folder).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not paths:
        sys.exit(f"{folder}: no .png or .jpg frames")
    for p in paths:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            sys.exit(f"{p}: not an image OpenCV can read")
        rgb = cv2.cvtColor(cv2.resize(bgr, (width, height), interpolation=cv2.INTER_LINEAR), cv2.COLOR_BGR2RGB)
        x = (rgb.astype(np.float32) / 255.0 - MEAN) / STD
        yield x.transpose(2, 0, 1)[None].copy()


def quantize_ort(src, data, dst, method, activations, weights="int8"):
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    name, h, w = input_shape(onnx.load(src, load_external_data=False))

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(frames(data, h, w))

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {name: x}

    methods = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile, "entropy": CalibrationMethod.Entropy}
    extra = {}
    if activations == "int16":
        extra["activation_type"] = QuantType.QInt16
    if weights == "int16":
        extra["weight_type"] = QuantType.QInt16
    if extra:
        extra["extra_options"] = {"UseQDQContribOps": True}
    quantize_static(src, dst, Reader(), quant_format=QuantFormat.QDQ, per_channel=True, calibrate_method=methods[method], **extra)


def quantize_nncf(src, data, dst):
    import nncf

    model = onnx.load(src)
    name, h, w = input_shape(model)
    dataset = nncf.Dataset(list(frames(data, h, w)), lambda x: {name: x})
    onnx.save(nncf.quantize(model, dataset), dst)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("tool", choices=["ort", "nncf"])
    ap.add_argument("model")
    ap.add_argument("frames")
    ap.add_argument("out")
    ap.add_argument("--method", default="minmax", choices=["minmax", "percentile", "entropy"])
    ap.add_argument("--activations", default="uint8", choices=["uint8", "int16"])
    ap.add_argument("--weights", default="int8", choices=["int8", "int16"])
    a = ap.parse_args()
    if a.tool == "ort":
        quantize_ort(a.model, a.frames, a.out, a.method, a.activations, a.weights)
    else:
        quantize_nncf(a.model, a.frames, a.out)


if __name__ == "__main__":
    main()
