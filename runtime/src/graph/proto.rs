//! ONNX protobuf helpers every graph pass shares: attributes read by name, constant tensors
//! decoded, attributes and tensors built. One copy for the whole runtime.

use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, NodeProto, TensorProto,
};

/// A node of the standard ONNX domain.
pub(crate) fn is_standard(n: &NodeProto) -> bool {
    n.domain.is_empty() || n.domain == "ai.onnx"
}

/// A standard node of type `op`.
pub(crate) fn is_op(n: &NodeProto, op: &str) -> bool {
    n.op_type == op && is_standard(n)
}

/// ONNX Runtime's contrib domain, where its quantizer writes 16-bit `QuantizeLinear` and
/// `DequantizeLinear` into graphs older than opset 21 (whose standard ops take 8 bits only).
pub(crate) const CONTRIB_DOMAIN: &str = "com.microsoft";

/// A `QuantizeLinear` or `DequantizeLinear` (`op`) of the standard domain or the contrib one.
pub(crate) fn is_qdq_op(n: &NodeProto, op: &str) -> bool {
    n.op_type == op && (is_standard(n) || n.domain == CONTRIB_DOMAIN)
}

pub(crate) fn attr<'n>(n: &'n NodeProto, name: &str) -> Option<&'n AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

pub(crate) fn attr_i(n: &NodeProto, name: &str) -> Option<i64> {
    attr(n, name).map(|a| a.i)
}

pub(crate) fn attr_f(n: &NodeProto, name: &str) -> Option<f32> {
    attr(n, name).map(|a| a.f)
}

pub(crate) fn attr_ints(n: &NodeProto, name: &str) -> Option<Vec<i64>> {
    attr(n, name).map(|a| a.ints.clone())
}

pub(crate) fn attr_s<'n>(n: &'n NodeProto, name: &str) -> Option<&'n [u8]> {
    attr(n, name).map(|a| a.s.as_slice())
}

/// An `auto_pad` that is absent or NOTSET (explicit pads).
pub(crate) fn explicit_pads(n: &NodeProto) -> bool {
    attr_s(n, "auto_pad").is_none_or(|s| s.is_empty() || s == b"NOTSET")
}

/// The values of a float32 tensor, or None for another type.
pub(crate) fn float_values(t: &TensorProto) -> Option<Vec<f32>> {
    if t.data_type != DataType::Float as i32 {
        return None;
    }
    if t.raw_data.is_empty() {
        Some(t.float_data.clone())
    } else {
        Some(
            t.raw_data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }
}

/// The values of an int64 tensor, or None for another type.
pub(crate) fn int64_values(t: &TensorProto) -> Option<Vec<i64>> {
    if t.data_type != DataType::Int64 as i32 {
        return None;
    }
    if t.raw_data.is_empty() {
        Some(t.int64_data.clone())
    } else {
        Some(
            t.raw_data
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
        )
    }
}

/// The values of an int32 tensor (ONNX Runtime's quantized biases), or None for another type.
pub(crate) fn int32_values(t: &TensorProto) -> Option<Vec<i32>> {
    if t.data_type != DataType::Int32 as i32 {
        return None;
    }
    if t.raw_data.is_empty() {
        Some(t.int32_data.clone())
    } else {
        Some(
            t.raw_data
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }
}

/// The values of an int16 tensor (raw little-endian, or widened into `int32_data`).
pub(crate) fn int16_values(t: &TensorProto) -> Option<Vec<i32>> {
    if t.data_type != DataType::Int16 as i32 {
        return None;
    }
    if t.raw_data.is_empty() {
        return Some(t.int32_data.clone());
    }
    if !t.raw_data.len().is_multiple_of(2) {
        return None;
    }
    Some(t.raw_data.chunks_exact(2).map(|c| i16::from_le_bytes([c[0], c[1]]) as i32).collect())
}

/// The integer values of an int8 or uint8 tensor, with whether it is unsigned.
pub(crate) fn byte_values(t: &TensorProto) -> Option<(Vec<i32>, bool)> {
    let unsigned = match t.data_type {
        x if x == DataType::Int8 as i32 => false,
        x if x == DataType::Uint8 as i32 => true,
        _ => return None,
    };
    let v = if t.raw_data.is_empty() {
        t.int32_data.clone()
    } else {
        t.raw_data.iter().map(|&b| if unsigned { b as i32 } else { b as i8 as i32 }).collect()
    };
    Some((v, unsigned))
}

pub(crate) fn int_attr(name: &str, i: i64) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: AttributeType::Int as i32, i, ..Default::default() }
}

pub(crate) fn float_attr(name: &str, f: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Float as i32,
        f,
        ..Default::default()
    }
}

pub(crate) fn ints_attr(name: &str, ints: Vec<i64>) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints,
        ..Default::default()
    }
}

pub(crate) fn floats_attr(name: &str, floats: Vec<f32>) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Floats as i32,
        floats,
        ..Default::default()
    }
}

pub(crate) fn string_attr(name: &str, s: &[u8]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::String as i32,
        s: s.to_vec(),
        ..Default::default()
    }
}

pub(crate) fn tensor_attr(name: &str, t: TensorProto) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Tensor as i32,
        t: Some(t),
        ..Default::default()
    }
}

pub(crate) fn f32_tensor(dims: Vec<i64>, v: &[f32]) -> TensorProto {
    TensorProto {
        dims,
        data_type: DataType::Float as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

pub(crate) fn i8_tensor(dims: Vec<i64>, v: &[i8]) -> TensorProto {
    TensorProto {
        dims,
        data_type: DataType::Int8 as i32,
        raw_data: v.iter().map(|&x| x as u8).collect(),
        ..Default::default()
    }
}

pub(crate) fn i16_tensor(dims: Vec<i64>, v: &[i16]) -> TensorProto {
    TensorProto {
        dims,
        data_type: DataType::Int16 as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// The f32 values of a tensor attribute.
pub(crate) fn tensor_attr_f32(n: &NodeProto, name: &str) -> Option<Vec<f32>> {
    attr(n, name).and_then(|a| a.t.as_ref()).and_then(float_values)
}
