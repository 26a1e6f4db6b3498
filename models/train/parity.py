"""Parity: the PyTorch module (monoformer.py) and the ONNX that the Rust builder emits from the same
safetensors file compute the same function.

    parity.py --edge-depth BIN [--weights W.safetensors] [--image IMG] [--out DIR] [--tol 1e-4]

Without --weights every parameter (and BatchNorm statistic) is drawn at random, wider than any
initialisation, so no gate or attention is an identity. The builder writes the ONNX
(`models build --weights`), ONNX Runtime runs it, and the maximum absolute difference of the inverse
depth against PyTorch (eval mode, float32) must be within --tol, on a real photo and on noise.
Exit 1 when it is not. With --out the inputs and PyTorch's output are kept as raw float32 files (the
golden that the Rust test `trained_tiny_matches_pytorch` compares tract against).
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from monoformer import MonoFormer, checkpoint_tensors  # noqa: E402
from data import IMAGENET_MEAN, IMAGENET_STD  # noqa: E402


def randomised(model, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if not t.is_floating_point():
                continue
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            elif name.endswith(("alpha", "beta", "gamma")) and t.numel() == 1:
                t.copy_(torch.rand(t.shape, generator=g) * 0.5 + 0.25)
            else:
                scale = 0.5 if t.dim() <= 1 else 1.0 / max(1, t[0].numel()) ** 0.5
                t.copy_(torch.randn(t.shape, generator=g) * scale)
    return model


def photo_tensor(path, width, height):
    """The runtime's preprocessing: RGB on [0, 1], bilinear half-pixel resize, ImageNet normalisation."""
    rgb = torch.from_numpy(np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0)
    x = rgb.permute(2, 0, 1)[None]
    x = torch.nn.functional.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=False)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edge-depth", required=True, help="the edge-depth binary")
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--weights", type=Path, help="safetensors checkpoint (default: random parameters)")
    ap.add_argument("--image", type=Path, default=Path(__file__).resolve().parents[2] / "samples" / "street" / "drive9002_0010.png")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--out", type=Path, help="keep inputs, PyTorch output and the report here")
    a = ap.parse_args()

    cfg = json.loads(subprocess.check_output([a.edge_depth, "models", "config", "--config", a.config]))
    model = MonoFormer(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        weights = a.weights
        if weights is None:
            weights = tmp / "random.safetensors"
            save_file(checkpoint_tensors(randomised(model, a.seed)), str(weights))
        state = {k: v.float() for k, v in load_file(str(weights)).items()}
        missing, unexpected = model.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.endswith("num_batches_tracked")]
        if missing or unexpected:
            sys.exit(f"parity: {weights}: missing {missing[:5]}, unexpected {unexpected[:5]}")
        model.eval()
        onnx_path = tmp / "model.onnx"
        subprocess.run([a.edge_depth, "models", "build", "--config", a.config, "--weights", str(weights), "--out", str(onnx_path)], check=True)
        session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
        h, w = cfg["height"], cfg["width"]
        noise = torch.from_numpy(np.random.default_rng(a.seed).standard_normal((1, 3, h, w)).astype(np.float32))
        inputs = {"photo": photo_tensor(a.image, w, h), "noise": noise}
        report = {"weights": str(a.weights or f"random(seed={a.seed})"), "config": a.config, "tolerance": a.tol, "inputs": {}}
        ok = True
        for name, x in inputs.items():
            with torch.no_grad():
                ours = model(x).numpy()
            theirs = session.run(None, {"image": x.numpy()})[0]
            diff = float(np.abs(ours - theirs).max())
            scale = float(np.abs(ours).max())
            ok &= diff <= a.tol
            report["inputs"][name] = {"max_abs_diff": diff, "max_abs_output": scale, "mean_output": float(ours.mean())}
            print(f"{name}: max |pytorch - onnx| = {diff:.3e} (output max {scale:.3e}, mean {ours.mean():.3e})")
            if a.out:
                a.out.mkdir(parents=True, exist_ok=True)
                # Raw little-endian float32, the integration tests' format (tests/lib.rs).
                x.numpy().astype("<f4").tofile(a.out / f"{name}_input.f32")
                ours.astype("<f4").tofile(a.out / f"{name}_pytorch.f32")
        report["passed"] = bool(ok)
        if a.out:
            (a.out / "parity.json").write_text(json.dumps(report, indent=2) + "\n")
    if not ok:
        sys.exit(f"parity: above tolerance {a.tol}")
    print(f"parity: within {a.tol}")


if __name__ == "__main__":
    main()
