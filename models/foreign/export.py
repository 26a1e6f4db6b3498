"""Exports MonoFormer as someone with the public PyTorch code would: timm 0.6.7's own hybrid ViT
(`vit_base_r50_s16_384`: ResNetV2 with weight-standardised `StdConv2dSame` and `GroupNormAct`,
then the ViT) with random weights, DPT's flexible-size forward (position grid resized to the
input's token grid, hooks on backbone stages and blocks), the readout / reassemble and the
MonoFormer decoder of our PyTorch mirror (models/train/monoformer.py).

  python export.py OUT_DIR [--config micro|tiny|hybrid] [--forms torchscript,dynamo] [--seed N]

writes, per exporter, `<config>.<form>.onnx` (the exporter's own output) and
`<config>.<form>.sim.onnx` (after onnxsim), and `<config>.json` (the configuration, versions,
and ONNX Runtime's output on a seeded input for each file). Forms: `torchscript` is
`torch.onnx.export(dynamo=False, opset_version=17)`, `dynamo` is the current default exporter
(`dynamo=True`, onnxscript). Files are written to a temporary name and renamed.
"""

import argparse
import functools
import json
import os
import pathlib
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))
import monoformer  # noqa: E402

import timm  # noqa: E402
from timm.models.layers import GroupNormAct, StdConv2dSame  # noqa: E402
from timm.models.resnetv2 import ResNetV2  # noqa: E402
from timm.models.vision_transformer import VisionTransformer  # noqa: E402
from timm.models.vision_transformer_hybrid import HybridEmbed  # noqa: E402

# The decoder's widths in the builder's configuration format (see `edge-depth models config`).
# `hybrid` is `vit_base_r50_s16_384` itself; `tiny` our tiny configuration; `micro` a smaller
# one whose files stay well under 1 MB, for the fixtures kept in git.
CONFIGS = {
    "hybrid": dict(
        width=640, height=192, img_size=384, stem=64, stages=(256, 512, 1024), depths=(3, 4, 9), groups=32,
        vit_width=768, vit_depth=12, vit_heads=12, mlp_ratio=4.0, hooks=[0, 1, 8, 11],
        level_widths=[256, 512, 768, 768], fusion_widths=[256, 512, 1024, 2048], head_width=32,
    ),
    "tiny": dict(
        width=320, height=96, img_size=128, stem=16, stages=(32, 64, 128), depths=(1, 1, 1), groups=8,
        vit_width=128, vit_depth=4, vit_heads=4, mlp_ratio=4.0, hooks=[0, 1, 1, 3],
        level_widths=[32, 64, 128, 128], fusion_widths=[32, 64, 128, 256], head_width=8,
    ),
    "micro": dict(
        width=128, height=64, img_size=96, stem=16, stages=(32, 32, 32), depths=(1, 1, 1), groups=4,
        vit_width=32, vit_depth=2, vit_heads=2, mlp_ratio=2.0, hooks=[0, 1, 0, 1],
        level_widths=[32, 32, 32, 32], fusion_widths=[16, 16, 16, 16], head_width=8,
    ),
}


def timm_hybrid(c):
    """timm's hybrid as `vit_base_r50_s16_384` builds it (`_resnetv2` + `HybridEmbed`), at `c`'s
    sizes; for `hybrid` this is exactly `timm.create_model("vit_base_r50_s16_384")`."""
    if c is CONFIGS["hybrid"]:
        return timm.create_model("vit_base_r50_s16_384", pretrained=False)
    backbone = ResNetV2(
        layers=c["depths"], channels=c["stages"], stem_chs=c["stem"], num_classes=0, global_pool="",
        in_chans=3, preact=False, stem_type="same", conv_layer=StdConv2dSame,
        norm_layer=functools.partial(GroupNormAct, num_groups=c["groups"]),
    )
    return VisionTransformer(
        img_size=c["img_size"], patch_size=1, embed_dim=c["vit_width"], depth=c["vit_depth"],
        num_heads=c["vit_heads"], mlp_ratio=c["mlp_ratio"], num_classes=0,
        embed_layer=functools.partial(HybridEmbed, backbone=backbone),
    )


