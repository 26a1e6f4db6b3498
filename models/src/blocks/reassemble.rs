//! DPT's reassemble stage for the hooked ViT tokens: the "project" readout, tokens back to an
//! image-like map, then per-level resampling convolutions (`act_postprocessN` in the checkpoint).

use crate::graph::Value;
use crate::layers::{Builder, Pads};
use crate::weights::Init;

/// Readout "project": Linear(2C -> C) over concat(token_i, readout), then GELU.
///
/// The public code concatenates every token with a copy of the readout token. We emit the same
/// product split in two, `tokens W1 + readout W2 + b`, with W1/W2 the two column halves of the
/// checkpoint's weight: equal up to float rounding, and it avoids the expand+concat that tract's
/// EinSum declutter rejects.
pub fn project_readout(b: &mut Builder, prefix: &str, x: &Value) -> Value {
    let [n, t, c] = x.shape[..] else { unreachable!() };
    let key = format!("{prefix}.project.0");
    let w = b.w.take(&format!("{key}.weight"), &[c, 2 * c], Init::fan_in(2 * c));
    let bias = b.w.take(&format!("{key}.bias"), &[c], Init::fan_in(2 * c));
    // Transposed halves, [in, out] each.
    let mut w_tokens = vec![0.0; c * c];
    let mut w_readout = vec![0.0; c * c];
    for o in 0..c {
        for i in 0..c {
            w_tokens[i * c + o] = w[o * 2 * c + i];
            w_readout[i * c + o] = w[o * 2 * c + c + i];
        }
    }
    let slice = |b: &mut Builder, tag: &str, start: i64, end: i64, len: usize| {
        let s = b.g.ints(&format!("{prefix}.{tag}.starts"), &[start]);
        let e = b.g.ints(&format!("{prefix}.{tag}.ends"), &[end]);
        let a = b.g.ints(&format!("{prefix}.{tag}.axes"), &[1]);
        b.g.node(
            "Slice",
            &format!("{prefix}.{tag}"),
            &[&x.name, &s.name, &e.name, &a.name],
            vec![],
            vec![n, len, c],
        )
    };
    let tokens = slice(b, "tokens", 1, t as i64, t - 1);
    let readout = slice(b, "readout", 0, 1, 1);
    let wt = b.g.weight(&format!("{key}.weight_tokens"), &[c, c], w_tokens);
    let wr = b.g.weight(&format!("{key}.weight_readout"), &[c, c], w_readout);
    let bv = b.g.weight(&format!("{key}.bias"), &[c], bias);
    b.g.add_macs(n * (t - 1) * c * c + n * c * c);
    let pt = b.g.node(
        "MatMul",
        &format!("{key}.tokens"),
        &[&tokens.name, &wt.name],
        vec![],
        vec![n, t - 1, c],
    );
    let pr = b.g.node(
        "MatMul",
        &format!("{key}.readout"),
        &[&readout.name, &wr.name],
        vec![],
        vec![n, 1, c],
    );
    let pr = b.add(&format!("{key}.readout_bias"), &pr, &bv);
    let sum = b.add(&key.to_string(), &pt, &pr);
    b.gelu(&format!("{prefix}.project.1"), &sum)
}

/// Tokens [1, h*w, C] -> map [1, C, h, w] (DPT's Transpose(1, 2) + Unflatten).
pub fn tokens_to_map(b: &mut Builder, prefix: &str, x: &Value, h: usize, w: usize) -> Value {
    let [n, hw, c] = x.shape[..] else { unreachable!() };
    assert_eq!(hw, h * w);
    let t = b.transpose(&format!("{prefix}.1"), x, &[0, 2, 1]);
    b.reshape(&format!("{prefix}.2"), &t, &[n, c, h, w])
}

/// How a hooked level is resampled after the readout (the `act_postprocessN` tails).
#[derive(Debug, Clone, Copy)]
pub enum Resample {
    /// 1x1 conv only (1/16).
    Keep,
    /// 1x1 conv, then ConvTranspose with kernel = stride = factor (ViT levels 1, 2).
    Up(usize),
    /// 1x1 conv, then 3x3 stride-2 conv (1/32).
    Down,
}

/// readout -> map -> 1x1 conv to `out` channels -> resample.
pub fn reassemble(
    b: &mut Builder,
    prefix: &str,
    x: &Value,
    h: usize,
    w: usize,
    out: usize,
    resample: Resample,
) -> Value {
    let y = project_readout(b, &format!("{prefix}.0"), x);
    let y = tokens_to_map(b, prefix, &y, h, w);
    let y = b.conv(&format!("{prefix}.3"), &y, out, 1, 1, Pads::sym(0), true);
    match resample {
        Resample::Keep => y,
        Resample::Up(f) => b.conv_transpose(&format!("{prefix}.4"), &y, out, f),
        Resample::Down => b.conv(&format!("{prefix}.4"), &y, out, 3, 2, Pads::sym(1), true),
    }
}
