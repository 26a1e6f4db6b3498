//! Feature Fusion Decoder (MonoFormer Sec. 3.3, `refinenet.layerN`): per level, from deep to
//! shallow, x = previous + RCU(skip); GCT; bilinear x2 (align_corners=True); 1x1 conv. The
//! checkpoint's second RCU is never used in forward and is not emitted.

use crate::graph::{Attr, Value};
use crate::layers::{Builder, Pads};
use crate::weights::Init;

/// Residual conv unit: x + conv(relu(conv(relu(x)))), 3x3 convs with bias.
pub fn residual_conv_unit(b: &mut Builder, prefix: &str, x: &Value) -> Value {
    let c = x.shape[1];
    let y = b.relu(&format!("{prefix}.activation_in"), x);
    let y = b.conv(&format!("{prefix}.conv1"), &y, c, 3, 1, Pads::sym(1), true);
    let y = b.relu(&format!("{prefix}.activation_mid"), &y);
    let y = b.conv(&format!("{prefix}.conv2"), &y, c, 3, 1, Pads::sym(1), true);
    b.add(&format!("{prefix}.skip_add"), &y, x)
}

/// Gated channel transformation (Yang et al., CVPR 2020), l2 mode, eps 1e-5:
/// emb = sqrt(sum_HW x^2 + eps) * alpha; norm = gamma / sqrt(mean_C emb^2 + eps);
/// out = x * (1 + tanh(emb * norm + beta)).
///
/// Seeded weights draw gamma from N(0, gamma_std) instead of PyTorch's zeros, which would make an
/// untrained GCT the identity.
pub fn gct(b: &mut Builder, prefix: &str, x: &Value, gamma_std: f32) -> Value {
    let [n, c, _, _] = x.shape[..] else { unreachable!() };
    let pshape = [1, c, 1, 1];
    let alpha = b.w.take(&format!("{prefix}.alpha"), &pshape, Init::Const(1.0));
    let gamma = b.w.take(&format!("{prefix}.gamma"), &pshape, Init::Normal(gamma_std));
    let beta = b.w.take(&format!("{prefix}.beta"), &pshape, Init::Const(0.0));
    let alpha = b.g.weight(&format!("{prefix}.alpha"), &pshape, alpha);
    let gamma = b.g.weight(&format!("{prefix}.gamma"), &pshape, gamma);
    let beta = b.g.weight(&format!("{prefix}.beta"), &pshape, beta);
    let eps = b.g.scalar(&format!("{prefix}.epsilon"), 1e-5);
    let one = b.g.scalar(&format!("{prefix}.one"), 1.0);

    let sq = b.mul(&format!("{prefix}.square"), x, x);
    let axes = b.g.ints(&format!("{prefix}.spatial_axes"), &[2, 3]);
    let sum = b.g.node(
        "ReduceSum",
        &format!("{prefix}.sum_hw"),
        &[&sq.name, &axes.name],
        vec![("keepdims", Attr::Int(1))],
        vec![n, c, 1, 1],
    );
    let sum = b.add(&format!("{prefix}.sum_eps"), &sum, &eps);
    let l2 = b.unary("Sqrt", &format!("{prefix}.l2"), &sum);
    let emb = b.mul(&format!("{prefix}.embedding"), &l2, &alpha);
    let emb2 = b.mul(&format!("{prefix}.embedding_sq"), &emb, &emb);
    let mean = b.g.node(
        "ReduceMean",
        &format!("{prefix}.mean_c"),
        &[&emb2.name],
        vec![("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))],
        vec![n, 1, 1, 1],
    );
    let mean = b.add(&format!("{prefix}.mean_eps"), &mean, &eps);
    let denom = b.unary("Sqrt", &format!("{prefix}.rms"), &mean);
    let norm = b.g.node(
        "Div",
        &format!("{prefix}.norm"),
        &[&gamma.name, &denom.name],
        vec![],
        vec![n, c, 1, 1],
    );
    let z = b.mul(&format!("{prefix}.scaled"), &emb, &norm);
    let z = b.add(&format!("{prefix}.shifted"), &z, &beta);
    let t = b.unary("Tanh", &format!("{prefix}.tanh"), &z);
    let gate = b.add(&format!("{prefix}.gate"), &t, &one);
    b.mul(prefix, x, &gate)
}

/// One fusion block. `skip` is the level's map; `previous` the deeper block's output, if any.
pub fn fusion_block(
    b: &mut Builder,
    prefix: &str,
    previous: Option<&Value>,
    skip: &Value,
    out: usize,
    gamma_std: f32,
) -> Value {
    let x = match previous {
        // The deepest block has one input and applies no RCU to it.
        None => skip.clone(),
        Some(prev) => {
            let res = residual_conv_unit(b, &format!("{prefix}.resConfUnit1"), skip);
            b.add(&format!("{prefix}.skip_add"), prev, &res)
        }
    };
    let x = gct(b, &format!("{prefix}.gct"), &x, gamma_std);
    let [_, _, h, w] = x.shape[..] else { unreachable!() };
    let x = b.resize_bilinear(&format!("{prefix}.upsample"), &x, 2 * h, 2 * w, true);
    b.conv(&format!("{prefix}.out_conv"), &x, out, 1, 1, Pads::sym(0), true)
}
