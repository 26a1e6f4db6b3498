//! The two sides of the QDQ pattern the int8 rules read: `DQ(Q(x))` on the activation and
//! `DQ(W_int8)` on the weight. Not a rule: the rules that lower products and pairs share it.

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, byte_values, int16_values, is_qdq_op};
use crate::ops::{ActivationAttrs, WeightAttrs, WeightCodes};
use tract_onnx::pb::NodeProto;

/// The node making `value` if it is a `QuantizeLinear` or `DequantizeLinear` (`op`) of the
/// standard or the contrib domain.
fn qdq_producer<'a>(ix: &GraphIndex<'a>, value: &str, op: &str) -> Option<&'a NodeProto> {
    ix.producer_of(value).map(|i| ix.node(i)).filter(|n| is_qdq_op(n, op))
}

/// The activation side, `DQ(Q(x))` ending in `value`, with one scalar scale and zero point
/// shared by both: (x, its quantization). Codes of 8 bits, or 16 (int16 zero point).
pub(crate) fn activation(
    ix: &GraphIndex,
    value: &str,
) -> Result<(String, ActivationAttrs), String> {
    let dq = qdq_producer(ix, value, "DequantizeLinear").ok_or("input is not dequantized")?;
    let q = qdq_producer(ix, &dq.input[0], "QuantizeLinear")
        .ok_or("input is dequantized from a non-QuantizeLinear")?;
    let params = |n: &NodeProto| -> Result<(f32, i32, bool, u8), String> {
        let s = n
            .input
            .get(1)
            .and_then(|s| ix.floats(s))
            .ok_or("activation scale is not a constant")?;
        if s.len() != 1 {
            return Err("activation scale is not per tensor".into());
        }
        let (z, unsigned, bits) = match n.input.get(2).filter(|s| !s.is_empty()) {
            Some(name) => {
                let t =
                    ix.init.get(name.as_str()).ok_or("activation zero point is not a constant")?;
                match (byte_values(t), int16_values(t)) {
                    (Some((z, unsigned)), _) => (z, unsigned, 8),
                    (None, Some(z)) => (z, false, 16),
                    _ => return Err("activation zero point is not int8, uint8 or int16".into()),
                }
            }
            None => (vec![0], true, 8),
        };
        if z.len() != 1 {
            return Err("activation zero point is not per tensor".into());
        }
        Ok((s[0], z[0], unsigned, bits))
    };
    let (s, z, u, bits) = params(q)?;
    if (s, z, u, bits) != params(dq)? {
        return Err("QuantizeLinear and DequantizeLinear disagree on scale or zero point".into());
    }
    if !(s.is_finite() && s > 0.0) {
        return Err(format!("activation scale {s} is not positive"));
    }
    Ok((q.input[0].clone(), ActivationAttrs { scale: s, zero_point: z, unsigned: u, bits }))
}

/// The weight side, `DQ(W)` ending in `value`, W int8 or int16 (ONNX Runtime's `QInt16`):
/// symmetric, scales per tensor or along `channel_axis` (the output channels). The bias is
/// left unset.
pub(crate) fn weight(
    ix: &GraphIndex,
    value: &str,
    channel_axis: usize,
) -> Result<WeightAttrs, String> {
    let dq = qdq_producer(ix, value, "DequantizeLinear").ok_or("weight is not dequantized")?;
    let w = ix.init.get(dq.input[0].as_str()).ok_or("weight is not a constant")?;
    let (values, unsigned) = match (byte_values(w), int16_values(w)) {
        (Some(bytes), _) => bytes,
        (None, Some(v)) => {
            if v.iter().any(|&c| i16::try_from(c).is_err()) {
                return Err("int16 weight has codes outside 16 bits".into());
            }
            (v, false)
        }
        _ => return Err("weight is not int8 or int16".into()),
    };
    if unsigned {
        return Err(
            "weight is uint8 (only symmetric int8 weights run on the integer kernels)".into()
        );
    }
    let wide = w.data_type == tract_onnx::pb::tensor_proto::DataType::Int16 as i32;
    let scales =
        dq.input.get(1).and_then(|s| ix.floats(s)).ok_or("weight scale is not a float constant")?;
    if let Some(zn) = dq.input.get(2).filter(|s| !s.is_empty()) {
        let z = ix
            .init
            .get(zn.as_str())
            .and_then(|t| byte_values(t).map(|(z, _)| z).or_else(|| int16_values(t)))
            .ok_or("weight zero point is not a constant")?;
        if z.iter().any(|&v| v != 0) {
            return Err("weight zero point is not 0".into());
        }
    }
    let rank = w.dims.len() as i64;
    if scales.len() > 1 {
        let axis = attr_i(dq, "axis").unwrap_or(1);
        let axis = if axis < 0 { axis + rank } else { axis };
        if axis != channel_axis as i64 {
            return Err(format!("weight is quantized along axis {axis}, not the output channels"));
        }
        if w.dims.get(channel_axis).copied() != Some(scales.len() as i64) {
            return Err("weight scale count does not match the output channels".into());
        }
    }
    let dims = w
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("weight dim {d}")))
        .collect::<Result<Vec<_>, _>>()?;
    if dims.iter().product::<usize>() != values.len() {
        return Err("weight size does not match its dims".into());
    }
    let codes = if wide {
        WeightCodes::Int16(values.into_iter().map(|v| v as i16).collect())
    } else {
        WeightCodes::Int8(values.into_iter().map(|v| v as i8).collect())
    };
    Ok(WeightAttrs { dims, codes, scales, bias: None })
}

/// True when node `n`'s first input is dequantized: the start of a QDQ product.
pub(crate) fn reads_dequantized(ix: &GraphIndex, n: &NodeProto) -> bool {
    n.input.first().is_some_and(|x| qdq_producer(ix, x, "DequantizeLinear").is_some())
}
