"""MonoFormer in PyTorch, block for block the network that the Rust builder (models/src) emits.

Parameter names are the checkpoint keys the builder reads (`pretrained.model.blocks.0.attn.qkv.weight`,
`DA.layer1.pam.alpha`, ...), so `state_dict()` written to safetensors is a file that
`edge-depth models build --weights` turns into ONNX. The configuration is the builder's own, as
printed by `edge-depth models config --config tiny`: there is one definition of the widths.

Each class names the Rust function it mirrors. Where the builder folds something at export time
(StdConv's weight standardisation, BatchNorm's statistics, the position-grid resize) this module
computes it in forward, so training sees the same function.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def same_pads(size, k, s):
    """layers.rs `same_pad`: total padding of TF "same", the extra pixel at the end."""
    out = -(-size // s)
    total = max((out - 1) * s + k - size, 0)
    return total // 2, total - total // 2


def pad_same(x, k, s, value=0.0):
    top, bottom = same_pads(x.shape[2], k, s)
    left, right = same_pads(x.shape[3], k, s)
    return F.pad(x, (left, right, top, bottom), value=value)


class StdConv2dSame(nn.Conv2d):
    """layers.rs `std_conv_same`: weight standardised per output channel (eps 1e-8), same padding."""

    def __init__(self, cin, cout, k, stride=1):
        super().__init__(cin, cout, k, stride=stride, padding=0, bias=False)

    def forward(self, x):
        w = self.weight
        mean = w.mean(dim=(1, 2, 3), keepdim=True)
        var = w.var(dim=(1, 2, 3), unbiased=False, keepdim=True)
        w = (w - mean) / torch.sqrt(var + 1e-8)
        return F.conv2d(pad_same(x, self.kernel_size[0], self.stride[0]), w, None, self.stride)


class GroupNormAct(nn.GroupNorm):
    """layers.rs `group_norm`: GroupNorm (eps 1e-5), then ReLU when `relu`."""

    def __init__(self, groups, c, relu):
        super().__init__(groups, c, eps=1e-5)
        self.relu = relu

    def forward(self, x):
        y = super().forward(x)
        return F.relu(y) if self.relu else y


class Stem(nn.Module):
    """resnet.rs `stem`: 7x7/2 StdConv, GroupNorm + ReLU, 3x3/2 max-pool with -inf same padding."""

    def __init__(self, width, groups):
        super().__init__()
        self.conv = StdConv2dSame(3, width, 7, 2)
        self.norm = GroupNormAct(groups, width, relu=True)

    def forward(self, x):
        y = self.norm(self.conv(x))
        return F.max_pool2d(pad_same(y, 3, 2, value=float("-inf")), 3, 2)


class Downsample(nn.Module):
    def __init__(self, cin, cout, stride, groups):
        super().__init__()
        self.conv = StdConv2dSame(cin, cout, 1, stride)
        self.norm = GroupNormAct(groups, cout, relu=False)

    def forward(self, x):
        return self.norm(self.conv(x))


class Bottleneck(nn.Module):
    """resnet.rs `bottleneck`: 1x1 -> 3x3 (stride) -> 1x1 at out/4, projected shortcut when asked."""

    def __init__(self, cin, cout, stride, project, groups):
        super().__init__()
        mid = cout // 4
        self.downsample = Downsample(cin, cout, stride, groups) if project else None
        self.conv1 = StdConv2dSame(cin, mid, 1)
        self.norm1 = GroupNormAct(groups, mid, relu=True)
        self.conv2 = StdConv2dSame(mid, mid, 3, stride)
        self.norm2 = GroupNormAct(groups, mid, relu=True)
        self.conv3 = StdConv2dSame(mid, cout, 1)
        self.norm3 = GroupNormAct(groups, cout, relu=False)

    def forward(self, x):
        shortcut = x if self.downsample is None else self.downsample(x)
        y = self.norm1(self.conv1(x))
        y = self.norm2(self.conv2(y))
        y = self.norm3(self.conv3(y))
        return F.relu(y + shortcut)


class Stage(nn.Module):
    def __init__(self, cin, cout, depth, stride, groups):
        super().__init__()
        self.blocks = nn.ModuleList(
            Bottleneck(cin if i == 0 else cout, cout, stride if i == 0 else 1, i == 0, groups) for i in range(depth)
        )

    def forward(self, x):
        for block in self.blocks:
            x = block(x)
        return x


class Backbone(nn.Module):
    def __init__(self, enc):
        super().__init__()
        g = enc["group_norm_groups"]
        widths, depths = enc["stage_widths"], enc["stage_depths"]
        self.stem = Stem(enc["stem_width"], g)
        cins = [enc["stem_width"], widths[0], widths[1]]
        self.stages = nn.ModuleList(Stage(cins[i], widths[i], depths[i], 1 if i == 0 else 2, g) for i in range(3))


class PatchEmbed(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        enc = cfg["encoder"]
        c = cfg["vit_width"]
        if enc["kind"] == "hybrid":
            self.backbone = Backbone(enc)
            self.proj = nn.Conv2d(enc["stage_widths"][2], c, 1)
        else:
            self.backbone = None
            self.proj = nn.Conv2d(3, c, enc["patch"], stride=enc["patch"])


class Attention(nn.Module):
    """vit.rs `attention`: qkv, softmax(q k^T d^-1/2) v, projection."""

    def __init__(self, c, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(c, 3 * c)
        self.proj = nn.Linear(c, c)

    def forward(self, x):
        n, t, c = x.shape
        d = c // self.heads
        q, k, v = self.qkv(x).reshape(n, t, 3, self.heads, d).permute(2, 0, 3, 1, 4)
        attn = torch.softmax((q @ k.transpose(-2, -1)) * d**-0.5, dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(n, t, c))


class Mlp(nn.Module):
    def __init__(self, c, hidden):
        super().__init__()
        self.fc1 = nn.Linear(c, hidden)
        self.fc2 = nn.Linear(hidden, c)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """vit.rs `block`: pre-LayerNorm (eps 1e-6) attention and MLP with residuals."""

    def __init__(self, c, heads, mlp):
        super().__init__()
        self.norm1 = nn.LayerNorm(c, eps=1e-6)
        self.attn = Attention(c, heads)
        self.norm2 = nn.LayerNorm(c, eps=1e-6)
        self.mlp = Mlp(c, mlp)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class VisionTransformer(nn.Module):
    """`pretrained.model`: patch embedding (behind the ResNet for hybrid), readout token, the
    position grid resized to the input's token grid (vit.rs `tokens`), blocks."""

    def __init__(self, cfg):
        super().__init__()
        c, grid = cfg["vit_width"], cfg["pos_grid"]
        self.grid = grid
        self.patch_embed = PatchEmbed(cfg)
        self.cls_token = nn.Parameter(torch.randn(1, 1, c) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, grid * grid + 1, c) * 0.02)
        self.blocks = nn.ModuleList(Block(c, cfg["vit_heads"], cfg["vit_mlp"]) for _ in range(cfg["vit_depth"]))

    def position_embedding(self, h, w):
        c = self.pos_embed.shape[2]
        grid = self.pos_embed[:, 1:].reshape(1, self.grid, self.grid, c).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h, w), mode="bilinear", align_corners=False)
        return torch.cat([self.pos_embed[:, :1], grid.flatten(2).transpose(1, 2)], dim=1)

    def tokens(self, fmap):
        n, _, h, w = fmap.shape
        seq = fmap.flatten(2).transpose(1, 2)
        joined = torch.cat([self.cls_token.expand(n, -1, -1), seq], dim=1)
        return joined + self.position_embedding(h, w)


