//! A `Cast` to float of a constant becomes the float constant. An fp16 file (`models build
//! --precision fp16`, or any exporter's half model with f32 activations) keeps its weights and
//! parameters as f16 initializers behind such casts; the fusions read float constants, so before
//! this rule none of them fired on an fp16 file (the tiny model's fp16 file ran 1.45x slower
//! than its fp32 one on Zen 3, BENCHMARKS.md). The values are exactly the ones tract's own cast
//! folding gives, so the graph computes what it did; only earlier.

use half::f16;
use tract_onnx::pb::tensor_proto::DataType;
use tract_onnx::pb::{GraphProto, TensorProto};

use crate::graph::index::GraphIndex;
use crate::graph::proto::{attr_i, f32_tensor, float_values, is_op};
use crate::graph::rewrite::{Claims, Outcome, Rewrite, Rule};

pub(crate) const COUNT: &str = "constant cast to float";

/// Largest constant folded: a weight of the hybrid is at most 2.4 M values; past this the cast
/// is left for tract to fold.
const MAX_ELEMENTS: usize = 1 << 25;

pub(crate) struct ConstantCast;

/// The values of a float16 tensor (`raw_data`, or one per `int32_data` entry as ONNX stores
/// them), or None for another type or a short buffer.
fn half_values(t: &TensorProto) -> Option<Vec<f32>> {
    if t.data_type != DataType::Float16 as i32 {
        return None;
    }
    let bits: Vec<u16> = if t.raw_data.is_empty() {
        t.int32_data.iter().map(|&v| u16::try_from(v).ok()).collect::<Option<_>>()?
    } else {
        if !t.raw_data.len().is_multiple_of(2) {
            return None;
        }
        t.raw_data.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect()
    };
    // The slice conversion: 8 values per instruction where the CPU converts (F16C, NEON),
    // where one `to_f32` per value took the hybrid's fp16 file 3.0 s to load.
    use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};
    let mut values = vec![0f32; bits.len()];
    bits.reinterpret_cast::<f16>().convert_to_f32_slice(&mut values);
    Some(values)
}

impl Rule for ConstantCast {
    fn name(&self) -> &'static str {
        "constant_cast"
    }

    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, _: &Claims) -> Outcome {
        let n = &g.node[at];
        if !is_op(n, "Cast") || n.input.len() != 1 || n.output.len() != 1 {
            return Outcome::No;
        }
        if attr_i(n, "to") != Some(DataType::Float as i64) || ix.outputs.contains(&&*n.output[0]) {
            return Outcome::No;
        }
        let Some(t) = ix.init.get(n.input[0].as_str()) else { return Outcome::No };
        let Ok(dims) = t.dims.iter().map(|&d| usize::try_from(d)).collect::<Result<Vec<_>, _>>()
        else {
            return Outcome::No;
        };
        let elements = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if elements.is_none_or(|e| e > MAX_ELEMENTS) {
            return Outcome::No;
        }
        let Some(values) = half_values(t).or_else(|| float_values(t)) else { return Outcome::No };
        if Some(values.len()) != elements {
            return Outcome::No;
        }
        let mut constant = f32_tensor(t.dims.clone(), &values);
        constant.name = n.output[0].clone();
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
    fn half_values_read_raw_bytes_and_int32_entries_and_refuse_short_buffers() {
        let one = f16::from_f32(1.0).to_bits();
        let third = f16::from_f32(-1.0 / 3.0).to_bits();
        let raw = TensorProto {
            data_type: DataType::Float16 as i32,
            dims: vec![2],
            raw_data: [one.to_le_bytes(), third.to_le_bytes()].concat(),
            ..Default::default()
        };
        let v = half_values(&raw).unwrap();
        assert_eq!(v[0], 1.0);
        assert_eq!(v[1], f16::from_bits(third).to_f32());
        let entries = TensorProto {
            data_type: DataType::Float16 as i32,
            dims: vec![2],
            int32_data: vec![one as i32, third as i32],
            ..Default::default()
        };
        assert_eq!(half_values(&entries), Some(v));
        let odd = TensorProto { raw_data: vec![0, 60, 1], ..raw.clone() };
        assert_eq!(half_values(&odd), None);
        let bad = TensorProto { int32_data: vec![70000], ..entries };
        assert_eq!(half_values(&bad), None);
        let float = TensorProto { data_type: DataType::Float as i32, ..raw };
        assert_eq!(half_values(&float), None);
    }
}
