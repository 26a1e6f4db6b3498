"""Supervised training of MonoFormer (monoformer.py) on rendered street scenes (data.py).

    train.py --edge-depth BIN --data ROOT --out DIR [--config tiny] [--phases 320x96:2000]
             [--batch B] [--seed S]

The network predicts inverse depth in 1/m, as the runtime reads it (depth = 1 / output). The loss is
the scale-invariant log error (Eigen et al., lambda 0.85) on pixels with a surface, per image, plus
a small pull of the inverse depth towards 0 on sky pixels (no surface: depth beyond any range).
Predictions are resized to the ground truth's resolution first, as evaluation does.

Phases: steps may run at other input sizes first (one cosine learning-rate schedule spans them;
the position embedding is resized to each size's token grid in forward, as the builder does).
The shipped recipe trains at the configuration's own size throughout: a first model spent most
steps at 192x64 and transferred poorly to 320x96, because the channel attention's energies grow
with the pixel count.

Augmentation: horizontal flips and photometric jitter (brightness, contrast, saturation, channel
gains, gamma), no geometric change that would move the horizon. Determinism: one seed drives the
initialisation, batch order and augmentation; the step count, not wall time, ends training.

--init continues from an earlier run's checkpoint (a second stage); the earlier recipe is embedded.

Writes DIR/tiny.safetensors (float32), DIR/recipe.json (arguments, data manifest hash, versions,
loss curve, held-out metrics), DIR/train-log.jsonl.
"""

import argparse
import hashlib
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from data import IMAGENET_MEAN, IMAGENET_STD, load_frames, network_input  # noqa: E402
from monoformer import MonoFormer, checkpoint_tensors, init_like_builder, parameter_count  # noqa: E402

SILOG_LAMBDA = 0.85
SKY_WEIGHT = 0.5
# The input normalisation of every frame (data.network_input), in the checkpoint's metadata:
# `edge-depth models build` writes it into the model, and the runtime prepares frames with it.
INPUT_METADATA = {"edge_depth.mean": ",".join(map(str, IMAGENET_MEAN)), "edge_depth.std": ",".join(map(str, IMAGENET_STD))}
MIN_INVERSE = 1e-3  # 1 km: the depth a zero output is clamped to inside the loss


def silog(pred_inv, gt):
    """Per-image scale-invariant log error over pixels with ground truth, averaged over the batch."""
    losses = []
    for p, g in zip(pred_inv, gt):
        valid = g > 0
        if valid.sum() < 16:
            continue
        d = -torch.log(p[valid].clamp(min=MIN_INVERSE)) - torch.log(g[valid])
        losses.append(torch.sqrt((d * d).mean() - SILOG_LAMBDA * d.mean() ** 2 + 1e-8))
    return torch.stack(losses).mean()


def sky_loss(pred_inv, gt):
    sky = gt == 0
    return pred_inv[sky].abs().mean() if sky.any() else pred_inv.sum() * 0.0


def jitter(rgb, rng):
    """Photometric augmentation on [0, 1] images [N, 3, H, W]; one draw per image."""
    n = rgb.shape[0]
    draw = lambda lo, hi, *shape: torch.from_numpy(rng.uniform(lo, hi, size=(n, *shape)).astype(np.float32))
    x = rgb * draw(0.75, 1.25, 1, 1, 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * draw(0.7, 1.3, 1, 1, 1) + mean
    grey = x.mean(dim=1, keepdim=True)
    x = (x - grey) * draw(0.5, 1.5, 1, 1, 1) + grey
    x = x * draw(0.9, 1.1, 3, 1, 1)
    x = x.clamp(0, 1) ** draw(0.8, 1.25, 1, 1, 1)
    return x


def normalise(x):
    mean = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
    std = torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1)
    return (x - mean) / std


def metrics(pred_inv, gt, max_depth=80.0):
    """Median-scaled AbsRel, RMSE, delta<1.25 over images (Monodepth2's protocol, no crop)."""
    rows = []
    for p, g in zip(pred_inv, gt):
        valid = (g > 1e-3) & (g < max_depth)
        if valid.sum() == 0:
            continue
        pred = 1.0 / p[valid].clamp(min=MIN_INVERSE)
        truth = g[valid]
        pred = (pred * truth.median() / pred.median()).clamp(1e-3, max_depth)
        ratio = torch.maximum(pred / truth, truth / pred)
        rows.append([((pred - truth).abs() / truth).mean(), ((pred - truth) ** 2).mean().sqrt(), (ratio < 1.25).float().mean()])
    m = torch.tensor(rows).mean(dim=0)
    return {"abs_rel": float(m[0]), "rmse": float(m[1]), "a1": float(m[2])}


def evaluate(model, images, depths, width, height, batch=8):
    model.eval()
    preds = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = network_input(images[i : i + batch], width, height)
            inv = model(x)
            preds.append(F.interpolate(inv, size=depths.shape[1:], mode="bilinear", align_corners=False)[:, 0])
    model.train()
    return metrics(torch.cat(preds), depths)