class Readout(nn.Module):
    """reassemble.rs `project_readout`: Linear(2C -> C) over concat(token, readout), GELU."""

    def __init__(self, c):
        super().__init__()
        self.project = nn.Sequential(nn.Linear(2 * c, c), nn.GELU())

    def forward(self, x):
        tokens, readout = x[:, 1:], x[:, :1].expand_as(x[:, 1:])
        return self.project(torch.cat([tokens, readout], dim=-1))


class Reassemble(nn.ModuleList):
    """reassemble.rs `reassemble` (`act_postprocessN`): readout, tokens to map (indices 1, 2 carry no
    parameters), 1x1 conv, then resampling: "keep", ("up", factor) or "down"."""

    def __init__(self, c, out, resample):
        layers = [Readout(c), nn.Identity(), nn.Identity(), nn.Conv2d(c, out, 1)]
        if resample == "down":
            layers.append(nn.Conv2d(out, out, 3, stride=2, padding=1))
        elif resample != "keep":
            factor = resample[1]
            layers.append(nn.ConvTranspose2d(out, out, factor, stride=factor))
        super().__init__(layers)

    def forward(self, x, h, w):
        y = self[0](x)
        y = y.transpose(1, 2).reshape(y.shape[0], y.shape[2], h, w)
        for layer in list(self)[3:]:
            y = layer(y)
        return y


