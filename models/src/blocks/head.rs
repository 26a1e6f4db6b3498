//! Depth head (`scratch.output_conv`): conv3x3 C -> C/2, bilinear x2 (align_corners=False),
//! conv3x3 -> 32, ReLU, conv1x1 -> 1, ReLU. The output is non-negative inverse depth at full
//! input resolution.

use crate::graph::Value;
use crate::layers::{Builder, Pads};
use crate::weights::Init;

pub fn head(b: &mut Builder, prefix: &str, x: &Value, mid: usize) -> Value {
    let c = x.shape[1];
    let y = b.conv(&format!("{prefix}.0"), x, c / 2, 3, 1, Pads::sym(1), true);
    let [_, _, h, w] = y.shape[..] else { unreachable!() };
    let y = b.resize_bilinear(&format!("{prefix}.1"), &y, 2 * h, 2 * w, false);
    let y = b.conv(&format!("{prefix}.2"), &y, mid, 3, 1, Pads::sym(1), true);
    let y = b.relu(&format!("{prefix}.3"), &y);
    // Seeded bias 1.0 (documented in weights.rs) keeps an untrained network's output positive.
    let mut cw = b.conv_weights(&format!("{prefix}.4"), mid, 1, 1, false);
    cw.bias = Some(b.w.take(&format!("{prefix}.4.bias"), &[1], Init::Const(1.0)));
    let y = b.conv_node(&format!("{prefix}.4"), &y, cw, 1, 1, 1, Pads::sym(0));
    b.relu(&format!("{prefix}.5"), &y)
}
