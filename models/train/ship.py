"""Writes the trained float32 checkpoint as the shipped one: every tensor rounded to IEEE half
(half the file; the builder widens to float32 on load), atomically.

    ship.py TRAINED.safetensors OUT.safetensors
"""

import os
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    src, dst = Path(sys.argv[1]), Path(sys.argv[2])
    tensors = load_file(str(src))
    half = {k: v.to(torch.float16).contiguous() for k, v in tensors.items()}
    worst = max(float(((h.float() - v).abs() / v.abs().clamp(min=1e-3)).max()) for (k, v), h in zip(tensors.items(), half.values()))
    overflow = [k for k, h in half.items() if not torch.isfinite(h).all()]
    if overflow:
        sys.exit(f"ship: {src}: tensors overflow half precision: {overflow}")
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    with safe_open(str(src), framework="pt") as f:
        carried = {k: v for k, v in (f.metadata() or {}).items() if k.startswith("edge_depth.")}
    save_file(half, str(tmp), metadata={"source": src.name, "precision": "float16 (rounded from the float32 training result)", **carried})
    os.chmod(tmp, 0o644)
    os.replace(tmp, dst)
    print(f"wrote {dst} ({dst.stat().st_size / 1e6:.1f} MB, {len(half)} tensors, largest relative rounding {worst:.1e})")


if __name__ == "__main__":
    main()