class Encoder(nn.Module):
    """monoformer.rs `encoder_levels`: `pretrained` with its ViT and reassemble stages."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.model = VisionTransformer(cfg)
        c, lw = cfg["vit_width"], cfg["level_widths"]
        if cfg["encoder"]["kind"] != "hybrid":
            self.act_postprocess1 = Reassemble(c, lw[0], ("up", 4))
            self.act_postprocess2 = Reassemble(c, lw[1], ("up", 2))
        self.act_postprocess3 = Reassemble(c, lw[2], "keep")
        self.act_postprocess4 = Reassemble(c, lw[3], "down")

    def forward(self, image):
        cfg, m = self.cfg, self.model
        gh, gw = image.shape[2] // 16, image.shape[3] // 16
        if m.patch_embed.backbone is not None:
            bb = m.patch_embed.backbone
            s0 = bb.stages[0](bb.stem(image))
            s1 = bb.stages[1](s0)
            x = m.tokens(m.patch_embed.proj(bb.stages[2](s1)))
        else:
            x = m.tokens(m.patch_embed.proj(image))
        hooked = {}
        for i in range(cfg["hooks"][3] + 1):
            x = m.blocks[i](x)
            hooked[i] = x
        hooks = cfg["hooks"]
        if m.patch_embed.backbone is not None:
            l1, l2 = s0, s1
        else:
            l1 = self.act_postprocess1(hooked[hooks[0]], gh, gw)
            l2 = self.act_postprocess2(hooked[hooks[1]], gh, gw)
        l3 = self.act_postprocess3(hooked[hooks[2]], gh, gw)
        l4 = self.act_postprocess4(hooked[hooks[3]], gh, gw)
        return [l1, l2, l3, l4]


def conv_bn_relu(cin, cout):
    """acm.rs: conv3x3 (no bias) + BatchNorm (eps 1e-5, folded at export) + ReLU."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout, eps=1e-5), nn.ReLU())


