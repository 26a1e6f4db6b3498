//! `DequantizeLinear` of a constant that no integer product reads as its weight becomes the
//! float constant it stands for. ONNX Runtime's `quantize_static` stores a convolution's bias
//! as int32 codes (scale = input scale x weight scale) and a norm's scale and shift, a gate, a
//! Mul's or Add's constant operand as int8 codes; the product rules and the fusions read float
//! constants there. `(q - zero_point) * scale` per tensor or along `axis` is what the node
//! computes, so the result is the same. An int8 weight (input 1 of Conv, ConvTranspose, MatMul,
//! Gemm) stays quantized for the int8 rules, and so does an int16 weight of a Conv (ONNX
//! Runtime's `QInt16`, contrib domain: two int8 planes on the int8 kernels) until the int8 stage
//! has run; other 16-bit codes, and such a weight no integer rule took, become float constants:
//! no tract op reads them.

use tract_onnx::pb::{GraphProto, TensorProto};

use crate::graph::index::GraphIndex;
use crate::graph::proto::{
    attr_i, byte_values, f32_tensor, float_values, int16_values, int32_values, is_op, is_qdq_op,
};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};

pub(crate) struct ConstantDequantize {
    /// Only constants with 16-bit codes (tract's float path: the rest is tract's).
    pub only_wide: bool,
    /// Leaves a Conv's int16 weight for the int8 conv rule (the stage before the products).
    pub leave_wide_conv_weights: bool,
}

pub(crate) const COUNT: &str = "constant dequantized";

/// Largest constant dequantized here (a bias or a norm's parameters are small; a weight-sized
/// constant that no product reads is left for tract to fold).
const MAX_ELEMENTS: usize = 1 << 22;

fn codes(t: &TensorProto) -> Option<Vec<i32>> {
    byte_values(t).map(|(v, _)| v).or_else(|| int32_values(t)).or_else(|| int16_values(t))
}

/// True for int16 codes.
fn is_wide(t: &TensorProto) -> bool {
    int16_values(t).is_some()
}

/// The dequantized values of `DQ(codes, scale, zero_point)` with `axis`, all constants.
pub(crate) fn dequantize(
    codes: &[i32],
    dims: &[usize],
    scales: &[f32],
    zero_points: &[i32],
    axis: usize,
) -> Option<Vec<f32>> {
    let per_axis = scales.len() > 1;
    if zero_points.len() != scales.len() && zero_points.len() != 1 {
        return None;
    }
    let (channels, inner) = if per_axis {
        (*dims.get(axis)?, dims.get(axis + 1..)?.iter().product::<usize>())
    } else {
        (1, 1)
    };
    if per_axis && channels != scales.len() {
        return None;
    }
    Some(
        codes
            .iter()
            .enumerate()
            .map(|(i, &q)| {
                let c = if per_axis { (i / inner) % channels } else { 0 };
                let z = zero_points.get(c).or(zero_points.first()).copied().unwrap_or(0);
                (q - z) as f32 * scales[c]
            })
            .collect(),
    )
}

/// `QuantizeLinear(c, scale, zero point)` of a float constant, per tensor: its codes
/// (`round_ties_even(c / scale) + zero point`, saturated to the zero point's type, uint8 when
/// there is none) and dims.
fn quantized_constant(ix: &GraphIndex, value: &str) -> Option<(Vec<i32>, Vec<i64>, bool)> {
    let q = ix.producer_of(value).map(|i| ix.node(i)).filter(|n| is_qdq_op(n, "QuantizeLinear"))?;
    let c = ix.init.get(q.input.first()?.as_str())?;
    let values = float_values(c)?;
    let scale = ix.scalar(q.input.get(1)?)?;
    let (zero, (lo, hi), wide) = match q.input.get(2).filter(|z| !z.is_empty()) {
        Some(z) => {
            let t = ix.init.get(z.as_str())?;
            match (byte_values(t), int16_values(t)) {
                (Some((v, unsigned)), _) => {
                    let range = if unsigned { (0, 255) } else { (-128, 127) };
                    (*v.first().filter(|_| v.len() == 1)?, range, false)
                }
                (None, Some(v)) => (*v.first().filter(|_| v.len() == 1)?, (-32768, 32767), true),
                _ => return None,
            }
        }
        None => (0, (0, 255), false),
    };
    if !(scale.is_finite() && scale > 0.0) || values.len() > MAX_ELEMENTS {
        return None;
    }
    let codes = values
        .iter()
        .map(|&x| ((x / scale).round_ties_even() as i64 + zero as i64).clamp(lo, hi) as i32)
        .collect();
    Some((codes, c.dims.clone(), wide))
}

