//! Attention Connection Module: DANet's dual attention head (Fu et al., CVPR 2019) applied to each
//! level (MonoFormer Sec. 3.2, `DA.layerN`). Position attention relates every pixel to every other
//! (an HW x HW softmax), channel attention every channel to every other (C x C).

use crate::graph::{Attr, Value};
use crate::layers::{Builder, Pads};

/// Position attention: softmax(B^T C) over positions, out = alpha * (D attn^T) + x.
fn position_attention(b: &mut Builder, prefix: &str, x: &Value, alpha_init: f32) -> Value {
    let [n, c, h, w] = x.shape[..] else { unreachable!() };
    let hw = h * w;
    let qk = c / 8;
    let fb = b.conv(&format!("{prefix}.conv_b"), x, qk, 1, 1, Pads::sym(0), true);
    let fb = b.reshape(&format!("{prefix}.conv_b.view"), &fb, &[n, qk, hw]);
    let fb = b.transpose(&format!("{prefix}.conv_b.permute"), &fb, &[0, 2, 1]);
    let fc = b.conv(&format!("{prefix}.conv_c"), x, qk, 1, 1, Pads::sym(0), true);
    let fc = b.reshape(&format!("{prefix}.conv_c.view"), &fc, &[n, qk, hw]);
    let energy = b.matmul(&format!("{prefix}.energy"), &fb, &fc);
    let attn = b.softmax(&format!("{prefix}.softmax"), &energy);
    let fd = b.conv(&format!("{prefix}.conv_d"), x, c, 1, 1, Pads::sym(0), true);
    let fd = b.reshape(&format!("{prefix}.conv_d.view"), &fd, &[n, c, hw]);
    // The public code computes D attn^T; we compute (attn D^T)^T, the same product, so the
    // HW x HW attention is never transposed (tract otherwise moves that transpose in front of
    // the softmax and runs it over a strided axis: 26 s of a 31 s hybrid run, measured).
    let fd_t = b.transpose(&format!("{prefix}.conv_d.permute"), &fd, &[0, 2, 1]);
    let fe_t = b.matmul(&format!("{prefix}.context"), &attn, &fd_t);
    let fe = b.transpose(&format!("{prefix}.context.permute"), &fe_t, &[0, 2, 1]);
    let fe = b.reshape(&format!("{prefix}.context.view"), &fe, &[n, c, h, w]);
    let alpha = b.scalar_param(&format!("{prefix}.alpha"), alpha_init);
    let scaled = b.mul(&format!("{prefix}.scaled"), &fe, &alpha);
    b.add(&format!("{prefix}.residual"), &scaled, x)
}

/// Channel attention: softmax(max(A A^T) - A A^T) over channels, out = beta * (attn A) + x.
fn channel_attention(b: &mut Builder, prefix: &str, x: &Value, beta_init: f32) -> Value {
    let [n, c, h, w] = x.shape[..] else { unreachable!() };
    let fa = b.reshape(&format!("{prefix}.view"), x, &[n, c, h * w]);
    let fa_t = b.transpose(&format!("{prefix}.permute"), &fa, &[0, 2, 1]);
    let energy = b.matmul(&format!("{prefix}.energy"), &fa, &fa_t);
    let max = b.g.node(
        "ReduceMax",
        &format!("{prefix}.energy_max"),
        &[&energy.name],
        vec![("axes", Attr::Ints(vec![-1])), ("keepdims", Attr::Int(1))],
        vec![n, c, 1],
    );
    let shifted = b.g.node(
        "Sub",
        &format!("{prefix}.energy_new"),
        &[&max.name, &energy.name],
        vec![],
        vec![n, c, c],
    );
    let attn = b.softmax(&format!("{prefix}.softmax"), &shifted);
    let fe = b.matmul(&format!("{prefix}.context"), &attn, &fa);
    let fe = b.reshape(&format!("{prefix}.context.view"), &fe, &[n, c, h, w]);
    let beta = b.scalar_param(&format!("{prefix}.beta"), beta_init);
    let scaled = b.mul(&format!("{prefix}.scaled"), &fe, &beta);
    b.add(&format!("{prefix}.residual"), &scaled, x)
}

/// `_DAHead`: two conv3x3+BN+ReLU branches at C/4 (position, channel), each attention, another
/// conv3x3+BN+ReLU, summed, then a 1x1 conv back to C.
///
/// `gate_init` is the seeded value of PAM's alpha and CAM's beta (PyTorch starts them at 0, which
/// would make both attentions identities in an untrained graph).
pub fn dual_attention(b: &mut Builder, prefix: &str, x: &Value, gate_init: f32) -> Value {
    let c = x.shape[1];
    let inter = c / 4;
    let branch = |b: &mut Builder, tag: &str, x: &Value| {
        let y = b.conv_bn(
            &format!("{prefix}.conv_{tag}1.0"),
            &format!("{prefix}.conv_{tag}1.1"),
            x,
            inter,
            3,
            Pads::sym(1),
        );
        b.relu(&format!("{prefix}.conv_{tag}1.2"), &y)
    };
    let p = branch(b, "p", x);
    let p = position_attention(b, &format!("{prefix}.pam"), &p, gate_init);
    let p = b.conv_bn(
        &format!("{prefix}.conv_p2.0"),
        &format!("{prefix}.conv_p2.1"),
        &p,
        inter,
        3,
        Pads::sym(1),
    );
    let p = b.relu(&format!("{prefix}.conv_p2.2"), &p);
    let ch = branch(b, "c", x);
    let ch = channel_attention(b, &format!("{prefix}.cam"), &ch, gate_init);
    let ch = b.conv_bn(
        &format!("{prefix}.conv_c2.0"),
        &format!("{prefix}.conv_c2.1"),
        &ch,
        inter,
        3,
        Pads::sym(1),
    );
    let ch = b.relu(&format!("{prefix}.conv_c2.2"), &ch);
    let fused = b.add(&format!("{prefix}.fusion"), &p, &ch);
    b.conv(&format!("{prefix}.out"), &fused, c, 1, 1, Pads::sym(0), true)
}