def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edge-depth", required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--phases", default="320x96:2000", help="WxH:steps,... run in order")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=8e-4)
    ap.add_argument("--weight-decay", type=float, default=1e-2)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--init", type=Path, help="start from this checkpoint (a previous run's DIR/tiny.safetensors) instead of the builder's initialisation")
    a = ap.parse_args()

    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    rng = np.random.default_rng(a.seed)
    cfg = json.loads(subprocess.check_output([a.edge_depth, "models", "config", "--config", a.config]))
    width, height = cfg["width"], cfg["height"]
    phases = []
    for part in a.phases.split(","):
        size, steps = part.split(":")
        w, h = (int(v) for v in size.lower().split("x"))
        if w % 32 or h % 32 or int(steps) <= 0:
            sys.exit(f"train: phase {part!r}: sizes must be multiples of 32 and steps positive")
        phases += [(w, h)] * int(steps)
    a.steps = len(phases)

    t0 = time.time()
    train_rgb, train_depth, train_entries = load_frames(a.data, "train_files.txt")
    test_rgb, test_depth, test_entries = load_frames(a.data, "test_files.txt")
    train_rgb, train_depth = torch.from_numpy(train_rgb), torch.from_numpy(train_depth)
    test_rgb, test_depth = torch.from_numpy(test_rgb), torch.from_numpy(test_depth)
    print(f"data: {len(train_entries)} train / {len(test_entries)} held-out frames {tuple(train_rgb.shape[1:3])} in {time.time() - t0:.0f} s", flush=True)

    model = init_like_builder(MonoFormer(cfg)).train()
    init_recipe = None
    if a.init:
        state = {k: v.float() for k, v in load_file(str(a.init)).items()}
        missing, unexpected = model.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.endswith("num_batches_tracked")]
        if missing or unexpected:
            sys.exit(f"train: {a.init}: missing {missing[:5]}, unexpected {unexpected[:5]}")
        previous = a.init.parent / "recipe.json"
        init_recipe = json.loads(previous.read_text()) if previous.exists() else None
        print(f"init: {a.init} (recipe {'found' if init_recipe else 'not found'})", flush=True)
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (decay if p.dim() > 1 and "pos_embed" not in name and "cls_token" not in name else no_decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": a.weight_decay}, {"params": no_decay, "weight_decay": 0.0}], lr=a.lr)
    schedule = lambda s: min(1.0, (s + 1) / a.warmup) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * s / a.steps)))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)

    a.out.mkdir(parents=True, exist_ok=True)
    log = open(a.out / "train-log.jsonl", "w")
    curve, evals = [], []
    start = time.time()
    order = rng.permutation(len(train_entries))
    cursor = 0
    for step in range(a.steps):
        if cursor + a.batch > len(order):
            order, cursor = rng.permutation(len(train_entries)), 0
        idx = torch.from_numpy(order[cursor : cursor + a.batch])
        cursor += a.batch
        rgb = train_rgb[idx].permute(0, 3, 1, 2).float() / 255.0
        gt = train_depth[idx]
        flip = torch.from_numpy(rng.random(a.batch) < 0.5)
        rgb[flip] = rgb[flip].flip(-1)
        gt[flip] = gt[flip].flip(-1)
        rgb = jitter(rgb, rng)
        pw, ph = phases[step]
        x = normalise(F.interpolate(rgb, size=(ph, pw), mode="bilinear", align_corners=False, antialias=False))
        inv = F.interpolate(model(x), size=gt.shape[1:], mode="bilinear", align_corners=False)[:, 0]
        loss_depth = silog(inv, gt)
        loss = loss_depth + SKY_WEIGHT * sky_loss(inv, gt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        curve.append(float(loss_depth.detach()))
        if step % 10 == 0 or step == a.steps - 1:
            elapsed = time.time() - start
            eta = elapsed / (step + 1) * (a.steps - step - 1)
            recent = float(np.mean(curve[-50:]))
            print(f"step {step + 1}/{a.steps} {pw}x{ph} silog {recent:.4f} lr {sched.get_last_lr()[0]:.2e} {elapsed / 60:.1f} min, eta {eta / 60:.1f} min", flush=True)
            log.write(json.dumps({"step": step + 1, "silog": recent, "elapsed_s": elapsed}) + "\n")
            log.flush()
        if (step + 1) % a.eval_every == 0 or step == a.steps - 1:
            m = evaluate(model, test_rgb, test_depth, width, height)
            m["step"] = step + 1
            evals.append(m)
            print(f"held-out: abs_rel {m['abs_rel']:.4f} rmse {m['rmse']:.3f} a1 {m['a1']:.4f}", flush=True)
            log.write(json.dumps({"eval": m}) + "\n")
            log.flush()
            save_file(checkpoint_tensors(model.eval()), str(a.out / f"{a.config}.safetensors"), metadata=INPUT_METADATA)
            model.train()

    model.eval()
    weights = a.out / f"{a.config}.safetensors"
    save_file(checkpoint_tensors(model), str(weights), metadata=INPUT_METADATA)
    manifest = a.data / "scenes.json"
    recipe = {
        "config": cfg,
        "arguments": {k: str(v) if isinstance(v, Path) else v for k, v in vars(a).items()},
        "input": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD), "note": "(rgb / 255 - mean) / std, as data.network_input prepared every training frame"},
        "loss": {"silog_lambda": SILOG_LAMBDA, "sky_weight": SKY_WEIGHT, "min_inverse": MIN_INVERSE},
        "data": {
            "root": str(a.data),
            "scenes_manifest_sha256": sha256(manifest) if manifest.exists() else None,
            "train_frames": len(train_entries),
            "held_out_frames": len(test_entries),
        },
        "parameters": parameter_count(model),
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "python": sys.version.split()[0]},
        "train_seconds": round(time.time() - start),
        "held_out": evals,
        "weights_sha256": sha256(weights),
    }
    if a.init:
        recipe["init"] = {"weights_sha256": sha256(a.init), "recipe": init_recipe}
    (a.out / "recipe.json").write_text(json.dumps(recipe, indent=2) + "\n")
    print(f"wrote {weights} and {a.out / 'recipe.json'}")


if __name__ == "__main__":
    main()