impl Rule for ConstantDequantize {
    fn name(&self) -> &'static str {
        "constant_dequantize"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_qdq_op(n, "DequantizeLinear") || n.output.len() != 1 || n.input.len() < 2 {
            return Outcome::No;
        }
        let out = &n.output[0];
        if ix.outputs.contains(&out.as_str()) {
            return Outcome::No;
        }
        let weight_of = |ops: &[&str]| {
            ix.readers.get(out.as_str()).is_some_and(|rs| {
                rs.iter().any(|&r| {
                    let reader = ix.node(r);
                    ops.iter().any(|op| is_op(reader, op)) && reader.input.get(1) == Some(out)
                })
            })
        };
        let weight_of_a_product = weight_of(&["Conv", "ConvTranspose", "MatMul", "Gemm"]);
        let (values, dims_of, wide) = match ix.init.get(n.input[0].as_str()) {
            Some(t) => match codes(t) {
                Some(v) => (v, t.dims.clone(), is_wide(t)),
                None => return Outcome::No,
            },
            // a constant that a peer tool quantized as if it were an activation
            None => match quantized_constant(ix, &n.input[0]) {
                Some(found) => found,
                None => return Outcome::No,
            },
        };
        if !wide && (weight_of_a_product || self.only_wide) {
            return Outcome::No;
        }
        if wide && self.leave_wide_conv_weights && weight_of(&["Conv"]) {
            return Outcome::No;
        }
        let Some(scales) = ix.floats(&n.input[1]) else { return Outcome::No };
        let zero_points = match n.input.get(2).filter(|z| !z.is_empty()) {
            Some(z) => match ix.init.get(z.as_str()).and_then(|t| codes(t)) {
                Some(z) => z,
                None => return Outcome::No,
            },
            None => vec![0],
        };
        let Ok(dims) = dims_of.iter().map(|&d| usize::try_from(d)).collect::<Result<Vec<_>, _>>()
        else {
            return Outcome::No;
        };
        if values.len() > MAX_ELEMENTS || dims.iter().product::<usize>() != values.len() {
            return Outcome::No;
        }
        let rank = dims.len() as i64;
        let axis = attr_i(n, "axis").unwrap_or(1);
        let axis = if axis < 0 { axis + rank } else { axis };
        let Some(floats) = usize::try_from(axis)
            .ok()
            .and_then(|axis| dequantize(&values, &dims, &scales, &zero_points, axis))
        else {
            return Outcome::No;
        };
        let mut constant = f32_tensor(dims_of, &floats);
        constant.name = out.clone();
        Outcome::Rewrite(Rewrite {
            taken: vec![at],
            placed: vec![],
            counts: vec![COUNT],
            initializers: vec![constant],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_dequantize_per_tensor_and_along_an_axis() {
        // int32 bias codes, one scale
        assert_eq!(dequantize(&[-2, 0, 6], &[3], &[0.5], &[0], 0), Some(vec![-1.0, 0.0, 3.0]));
        // [2, 2] along axis 0 with zero points
        assert_eq!(
            dequantize(&[1, 2, 3, 4], &[2, 2], &[1.0, 10.0], &[1, 3], 0),
            Some(vec![0.0, 1.0, 0.0, 10.0])
        );
        // along axis 1 of [1, 2, 2]
        assert_eq!(
            dequantize(&[1, 1, 1, 1], &[1, 2, 2], &[2.0, 3.0], &[0], 1),
            Some(vec![2.0, 2.0, 3.0, 3.0])
        );
        // scale count does not match the axis
        assert_eq!(dequantize(&[1, 1], &[2], &[1.0, 2.0, 3.0], &[0], 0), None);
    }
}
