//! ViT-B/16 (timm `VisionTransformer`): tokens with a prepended readout (cls) token and a learned
//! position embedding, then pre-LayerNorm blocks (eps 1e-6) of multi-head self-attention and a
//! GELU MLP. DPT resizes the 24x24 position grid to the input's (H/16, W/16); we do it once, here,
//! as a constant (tract's Resize only up-samples).

use crate::graph::{Attr, Value};
use crate::layers::Builder;
use crate::weights::Init;

/// PyTorch `F.interpolate(mode="bilinear", align_corners=False)` on one axis: source index and
/// weight of the lower neighbour for each output position.
fn bilinear_taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|o| {
            let src = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            let l = src - i0 as f32;
            (i0, i1, l)
        })
        .collect()
}

/// Resizes a [grid*grid, C] position embedding to [gh*gw, C].
pub fn resize_pos_grid(grid: &[f32], side: usize, c: usize, gh: usize, gw: usize) -> Vec<f32> {
    let ty = bilinear_taps(side, gh);
    let tx = bilinear_taps(side, gw);
    let mut out = vec![0.0; gh * gw * c];
    for (oy, &(y0, y1, ly)) in ty.iter().enumerate() {
        for (ox, &(x0, x1, lx)) in tx.iter().enumerate() {
            let at = |y: usize, x: usize, ch: usize| grid[(y * side + x) * c + ch];
            for ch in 0..c {
                let top = at(y0, x0, ch) * (1.0 - lx) + at(y0, x1, ch) * lx;
                let bot = at(y1, x0, ch) * (1.0 - lx) + at(y1, x1, ch) * lx;
                out[(oy * gw + ox) * c + ch] = top * (1.0 - ly) + bot * ly;
            }
        }
    }
    out
}

/// [1, C, h, w] feature map -> [1, 1 + h*w, C] tokens with readout token and position embedding.
pub fn tokens(b: &mut Builder, prefix: &str, fmap: &Value, pos_grid: usize) -> Value {
    let [n, c, h, w] = fmap.shape[..] else { unreachable!() };
    let flat = b.reshape(&format!("{prefix}.patch_embed.flatten"), fmap, &[n, c, h * w]);
    let seq = b.transpose(&format!("{prefix}.patch_embed.transpose"), &flat, &[0, 2, 1]);
    let cls = b.w.take(&format!("{prefix}.cls_token"), &[1, 1, c], Init::Normal(0.02));
    let cls = b.g.weight(&format!("{prefix}.cls_token"), &[1, 1, c], cls);
    let joined = b.g.node(
        "Concat",
        &format!("{prefix}.cat_cls"),
        &[&cls.name, &seq.name],
        vec![("axis", Attr::Int(1))],
        vec![n, 1 + h * w, c],
    );
    let t = pos_grid * pos_grid + 1;
    let pos = b.w.take(&format!("{prefix}.pos_embed"), &[1, t, c], Init::Normal(0.02));
    let mut resized = pos[..c].to_vec();
    resized.extend(resize_pos_grid(&pos[c..], pos_grid, c, h, w));
    let pos = b.g.weight(&format!("{prefix}.pos_embed"), &[1, 1 + h * w, c], resized);
    b.add(&format!("{prefix}.add_pos_embed"), &joined, &pos)
}

fn slice_last(b: &mut Builder, name: &str, x: &Value, start: usize, end: usize) -> Value {
    let r = x.shape.len();
    let starts = b.g.ints(&format!("{name}.starts"), &[start as i64]);
    let ends = b.g.ints(&format!("{name}.ends"), &[end as i64]);
    let axes = b.g.ints(&format!("{name}.axes"), &[(r - 1) as i64]);
    let mut shape = x.shape.clone();
    shape[r - 1] = end - start;
    b.g.node("Slice", name, &[&x.name, &starts.name, &ends.name, &axes.name], vec![], shape)
}

/// Multi-head self-attention: qkv projection, softmax(q k^T * d^-1/2) v, output projection.
fn attention(b: &mut Builder, prefix: &str, x: &Value, heads: usize) -> Value {
    let [n, t, c] = x.shape[..] else { unreachable!() };
    let d = c / heads;
    let qkv = b.linear(&format!("{prefix}.qkv"), x, 3 * c);
    let split = |b: &mut Builder, i: usize, tag: &str, perm: &[usize]| {
        let part = slice_last(b, &format!("{prefix}.{tag}"), &qkv, i * c, (i + 1) * c);
        let heads_view = b.reshape(&format!("{prefix}.{tag}.heads"), &part, &[n, t, heads, d]);
        b.transpose(&format!("{prefix}.{tag}.transpose"), &heads_view, perm)
    };
    let q = split(b, 0, "q", &[0, 2, 1, 3]);
    let k_t = split(b, 1, "k", &[0, 2, 3, 1]);
    let v = split(b, 2, "v", &[0, 2, 1, 3]);
    let energy = b.matmul(&format!("{prefix}.energy"), &q, &k_t);
    let scale = b.g.scalar(&format!("{prefix}.scale"), (d as f32).powf(-0.5));
    let energy = b.mul(&format!("{prefix}.energy_scaled"), &energy, &scale);
    let attn = b.softmax(&format!("{prefix}.softmax"), &energy);
    let out = b.matmul(&format!("{prefix}.context"), &attn, &v);
    let out = b.transpose(&format!("{prefix}.context.transpose"), &out, &[0, 2, 1, 3]);
    let out = b.reshape(&format!("{prefix}.context.merge"), &out, &[n, t, c]);
    b.linear(&format!("{prefix}.proj"), &out, c)
}

/// One transformer block: x + attn(LN(x)), then x + mlp(LN(x)).
pub fn block(b: &mut Builder, prefix: &str, x: &Value, heads: usize, mlp: usize) -> Value {
    let c = x.shape[2];
    let h = b.layer_norm(&format!("{prefix}.norm1"), x, 1e-6);
    let h = attention(b, &format!("{prefix}.attn"), &h, heads);
    let x = b.add(&format!("{prefix}.residual1"), x, &h);
    let h = b.layer_norm(&format!("{prefix}.norm2"), &x, 1e-6);
    let h = b.linear(&format!("{prefix}.mlp.fc1"), &h, mlp);
    let h = b.gelu(&format!("{prefix}.mlp.act"), &h);
    let h = b.linear(&format!("{prefix}.mlp.fc2"), &h, c);
    b.add(&format!("{prefix}.residual2"), &x, &h)
}
