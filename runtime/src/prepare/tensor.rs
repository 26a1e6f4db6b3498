//! A minimal host tensor for constant folding: row-major data of one of the few element types
//! the folder understands, plus conversion from and to ONNX `TensorProto`.

use tract_onnx::pb::TensorProto;

/// ONNX `TensorProto.DataType` codes the folder understands.
pub(crate) const DT_FLOAT: i32 = 1;
pub(crate) const DT_INT32: i32 = 6;
pub(crate) const DT_INT64: i32 = 7;

#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Data {
    F32(Vec<f32>),
    I64(Vec<i64>),
    I32(Vec<i32>),
}

impl Data {
    pub(crate) fn len(&self) -> usize {
        match self {
            Data::F32(v) => v.len(),
            Data::I64(v) => v.len(),
            Data::I32(v) => v.len(),
        }
    }

    pub(crate) fn dtype(&self) -> i32 {
        match self {
            Data::F32(_) => DT_FLOAT,
            Data::I64(_) => DT_INT64,
            Data::I32(_) => DT_INT32,
        }
    }

    pub(crate) fn type_name(&self) -> &'static str {
        match self {
            Data::F32(_) => "float32",
            Data::I64(_) => "int64",
            Data::I32(_) => "int32",
        }
    }

    /// New data made of the elements at `idx` (all indices must be in range).
    pub(crate) fn take(&self, idx: &[usize]) -> Data {
        match self {
            Data::F32(v) => Data::F32(idx.iter().map(|&i| v[i]).collect()),
            Data::I64(v) => Data::I64(idx.iter().map(|&i| v[i]).collect()),
            Data::I32(v) => Data::I32(idx.iter().map(|&i| v[i]).collect()),
        }
    }

    /// Appends all parts end to end; `None` if they do not share one element type.
    pub(crate) fn append_all(parts: &[&Data]) -> Option<Data> {
        let first = parts.first()?;
        let mut out = match first {
            Data::F32(_) => Data::F32(vec![]),
            Data::I64(_) => Data::I64(vec![]),
            Data::I32(_) => Data::I32(vec![]),
        };
        for p in parts {
            match (&mut out, p) {
                (Data::F32(o), Data::F32(v)) => o.extend_from_slice(v),
                (Data::I64(o), Data::I64(v)) => o.extend_from_slice(v),
                (Data::I32(o), Data::I32(v)) => o.extend_from_slice(v),
                _ => return None,
            }
        }
        Some(out)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Tensor {
    pub(crate) shape: Vec<usize>,
    pub(crate) data: Data,
}

/// Elements of `shape`, saturating: a hostile shape's product overflows, and a saturated count
/// then fails every size comparison instead of wrapping into a small number (found by fuzzing).
pub(crate) fn numel(shape: &[usize]) -> usize {
    shape.iter().fold(1usize, |acc, &d| acc.saturating_mul(d))
}

/// Row-major strides of `shape`.
pub(crate) fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1usize; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

impl Tensor {
    pub(crate) fn new(shape: Vec<usize>, data: Data) -> Tensor {
        Tensor { shape, data }
    }

    pub(crate) fn f32(shape: Vec<usize>, v: Vec<f32>) -> Tensor {
        Tensor { shape, data: Data::F32(v) }
    }

    pub(crate) fn i64(shape: Vec<usize>, v: Vec<i64>) -> Tensor {
        Tensor { shape, data: Data::I64(v) }
    }

    pub(crate) fn rank(&self) -> usize {
        self.shape.len()
    }

    pub(crate) fn len(&self) -> usize {
        self.data.len()
    }

    /// The values of an integer tensor (shapes, axes, indices, ...) as i64.
    pub(crate) fn as_i64s(&self) -> Option<Vec<i64>> {
        match &self.data {
            Data::I64(v) => Some(v.clone()),
            Data::I32(v) => Some(v.iter().map(|&x| x as i64).collect()),
            Data::F32(_) => None,
        }
    }

    /// The values as f64, whatever the element type.
    pub(crate) fn as_f64s(&self) -> Vec<f64> {
        match &self.data {
            Data::F32(v) => v.iter().map(|&x| x as f64).collect(),
            Data::I64(v) => v.iter().map(|&x| x as f64).collect(),
            Data::I32(v) => v.iter().map(|&x| x as f64).collect(),
        }
    }

    /// Decodes a `TensorProto` holding its data inline. `None` for anything the folder does not
    /// handle (other element types, external data, segments, inconsistent sizes): such tensors
    /// are simply not treated as constants.
    pub(crate) fn from_proto(p: &TensorProto) -> Option<Tensor> {
        if !p.external_data.is_empty() || p.data_location == Some(1) || p.segment.is_some() {
            return None;
        }
        let mut shape = Vec::with_capacity(p.dims.len());
        for &d in &p.dims {
            if d < 0 {
                return None;
            }
            shape.push(usize::try_from(d).ok()?);
        }
        // A constant's elements must be countable (its data is in memory).
        let n = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))?;
        let raw = &p.raw_data;
        let data = match p.data_type {
            DT_FLOAT => {
                if !raw.is_empty() {
                    if Some(raw.len()) != n.checked_mul(4) {
                        return None;
                    }
                    Data::F32(
                        raw.chunks_exact(4)
                            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                            .collect(),
                    )
                } else {
                    Data::F32(p.float_data.clone())
                }
            }
            DT_INT64 => {
                if !raw.is_empty() {
                    if Some(raw.len()) != n.checked_mul(8) {
                        return None;
                    }
                    Data::I64(
                        raw.chunks_exact(8)
                            .map(|c| {
                                i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])
                            })
                            .collect(),
                    )
                } else {
                    Data::I64(p.int64_data.clone())
                }
            }
            DT_INT32 => {
                if !raw.is_empty() {
                    if Some(raw.len()) != n.checked_mul(4) {
                        return None;
                    }
                    Data::I32(
                        raw.chunks_exact(4)
                            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                            .collect(),
                    )
                } else {
                    Data::I32(p.int32_data.clone())
                }
            }
            _ => return None,
        };
        if data.len() != n {
            return None;
        }
        Some(Tensor { shape, data })
    }

    /// Encodes as a `TensorProto` with little-endian `raw_data`.
    pub(crate) fn to_proto(&self, name: &str) -> TensorProto {
        let raw_data = match &self.data {
            Data::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Data::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Data::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        };
        TensorProto {
            dims: self.shape.iter().map(|&d| d as i64).collect(),
            data_type: self.data.dtype(),
            name: name.to_string(),
            raw_data,
            ..Default::default()
        }
    }
}

