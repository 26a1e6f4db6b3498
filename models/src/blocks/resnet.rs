//! ResNetV2-50 of timm's `vit_base_resnet50_384` (non-pre-activation bottlenecks, StdConv2dSame
//! with eps 1e-8, GroupNorm(32) + ReLU). Its stage 0 and 1 outputs are MonoFormer-Hybrid's levels
//! 1 and 2; stage 2 (1/16) becomes the ViT tokens.

use crate::graph::{Attr, Value};
use crate::layers::{Builder, Pads};

/// Stem: 7x7/2 StdConv (same padding), GroupNorm + ReLU, 3x3/2 max-pool with same padding.
pub fn stem(b: &mut Builder, prefix: &str, x: &Value, width: usize, groups: usize) -> Value {
    let y = b.std_conv_same(&format!("{prefix}.conv"), x, width, 7, 2);
    let y = b.group_norm(&format!("{prefix}.norm"), &y, groups, true);
    let [n, c, h, w] = y.shape[..] else { unreachable!() };
    let p = Pads::same(h, w, 3, 2);
    // ONNX MaxPool pads with -inf, like timm's MaxPool2dSame.
    b.g.node(
        "MaxPool",
        &format!("{prefix}.pool"),
        &[&y.name],
        vec![
            ("kernel_shape", Attr::Ints(vec![3, 3])),
            ("strides", Attr::Ints(vec![2, 2])),
            (
                "pads",
                Attr::Ints(vec![p.top as i64, p.left as i64, p.bottom as i64, p.right as i64]),
            ),
        ],
        vec![n, c, h.div_ceil(2), w.div_ceil(2)],
    )
}

/// One bottleneck: 1x1 -> 3x3 (stride here) -> 1x1 at a quarter of the output width, plus a
/// projected shortcut on the first block of a stage.
pub fn bottleneck(
    b: &mut Builder,
    prefix: &str,
    x: &Value,
    out: usize,
    stride: usize,
    project: bool,
    groups: usize,
) -> Value {
    let mid = out / 4;
    let shortcut = if project {
        let s = b.std_conv_same(&format!("{prefix}.downsample.conv"), x, out, 1, stride);
        b.group_norm(&format!("{prefix}.downsample.norm"), &s, groups, false)
    } else {
        x.clone()
    };
    let y = b.std_conv_same(&format!("{prefix}.conv1"), x, mid, 1, 1);
    let y = b.group_norm(&format!("{prefix}.norm1"), &y, groups, true);
    let y = b.std_conv_same(&format!("{prefix}.conv2"), &y, mid, 3, stride);
    let y = b.group_norm(&format!("{prefix}.norm2"), &y, groups, true);
    let y = b.std_conv_same(&format!("{prefix}.conv3"), &y, out, 1, 1);
    let y = b.group_norm(&format!("{prefix}.norm3"), &y, groups, false);
    let sum = b.add(&format!("{prefix}.residual"), &y, &shortcut);
    b.relu(&format!("{prefix}.act3"), &sum)
}

/// A stage of `depth` bottlenecks; the first one strides and projects.
pub fn stage(
    b: &mut Builder,
    prefix: &str,
    x: &Value,
    out: usize,
    depth: usize,
    stride: usize,
    groups: usize,
) -> Value {
    let mut y = x.clone();
    for i in 0..depth {
        let first = i == 0;
        y = bottleneck(
            b,
            &format!("{prefix}.blocks.{i}"),
            &y,
            out,
            if first { stride } else { 1 },
            first,
            groups,
        );
    }
    y
}