class PositionAttention(nn.Module):
    """acm.rs `position_attention`: softmax over positions of B^T C, out = alpha (D attn^T) + x."""

    def __init__(self, c, gate):
        super().__init__()
        self.conv_b = nn.Conv2d(c, c // 8, 1)
        self.conv_c = nn.Conv2d(c, c // 8, 1)
        self.conv_d = nn.Conv2d(c, c, 1)
        self.alpha = nn.Parameter(torch.full((1,), gate))

    def forward(self, x):
        n, c, h, w = x.shape
        fb = self.conv_b(x).flatten(2).transpose(1, 2)
        attn = torch.softmax(fb @ self.conv_c(x).flatten(2), dim=-1)
        fe = self.conv_d(x).flatten(2) @ attn.transpose(1, 2)
        return self.alpha * fe.reshape(n, c, h, w) + x


class ChannelAttention(nn.Module):
    """acm.rs `channel_attention`: softmax(max(A A^T) - A A^T) over channels, out = beta (attn A) + x."""

    def __init__(self, gate):
        super().__init__()
        self.beta = nn.Parameter(torch.full((1,), gate))

    def forward(self, x):
        n, c, h, w = x.shape
        fa = x.flatten(2)
        energy = fa @ fa.transpose(1, 2)
        attn = torch.softmax(energy.amax(dim=-1, keepdim=True) - energy, dim=-1)
        return self.beta * (attn @ fa).reshape(n, c, h, w) + x


class DualAttention(nn.Module):
    """acm.rs `dual_attention` (`DA.layerN`): position and channel branches at C/4, summed, 1x1 to C."""

    def __init__(self, c, gate):
        super().__init__()
        inter = c // 4
        self.conv_p1 = conv_bn_relu(c, inter)
        self.pam = PositionAttention(inter, gate)
        self.conv_p2 = conv_bn_relu(inter, inter)
        self.conv_c1 = conv_bn_relu(c, inter)
        self.cam = ChannelAttention(gate)
        self.conv_c2 = conv_bn_relu(inter, inter)
        self.out = nn.Conv2d(inter, c, 1)

    def forward(self, x):
        p = self.conv_p2(self.pam(self.conv_p1(x)))
        ch = self.conv_c2(self.cam(self.conv_c1(x)))
        return self.out(p + ch)


class ResidualConvUnit(nn.Module):
    """fusion.rs `residual_conv_unit`: x + conv(relu(conv(relu(x))))."""

    def __init__(self, c):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x):
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class GatedChannelTransform(nn.Module):
    """fusion.rs `gct` (l2 mode, eps 1e-5)."""

    def __init__(self, c):
        super().__init__()
        self.alpha = nn.Parameter(torch.ones(1, c, 1, 1))
        self.gamma = nn.Parameter(torch.zeros(1, c, 1, 1))
        self.beta = nn.Parameter(torch.zeros(1, c, 1, 1))

    def forward(self, x):
        emb = torch.sqrt((x * x).sum(dim=(2, 3), keepdim=True) + 1e-5) * self.alpha
        norm = self.gamma / torch.sqrt((emb * emb).mean(dim=1, keepdim=True) + 1e-5)
        return x * (1 + torch.tanh(emb * norm + self.beta))


class FusionBlock(nn.Module):
    """fusion.rs `fusion_block`: previous + RCU(skip) (the deepest has no RCU), GCT, bilinear x2
    (align_corners=True), 1x1 conv."""

    def __init__(self, c, out, deepest):
        super().__init__()
        self.resConfUnit1 = None if deepest else ResidualConvUnit(c)
        self.gct = GatedChannelTransform(c)
        self.out_conv = nn.Conv2d(c, out, 1)

    def forward(self, skip, previous=None):
        x = skip if previous is None else previous + self.resConfUnit1(skip)
        x = self.gct(x)
        x = F.interpolate(x, size=(2 * x.shape[2], 2 * x.shape[3]), mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Head(nn.Sequential):
    """head.rs `head` (`scratch.output_conv`): conv3x3 C -> C/2, bilinear x2 (align_corners=False),
    conv3x3 -> mid, ReLU, conv1x1 -> 1, ReLU: non-negative inverse depth."""

    def __init__(self, c, mid):
        super().__init__(
            nn.Conv2d(c, c // 2, 3, padding=1),
            nn.Identity(),
            nn.Conv2d(c // 2, mid, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(mid, 1, 1),
            nn.ReLU(),
        )

    def forward(self, x):
        y = self[0](x)
        y = F.interpolate(y, size=(2 * y.shape[2], 2 * y.shape[3]), mode="bilinear", align_corners=False)
        return self[5](self[4](self[3](self[2](y))))


class Scratch(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        for k, c in enumerate(cfg["level_widths"], start=1):
            self.add_module(f"layer{k}_rn", nn.Conv2d(c, c, 3, padding=1, bias=False))
        self.output_conv = Head(fusion_out(cfg, 0), cfg["head_width"])


class Named(nn.Module):
    """A container whose children are `layer1` .. `layer4` (DA, conv_layer, refinenet)."""

    def __init__(self, layers):
        super().__init__()
        for k, layer in enumerate(layers, start=1):
            self.add_module(f"layer{k}", layer)

    def __getitem__(self, k):
        return getattr(self, f"layer{k}")


def fusion_out(cfg, level):
    """config.rs `fusion_out`: halved when wider than level 1's fusion width."""
    c = cfg["fusion_widths"][level]
    return c // 2 if c > cfg["fusion_widths"][0] else c


class MonoFormer(nn.Module):
    """monoformer.rs `build`: encoder levels, per level ReLU(layerN_rn(x) + x + DA(x)) and a 1x1
    `conv_layer`, fusion from deep to shallow, head. Returns inverse depth [N, 1, H, W]."""

    def __init__(self, cfg, gate=0.0):
        super().__init__()
        self.cfg = cfg
        lw, fw = cfg["level_widths"], cfg["fusion_widths"]
        self.pretrained = Encoder(cfg)
        self.scratch = Scratch(cfg)
        self.DA = Named([DualAttention(c, gate) for c in lw])
        self.conv_layer = Named([nn.Conv2d(lw[i], fw[i], 1) for i in range(4)])
        self.refinenet = Named([FusionBlock(fw[i], fusion_out(cfg, i), deepest=i == 3) for i in range(4)])

    def forward(self, image):
        levels = self.pretrained(image)
        fused = []
        for k, x in enumerate(levels, start=1):
            rn = getattr(self.scratch, f"layer{k}_rn")(x)
            fused.append(self.conv_layer[k](F.relu(rn + x + self.DA[k](x))))
        path = None
        for k in (4, 3, 2, 1):
            path = self.refinenet[k](fused[k - 1], path)
        return self.scratch.output_conv(path)


def checkpoint_tensors(model, dtype=torch.float32):
    """The state dict as the builder reads it: float tensors only (BatchNorm's step counter is not
    a weight), contiguous, in `dtype`."""
    return {k: v.detach().to(dtype).contiguous() for k, v in model.state_dict().items() if v.is_floating_point()}


def parameter_count(model):
    return sum(p.numel() for p in model.parameters())


def init_like_builder(model):
    """Starting point for training: PyTorch's defaults, except the head's last bias (0.1, an inverse
    depth of 10 m) so the final ReLU starts alive, and small gates so the attentions train."""
    head_out = model.scratch.output_conv[4]
    nn.init.constant_(head_out.bias, 0.1)
    for k in range(1, 5):
        da = model.DA[k]
        nn.init.constant_(da.pam.alpha, 0.1)
        nn.init.constant_(da.cam.beta, 0.1)
    return model


if __name__ == "__main__":
    import json
    import subprocess
    import sys

    cfg = json.loads(subprocess.check_output(sys.argv[1:] or ["edge-depth", "models", "config", "--config", "tiny"]))
    net = MonoFormer(cfg).eval()
    with torch.no_grad():
        out = net(torch.zeros(1, 3, cfg["height"], cfg["width"]))
    print(f"{cfg['name']}: {parameter_count(net) / 1e6:.3f}M parameters, output {tuple(out.shape)}, {math.prod(out.shape)} values")
