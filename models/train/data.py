"""Training data: the rendered street scenes (`edge-depth render`) in KITTI raw layout.

A split file lists `<date>/<drive> <frame> l` lines; for each, the RGB frame is
`<root>/<drive>/image_02/data/<frame>.png` and its dense depth
`<root>/<drive>/proj_depth/groundtruth/image_02/<frame>.png` (uint16 = metres * 256, 0 where there
is no surface: sky). Everything is loaded once into memory (a few thousand small frames).

The network input is prepared exactly as the runtime's `Preprocess` does it (runtime/src/
preprocess.rs): RGB on [0, 1], bilinear resize with half-pixel centres and no antialiasing, ImageNet
normalisation. Ground truth stays at the rendered resolution, and predictions are resized to it,
as evaluation does.
"""

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
KITTI_DEPTH_SCALE = 256.0


def read_split(root, name):
    path = Path(root) / name
    entries = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 3 or fields[2] not in ("l", "r"):
            raise ValueError(f"{path}:{number}: expected `<folder> <frame> l|r`, got {line!r}")
        entries.append((fields[0], int(fields[1]), fields[2]))
    if not entries:
        raise ValueError(f"{path}: no entries")
    return entries


def frame_paths(root, entry):
    folder, frame, side = entry
    cam = "image_02" if side == "l" else "image_03"
    drive = Path(root) / folder
    name = f"{frame:010d}.png"
    return drive / cam / "data" / name, drive / "proj_depth" / "groundtruth" / cam / name


def load_frames(root, split, limit=None):
    """uint8 images [N, H, W, 3] and float32 depth [N, H, W] (0 = invalid) of a split."""
    entries = read_split(root, split)
    if limit:
        entries = entries[:limit]
    images, depths = [], []
    for entry in entries:
        rgb_path, depth_path = frame_paths(root, entry)
        images.append(np.asarray(Image.open(rgb_path).convert("RGB")))
        depth = np.asarray(Image.open(depth_path), dtype=np.uint16).astype(np.float32) / KITTI_DEPTH_SCALE
        if depth.shape != images[-1].shape[:2]:
            raise ValueError(f"{depth_path}: depth is {depth.shape}, image {images[-1].shape[:2]}")
        depths.append(depth)
    return np.stack(images), np.stack(depths), entries


def network_input(rgb_u8, width, height):
    """[N, H, W, 3] uint8 -> [N, 3, height, width] normalised, as the runtime prepares a frame."""
    x = rgb_u8.permute(0, 3, 1, 2).float() / 255.0
    if x.shape[2:] != (height, width):
        x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=False)
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std