/// Numpy broadcast of two shapes; `None` if incompatible.
pub(crate) fn broadcast_shapes(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let r = a.len().max(b.len());
    let mut out = vec![0; r];
    for i in 0..r {
        let da = if i + a.len() >= r { a[i + a.len() - r] } else { 1 };
        let db = if i + b.len() >= r { b[i + b.len() - r] } else { 1 };
        out[i] = if da == db {
            da
        } else if da == 1 {
            db
        } else if db == 1 {
            da
        } else {
            return None;
        };
    }
    Some(out)
}

/// For every element of a tensor of shape `out` (row-major), the flat index of the element of a
/// tensor of shape `input` that broadcasts to it. `input` must broadcast to `out`.
pub(crate) fn broadcast_index(input: &[usize], out: &[usize]) -> Vec<usize> {
    let r = out.len();
    let in_strides = strides(input);
    // stride of the input along each output axis (0 where broadcast)
    let mut st = vec![0usize; r];
    for i in 0..input.len() {
        let oi = i + r - input.len();
        if input[i] != 1 || out[oi] == 1 {
            st[oi] = in_strides[i];
        }
    }
    let n = numel(out);
    let mut idx = Vec::with_capacity(n);
    let mut counter = vec![0usize; r];
    let mut cur = 0usize;
    for _ in 0..n {
        idx.push(cur);
        // increment the multi-index
        let mut ax = r;
        while ax > 0 {
            ax -= 1;
            counter[ax] += 1;
            cur += st[ax];
            if counter[ax] < out[ax] {
                break;
            }
            cur -= st[ax] * counter[ax];
            counter[ax] = 0;
        }
    }
    idx
}

#[cfg(test)]
mod overflow_tests {
    use super::*;

    /// Found by fuzzing (fuzz/regressions/onnx/): a constant of dims 2^40 x 2^40 x 0 overflowed
    /// the element count while its (empty) data was checked.
    #[test]
    fn shapes_whose_element_count_overflows_are_not_constants() {
        // 2^40 per side (2^24 on 32-bit targets): the product wraps usize.
        let huge = 1usize << (usize::BITS / 2 + 8);
        assert_eq!(numel(&[huge, huge]), usize::MAX);
        assert_eq!(numel(&[2, 3, 4]), 24);
        let p = TensorProto {
            dims: vec![1 << 40, 1 << 40, 0],
            data_type: DT_FLOAT,
            ..Default::default()
        };
        assert!(Tensor::from_proto(&p).is_none());
        let p = TensorProto {
            dims: vec![1 << 62],
            data_type: DT_FLOAT,
            raw_data: vec![0; 4],
            ..Default::default()
        };
        assert!(Tensor::from_proto(&p).is_none());
    }
}
