#!/usr/bin/env python3
"""OpenCV reference for the texture-shifted sets (MonoFormer paper, appendix).

Usage: opencv_shift.py INPUT OUT_DIR

Reads INPUT with cv2.imread (BGR, as the paper's pipeline does), runs
cv2.stylization(sigma_s=60, sigma_r=0.45) and cv2.pencilSketch(sigma_s=60,
sigma_r=0.07, shade_factor=0.02), and writes OUT_DIR/watercolor.png (colour)
and OUT_DIR/pencil.png (the grey output). Used only by
evaluation/tests/shift_fidelity.rs to check the Rust port; give it a PNG so
both sides decode identical pixels.
"""
import os
import sys

import cv2


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    src, out_dir = sys.argv[1], sys.argv[2]
    img = cv2.imread(src, cv2.IMREAD_COLOR)
    if img is None:
        print(f"{src}: cannot read image", file=sys.stderr)
        return 1
    os.makedirs(out_dir, exist_ok=True)
    water = cv2.stylization(img, sigma_s=60, sigma_r=0.45)
    gray, _color = cv2.pencilSketch(img, sigma_s=60, sigma_r=0.07, shade_factor=0.02)
    ok = cv2.imwrite(os.path.join(out_dir, "watercolor.png"), water)
    ok = cv2.imwrite(os.path.join(out_dir, "pencil.png"), gray) and ok
    if not ok:
        print(f"{out_dir}: cannot write results", file=sys.stderr)
        return 1
    print(f"opencv {cv2.__version__}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