class TimmEncoder(nn.Module):
    """`pretrained`: the timm model and the reassemble stages, forward as DPT's `forward_flex`
    with the hybrid's hooks (levels 1, 2 from backbone stages 0, 1; 3, 4 from hooked blocks)."""

    def __init__(self, c):
        super().__init__()
        self.hooks = c["hooks"]
        self.model = timm_hybrid(c)
        self.pos_grid = int(round((self.model.pos_embed.shape[1] - 1) ** 0.5))
        w, lw = c["vit_width"], c["level_widths"]
        self.act_postprocess3 = monoformer.Reassemble(w, lw[2], "keep")
        self.act_postprocess4 = monoformer.Reassemble(w, lw[3], "down")

    def resized_pos_embed(self, gh, gw):
        pe = self.model.pos_embed
        grid = pe[0, 1:].reshape(1, self.pos_grid, self.pos_grid, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(gh, gw), mode="bilinear")
        grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat([pe[:, :1], grid], dim=1)

    def forward(self, x):
        m = self.model
        b, _, h, w = x.shape
        gh, gw = h // 16, w // 16
        bb = m.patch_embed.backbone
        s0 = bb.stages[0](bb.stem(x))
        s1 = bb.stages[1](s0)
        t = m.patch_embed.proj(bb.stages[2](s1)).flatten(2).transpose(1, 2)
        t = torch.cat([m.cls_token.expand(b, -1, -1), t], dim=1) + self.resized_pos_embed(gh, gw)
        hooked = {}
        for i in range(self.hooks[3] + 1):
            t = m.blocks[i](t)
            hooked[i] = t
        l3 = self.act_postprocess3(hooked[self.hooks[2]], gh, gw)
        l4 = self.act_postprocess4(hooked[self.hooks[3]], gh, gw)
        return [s0, s1, l3, l4]


def build(name, seed):
    c = CONFIGS[name]
    torch.manual_seed(seed)
    cfg = {
        "name": name, "encoder": {"kind": "hybrid"}, "width": c["width"], "height": c["height"],
        "vit_width": c["vit_width"], "hooks": c["hooks"], "level_widths": c["level_widths"],
        "fusion_widths": c["fusion_widths"], "head_width": c["head_width"],
    }
    # The mirror's decoder with a stand-in encoder, then timm's encoder in its place.
    net = monoformer.MonoFormer({**cfg, "encoder": {"kind": "vit", "patch": 16}, "vit_heads": 1, "vit_mlp": 1, "vit_depth": 0,
                                 "pos_grid": 1}, gate=0.1)
    net.pretrained = TimmEncoder(c)
    # Random but not degenerate, as trained weights are: a parameter initialised to one value
    # (norm scales of one, shifts and gates of zero) gets noise, which also keeps onnxsim from
    # deleting a multiplication by one; BatchNorm gets running statistics.
    with torch.no_grad():
        for p in net.parameters():
            if p.numel() > 0 and bool((p == p.flatten()[0]).all()):
                p.add_(torch.randn_like(p) * 0.1)
        for mod in net.modules():
            if isinstance(mod, nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.2, 0.2)
                mod.running_var.uniform_(0.5, 1.5)
        monoformer.init_like_builder(net)
    return net.eval(), c


def export(net, x, path, form):
    tmp = path.with_name(path.name + ".tmp")
    with torch.no_grad():
        if form == "torchscript":
            torch.onnx.export(net, (x,), str(tmp), dynamo=False, opset_version=17, input_names=["image"],
                              output_names=["depth"], do_constant_folding=True)
        else:
            torch.onnx.export(net, (x,), str(tmp), dynamo=True, input_names=["image"], output_names=["depth"],
                              external_data=False)
    os.replace(tmp, path)


def simplify(src, dst):
    import onnx
    import onnxsim

    model, ok = onnxsim.simplify(onnx.load(str(src)))
    if not ok:
        sys.exit(f"{src}: onnxsim could not validate the simplified model")
    tmp = dst.with_name(dst.name + ".tmp")
    onnx.save(model, str(tmp))
    os.replace(tmp, dst)


def ort_output(path, x):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return sess.run(None, {sess.get_inputs()[0].name: x})[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--config", default="micro", choices=sorted(CONFIGS))
    ap.add_argument("--forms", default="torchscript,dynamo")
    ap.add_argument("--seed", type=int, default=17)
    a = ap.parse_args()
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    net, c = build(a.config, a.seed)
    x = torch.from_numpy(np.random.default_rng(a.seed).standard_normal((1, 3, c["height"], c["width"]),
                                                                       dtype=np.float32))
    with torch.no_grad():
        reference = net(x).numpy()
    record = {
        "config": a.config, "seed": a.seed, "sizes": c, "torch": torch.__version__, "timm": timm.__version__,
        "parameters": sum(p.numel() for p in net.parameters()), "files": {},
    }
    for form in a.forms.split(","):
        raw = out / f"{a.config}.{form}.onnx"
        export(net, x, raw, form)
        sim = out / f"{a.config}.{form}.sim.onnx"
        simplify(raw, sim)
        for p in (raw, sim):
            y = ort_output(p, x.numpy())
            err = float(np.abs(y - reference).max() / max(np.abs(reference).max(), 1e-12))
            record["files"][p.name] = {"bytes": p.stat().st_size, "ort_vs_torch_max_rel": err}
            print(f"{p}: {p.stat().st_size} bytes, ONNX Runtime vs PyTorch max rel {err:.2e}")
    tmp = out / f"{a.config}.json.tmp"
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, out / f"{a.config}.json")


if __name__ == "__main__":
    main()
