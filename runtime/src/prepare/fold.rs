//! Evaluation of single ONNX nodes over constant inputs.
//!
//! `eval` answers `Ok(Some(outputs))` when it computed the node, `Ok(None)` when it does not
//! handle this op / element type / attribute combination (the node is then left for tract), and
//! `Err(reason)` when the node is invalid over its constant inputs (an impossible reshape, an
//! out-of-range index, ...): such a graph would fail anyway, and the caller names the node.

use std::rc::Rc;

use tract_onnx::pb::NodeProto;

use super::tensor::{
    broadcast_index, broadcast_shapes, numel, strides, Data, Tensor, DT_FLOAT, DT_INT32, DT_INT64,
};

/// Outputs bigger than this many elements are not materialised (tract can fold them itself).
pub(crate) const MAX_FOLDED_ELEMENTS: usize = 1 << 26;

pub(crate) type Eval = std::result::Result<Option<Vec<Tensor>>, String>;

/// The ops `eval` knows about (a node of another type is never attempted).
pub(crate) fn is_foldable_op(op: &str) -> bool {
    matches!(
        op,
        "Constant"
            | "Identity"
            | "Reshape"
            | "Shape"
            | "Gather"
            | "Unsqueeze"
            | "Squeeze"
            | "Concat"
            | "Slice"
            | "Cast"
            | "Transpose"
            | "Add"
            | "Sub"
            | "Mul"
            | "Div"
            | "Sqrt"
            | "Pow"
            | "Neg"
            | "ConstantOfShape"
            | "Range"
            | "Expand"
            | "BatchNormalization"
            | "ReduceMean"
    )
}

pub(crate) use crate::graph::proto::{attr, attr_f, attr_i, attr_ints, is_standard};

/// Normalises a possibly negative axis against `rank`.
pub(crate) fn norm_axis(axis: i64, rank: usize) -> std::result::Result<usize, String> {
    let r = rank as i64;
    let a = if axis < 0 { axis + r } else { axis };
    if a < 0 || a >= r {
        return Err(format!("axis {axis} is out of range for rank {rank}"));
    }
    Ok(a as usize)
}

fn input(inputs: &[Option<Rc<Tensor>>], i: usize) -> Option<&Tensor> {
    inputs.get(i).and_then(|t| t.as_deref())
}

fn req(inputs: &[Option<Rc<Tensor>>], i: usize) -> std::result::Result<&Tensor, String> {
    input(inputs, i).ok_or_else(|| format!("missing input #{i}"))
}

fn ints_of(t: &Tensor, what: &str) -> std::result::Result<Vec<i64>, String> {
    t.as_i64s()
        .ok_or_else(|| format!("{what} must be an integer tensor, got {}", t.data.type_name()))
}

fn one(t: Tensor) -> Eval {
    Ok(Some(vec![t]))
}

pub(crate) fn eval(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    match node.op_type.as_str() {
        "Constant" => constant(node),
        "Identity" => one(req(inputs, 0)?.clone()),
        "Reshape" => reshape(node, inputs),
        "Shape" => shape(node, inputs),
        "Gather" => gather(node, inputs),
        "Unsqueeze" => unsqueeze(node, inputs),
        "Squeeze" => squeeze(node, inputs),
        "Concat" => concat(node, inputs),
        "Slice" => slice(node, inputs),
        "Cast" => cast(node, inputs),
        "Transpose" => transpose(node, inputs),
        "Add" | "Sub" | "Mul" | "Div" | "Pow" => {
            binary(&node.op_type, req(inputs, 0)?, req(inputs, 1)?)
        }
        "Sqrt" => sqrt(req(inputs, 0)?),
        "Neg" => neg(req(inputs, 0)?),
        "ConstantOfShape" => constant_of_shape(node, inputs),
        "Range" => range(inputs),
        "Expand" => expand(inputs),
        "BatchNormalization" => batch_norm(node, inputs),
        "ReduceMean" => reduce_mean(node, inputs),
        _ => Ok(None),
    }
}

fn constant(node: &NodeProto) -> Eval {
    let Some(a) = node.attribute.first() else {
        return Err("Constant without a value attribute".into());
    };
    if node.attribute.len() != 1 {
        return Ok(None);
    }
    match a.name.as_str() {
        "value" => match a.t.as_ref().and_then(Tensor::from_proto) {
            Some(t) => one(t),
            None => Ok(None),
        },
        "value_float" => one(Tensor::f32(vec![], vec![a.f])),
        "value_floats" => one(Tensor::f32(vec![a.floats.len()], a.floats.clone())),
        "value_int" => one(Tensor::i64(vec![], vec![a.i])),
        "value_ints" => one(Tensor::i64(vec![a.ints.len()], a.ints.clone())),
        _ => Ok(None),
    }
}

fn reshape(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let data = req(inputs, 0)?;
    let spec = ints_of(req(inputs, 1)?, "Reshape shape")?;
    let allowzero = attr_i(node, "allowzero").unwrap_or(0) != 0;
    let shape = resolve_reshape(&data.shape, &spec, allowzero)?;
    one(Tensor::new(shape, data.data.clone()))
}

/// Applies ONNX Reshape semantics (0 copies the input dim unless `allowzero`, one -1 is inferred).
pub(crate) fn resolve_reshape(
    input: &[usize],
    spec: &[i64],
    allowzero: bool,
) -> std::result::Result<Vec<usize>, String> {
    let n = numel(input);
    let mut out = Vec::with_capacity(spec.len());
    let mut infer = None;
    for (i, &d) in spec.iter().enumerate() {
        if d == -1 {
            if infer.is_some() {
                return Err(format!("shape {spec:?} has more than one -1"));
            }
            infer = Some(i);
            out.push(1);
        } else if d == 0 && !allowzero {
            let Some(&copied) = input.get(i) else {
                return Err(format!(
                    "shape {spec:?}: 0 at position {i} but the input {input:?} has rank {}",
                    input.len()
                ));
            };
            out.push(copied);
        } else if d < 0 {
            return Err(format!("shape {spec:?} has an invalid dimension {d}"));
        } else {
            out.push(d as usize);
        }
    }
    if let Some(i) = infer {
        let known: usize =
            out.iter().enumerate().filter(|(j, _)| *j != i).map(|(_, d)| *d).product();
        if known == 0 || !n.is_multiple_of(known) {
            return Err(format!("cannot reshape {input:?} ({n} elements) to {spec:?}"));
        }
        out[i] = n / known;
    }
    if numel(&out) != n {
        return Err(format!("cannot reshape {input:?} ({n} elements) to {spec:?}"));
    }
    Ok(out)
}

fn shape(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    one(shape_value(node, &req(inputs, 0)?.shape))
}

/// What `Shape` (with its `start` / `end`) gives for an input of `dims`.
pub(crate) fn shape_value(node: &NodeProto, dims: &[usize]) -> Tensor {
    let r = dims.len() as i64;
    let clamp = |v: i64| -> usize {
        let v = if v < 0 { v + r } else { v };
        v.clamp(0, r) as usize
    };
    let start = clamp(attr_i(node, "start").unwrap_or(0));
    let end = clamp(attr_i(node, "end").unwrap_or(r));
    let dims: Vec<i64> =
        if start < end { dims[start..end].iter().map(|&d| d as i64).collect() } else { vec![] };
    Tensor::i64(vec![dims.len()], dims)
}

fn gather(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let data = req(inputs, 0)?;
    let indices_t = req(inputs, 1)?;
    let indices = ints_of(indices_t, "Gather indices")?;
    let axis = norm_axis(attr_i(node, "axis").unwrap_or(0), data.rank())?;
    let dim = data.shape[axis];
    let mut norm = Vec::with_capacity(indices.len());
    for &i in &indices {
        let j = if i < 0 { i + dim as i64 } else { i };
        if j < 0 || j >= dim as i64 {
            return Err(format!("index {i} is out of range for axis {axis} of size {dim}"));
        }
        norm.push(j as usize);
    }
    let outer = numel(&data.shape[..axis]);
    let inner = numel(&data.shape[axis + 1..]);
    let mut idx = Vec::with_capacity(outer * norm.len() * inner);
    for o in 0..outer {
        for &j in &norm {
            let base = (o * dim + j) * inner;
            idx.extend(base..base + inner);
        }
    }
    let mut shape = data.shape[..axis].to_vec();
    shape.extend_from_slice(&indices_t.shape);
    shape.extend_from_slice(&data.shape[axis + 1..]);
    one(Tensor::new(shape, data.data.take(&idx)))
}

fn axes_of(
    node: &NodeProto,
    inputs: &[Option<Rc<Tensor>>],
) -> std::result::Result<Option<Vec<i64>>, String> {
    if let Some(t) = input(inputs, 1) {
        return Ok(Some(ints_of(t, "axes")?));
    }
    Ok(attr_ints(node, "axes"))
}

fn unsqueeze(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let data = req(inputs, 0)?;
    let Some(axes) = axes_of(node, inputs)? else {
        return Err("Unsqueeze without axes".into());
    };
    let out_rank = data.rank() + axes.len();
    let mut norm = Vec::with_capacity(axes.len());
    for &a in &axes {
        let a = norm_axis(a, out_rank)?;
        if norm.contains(&a) {
            return Err(format!("duplicate axis in {axes:?}"));
        }
        norm.push(a);
    }
    let mut shape = Vec::with_capacity(out_rank);
    let mut src = data.shape.iter();
    for i in 0..out_rank {
        if norm.contains(&i) {
            shape.push(1);
        } else if let Some(&d) = src.next() {
            shape.push(d);
        }
    }
    one(Tensor::new(shape, data.data.clone()))
}

fn squeeze(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let data = req(inputs, 0)?;
    let axes = match axes_of(node, inputs)? {
        Some(axes) => {
            let mut norm = Vec::with_capacity(axes.len());
            for &a in &axes {
                let a = norm_axis(a, data.rank())?;
                if data.shape[a] != 1 {
                    return Err(format!("cannot squeeze axis {a} of size {}", data.shape[a]));
                }
                norm.push(a);
            }
            norm
        }
        None => (0..data.rank()).filter(|&i| data.shape[i] == 1).collect(),
    };
    let shape =
        data.shape.iter().enumerate().filter(|(i, _)| !axes.contains(i)).map(|(_, &d)| d).collect();
    one(Tensor::new(shape, data.data.clone()))
}

fn concat(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let parts: Vec<&Tensor> = inputs.iter().filter_map(|t| t.as_deref()).collect();
    let Some(first) = parts.first() else {
        return Err("Concat without inputs".into());
    };
    let Some(axis) = attr_i(node, "axis") else {
        return Err("Concat without an axis attribute".into());
    };
    let rank = first.rank();
    let axis = norm_axis(axis, rank)?;
    let mut total = 0;
    for p in &parts {
        let same = p.rank() == rank && (0..rank).all(|i| i == axis || p.shape[i] == first.shape[i]);
        if !same {
            return Err(format!(
                "cannot concatenate {:?} with {:?} along axis {axis}",
                first.shape, p.shape
            ));
        }
        if p.data.dtype() != first.data.dtype() {
            return Err("inputs of different element types".into());
        }
        total += p.shape[axis];
    }
    let Some(all) = Data::append_all(&parts.iter().map(|p| &p.data).collect::<Vec<_>>()) else {
        return Ok(None);
    };
    let outer = numel(&first.shape[..axis]);
    let inner = numel(&first.shape[axis + 1..]);
    let mut offsets = Vec::with_capacity(parts.len());
    let mut off = 0;
    for p in &parts {
        offsets.push(off);
        off += p.len();
    }
    let mut idx = Vec::with_capacity(all.len());
    for o in 0..outer {
        for (p, &base) in parts.iter().zip(&offsets) {
            let block = p.shape[axis] * inner;
            let start = base + o * block;
            idx.extend(start..start + block);
        }
    }
    let mut shape = first.shape.clone();
    shape[axis] = total;
    one(Tensor::new(shape, all.take(&idx)))
}

fn slice(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let data = req(inputs, 0)?;
    let rank = data.rank();
    let (starts, ends, axes, steps) = if inputs.len() >= 3 {
        let starts = ints_of(req(inputs, 1)?, "Slice starts")?;
        let ends = ints_of(req(inputs, 2)?, "Slice ends")?;
        let axes = match input(inputs, 3) {
            Some(t) => ints_of(t, "Slice axes")?,
            None => (0..starts.len() as i64).collect(),
        };
        let steps = match input(inputs, 4) {
            Some(t) => ints_of(t, "Slice steps")?,
            None => vec![1; starts.len()],
        };
        (starts, ends, axes, steps)
    } else {
        let (Some(starts), Some(ends)) = (attr_ints(node, "starts"), attr_ints(node, "ends"))
        else {
            return Err("Slice without starts/ends".into());
        };
        let axes = attr_ints(node, "axes").unwrap_or_else(|| (0..starts.len() as i64).collect());
        let steps = vec![1; starts.len()];
        (starts, ends, axes, steps)
    };
    if starts.len() != ends.len() || axes.len() != starts.len() || steps.len() != starts.len() {
        return Err("starts, ends, axes and steps have different lengths".into());
    }
    // per axis: (start, step, count)
    let mut plan: Vec<(i128, i128, usize)> = data.shape.iter().map(|&d| (0, 1, d)).collect();
    let mut seen = vec![false; rank];
    for k in 0..starts.len() {
        let ax = norm_axis(axes[k], rank)?;
        if seen[ax] {
            return Err(format!("axis {ax} is sliced twice"));
        }
        seen[ax] = true;
        let dim = data.shape[ax] as i128;
        let step = steps[k] as i128;
        if step == 0 {
            return Err("slice step of 0".into());
        }
        let mut s = starts[k] as i128;
        let mut e = ends[k] as i128;
        if s < 0 {
            s += dim;
        }
        if e < 0 {
            e += dim;
        }
        let count = if step > 0 {
            let s = s.clamp(0, dim);
            let e = e.clamp(0, dim);
            plan[ax] = (s, step, 0);
            if e > s {
                (e - s + step - 1) / step
            } else {
                0
            }
        } else {
            let s = s.clamp(0, dim - 1);
            let e = e.clamp(-1, dim - 1);
            plan[ax] = (s, step, 0);
            if s > e {
                (s - e + (-step) - 1) / (-step)
            } else {
                0
            }
        };
        plan[ax].2 = count as usize;
    }
    let out_shape: Vec<usize> = plan.iter().map(|p| p.2).collect();
    let n = numel(&out_shape);
    let in_strides = strides(&data.shape);
    let mut idx = Vec::with_capacity(n);
    let mut counter = vec![0usize; rank];
    for _ in 0..n {
        let mut flat: i128 = 0;
        for ax in 0..rank {
            let (s, st, _) = plan[ax];
            flat += (s + st * counter[ax] as i128) * in_strides[ax] as i128;
        }
        idx.push(flat as usize);
        let mut ax = rank;
        while ax > 0 {
            ax -= 1;
            counter[ax] += 1;
            if counter[ax] < out_shape[ax] {
                break;
            }
            counter[ax] = 0;
        }
    }
    one(Tensor::new(out_shape, data.data.take(&idx)))
}

fn cast(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let data = req(inputs, 0)?;
    let Some(to) = attr_i(node, "to") else {
        return Err("Cast without a 'to' attribute".into());
    };
    let out = match (to as i32, &data.data) {
        (DT_FLOAT, Data::F32(v)) => Data::F32(v.clone()),
        (DT_FLOAT, Data::I64(v)) => Data::F32(v.iter().map(|&x| x as f32).collect()),
        (DT_FLOAT, Data::I32(v)) => Data::F32(v.iter().map(|&x| x as f32).collect()),
        (DT_INT64, Data::F32(v)) => Data::I64(v.iter().map(|&x| x as i64).collect()),
        (DT_INT64, Data::I64(v)) => Data::I64(v.clone()),
        (DT_INT64, Data::I32(v)) => Data::I64(v.iter().map(|&x| x as i64).collect()),
        (DT_INT32, Data::F32(v)) => Data::I32(v.iter().map(|&x| x as i32).collect()),
        (DT_INT32, Data::I64(v)) => Data::I32(v.iter().map(|&x| x as i32).collect()),
        (DT_INT32, Data::I32(v)) => Data::I32(v.clone()),
        _ => return Ok(None),
    };
    one(Tensor::new(data.shape.clone(), out))
}

fn transpose(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let data = req(inputs, 0)?;
    let rank = data.rank();
    let perm: Vec<usize> = match attr_ints(node, "perm") {
        Some(p) => {
            let mut out = Vec::with_capacity(p.len());
            for &a in &p {
                out.push(norm_axis(a, rank)?);
            }
            let mut sorted = out.clone();
            sorted.sort_unstable();
            if sorted != (0..rank).collect::<Vec<_>>() {
                return Err(format!("perm {p:?} is not a permutation of rank {rank}"));
            }
            out
        }
        None => (0..rank).rev().collect(),
    };
    let out_shape: Vec<usize> = perm.iter().map(|&p| data.shape[p]).collect();
    let in_strides = strides(&data.shape);
    let st: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
    let n = numel(&out_shape);
    let mut idx = Vec::with_capacity(n);
    let mut counter = vec![0usize; rank];
    let mut cur = 0usize;
    for _ in 0..n {
        idx.push(cur);
        let mut ax = rank;
        while ax > 0 {
            ax -= 1;
            counter[ax] += 1;
            cur += st[ax];
            if counter[ax] < out_shape[ax] {
                break;
            }
            cur -= st[ax] * counter[ax];
            counter[ax] = 0;
        }
    }
    one(Tensor::new(out_shape, data.data.take(&idx)))
}

fn binary(op: &str, a: &Tensor, b: &Tensor) -> Eval {
    let Some(shape) = broadcast_shapes(&a.shape, &b.shape) else {
        return Err(format!("shapes {:?} and {:?} do not broadcast", a.shape, b.shape));
    };
    if numel(&shape) > MAX_FOLDED_ELEMENTS {
        return Ok(None);
    }
    let ia = broadcast_index(&a.shape, &shape);
    let ib = broadcast_index(&b.shape, &shape);
    let data = match (&a.data, &b.data) {
        (Data::F32(x), Data::F32(y)) => {
            let f: fn(f32, f32) -> f32 = match op {
                "Add" => |p, q| p + q,
                "Sub" => |p, q| p - q,
                "Mul" => |p, q| p * q,
                "Div" => |p, q| p / q,
                "Pow" => f32::powf,
                _ => return Ok(None),
            };
            Data::F32(ia.iter().zip(&ib).map(|(&i, &j)| f(x[i], y[j])).collect())
        }
        // float base, integer exponent
        (Data::F32(x), _) if op == "Pow" => {
            let y = b.as_f64s();
            Data::F32(ia.iter().zip(&ib).map(|(&i, &j)| x[i].powf(y[j] as f32)).collect())
        }
        (Data::I64(x), Data::I64(y)) => {
            match int_binary(op, ia.iter().zip(&ib).map(|(&i, &j)| (x[i], y[j]))) {
                Some(v) => Data::I64(v),
                None => return Ok(None),
            }
        }
        (Data::I32(x), Data::I32(y)) => {
            match int_binary(op, ia.iter().zip(&ib).map(|(&i, &j)| (x[i] as i64, y[j] as i64))) {
                Some(v) if v.iter().all(|&e| i32::try_from(e).is_ok()) => {
                    Data::I32(v.into_iter().map(|e| e as i32).collect())
                }
                _ => return Ok(None),
            }
        }
        _ => return Ok(None),
    };
    one(Tensor::new(shape, data))
}

/// Integer arithmetic; `None` on overflow, division by zero or a negative exponent.
fn int_binary(op: &str, pairs: impl Iterator<Item = (i64, i64)>) -> Option<Vec<i64>> {
    pairs
        .map(|(p, q)| match op {
            "Add" => p.checked_add(q),
            "Sub" => p.checked_sub(q),
            "Mul" => p.checked_mul(q),
            "Div" => p.checked_div(q),
            "Pow" => u32::try_from(q).ok().and_then(|e| p.checked_pow(e)),
            _ => None,
        })
        .collect()
}

/// `ReduceMean` of a float constant (axes as attribute up to opset 17, as input from 18): the
/// statistics timm's weight-standardised convolutions take of their constant weights.
fn reduce_mean(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let x = req(inputs, 0)?;
    let Data::F32(v) = &x.data else { return Ok(None) };
    let rank = x.rank();
    let axes = match axes_of(node, inputs)? {
        Some(a) if !a.is_empty() => a,
        // no axes: all of them, unless noop_with_empty_axes says to pass the input through
        _ if attr_i(node, "noop_with_empty_axes").unwrap_or(0) != 0 => return one(x.clone()),
        _ => (0..rank as i64).collect(),
    };
    let mut reduced = vec![false; rank];
    for &a in &axes {
        reduced[norm_axis(a, rank)?] = true;
    }
    let keep = attr_i(node, "keepdims").unwrap_or(1) != 0;
    let out_dims: Vec<usize> =
        x.shape.iter().zip(&reduced).map(|(&d, &r)| if r { 1 } else { d }).collect();
    let count: usize = x.shape.iter().zip(&reduced).filter(|(_, &r)| r).map(|(&d, _)| d).product();
    let mut sums = vec![0f64; numel(&out_dims)];
    // row-major walk over the input, the output index dropping the reduced coordinates
    let mut coord = vec![0usize; rank];
    for &value in v {
        let mut o = 0usize;
        for k in 0..rank {
            o = o * out_dims[k] + if reduced[k] { 0 } else { coord[k] };
        }
        sums[o] += value as f64;
        for k in (0..rank).rev() {
            coord[k] += 1;
            if coord[k] < x.shape[k] {
                break;
            }
            coord[k] = 0;
        }
    }
    let means = sums.iter().map(|s| (s / count.max(1) as f64) as f32).collect();
    let shape = if keep {
        out_dims
    } else {
        x.shape.iter().zip(&reduced).filter(|(_, &r)| !r).map(|(&d, _)| d).collect()
    };
    one(Tensor::f32(shape, means))
}

fn sqrt(a: &Tensor) -> Eval {
    match &a.data {
        Data::F32(v) => one(Tensor::f32(a.shape.clone(), v.iter().map(|x| x.sqrt()).collect())),
        _ => Ok(None),
    }
}

fn neg(a: &Tensor) -> Eval {
    let data = match &a.data {
        Data::F32(v) => Data::F32(v.iter().map(|x| -x).collect()),
        Data::I64(v) => Data::I64(v.iter().map(|x| x.wrapping_neg()).collect()),
        Data::I32(v) => Data::I32(v.iter().map(|x| x.wrapping_neg()).collect()),
    };
    one(Tensor::new(a.shape.clone(), data))
}

fn dims_of(spec: &[i64]) -> std::result::Result<Vec<usize>, String> {
    spec.iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("invalid dimension {d} in {spec:?}")))
        .collect()
}

fn constant_of_shape(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let shape = dims_of(&ints_of(req(inputs, 0)?, "ConstantOfShape input")?)?;
    let n = numel(&shape);
    if n > MAX_FOLDED_ELEMENTS {
        return Ok(None);
    }
    let value = match attr(node, "value").and_then(|a| a.t.as_ref()) {
        Some(p) => match Tensor::from_proto(p) {
            Some(t) if t.len() == 1 => t.data,
            Some(_) => return Err("value must hold exactly one element".into()),
            None => return Ok(None),
        },
        None => Data::F32(vec![0.0]),
    };
    let data = value.take(&vec![0; n]);
    one(Tensor::new(shape, data))
}

fn range(inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let (start, limit, delta) = (req(inputs, 0)?, req(inputs, 1)?, req(inputs, 2)?);
    if start.len() != 1 || limit.len() != 1 || delta.len() != 1 {
        return Err("Range inputs must be scalars".into());
    }
    if start.data.dtype() != limit.data.dtype() || start.data.dtype() != delta.data.dtype() {
        return Err("Range inputs have different element types".into());
    }
    let (s, l, d) = (start.as_f64s()[0], limit.as_f64s()[0], delta.as_f64s()[0]);
    if d == 0.0 {
        return Err("Range with a delta of 0".into());
    }
    let n = ((l - s) / d).ceil().max(0.0);
    if !n.is_finite() || n as usize > MAX_FOLDED_ELEMENTS {
        return Ok(None);
    }
    let n = n as usize;
    let data = match (&start.data, &delta.data) {
        (Data::F32(s), Data::F32(d)) => Data::F32((0..n).map(|i| s[0] + i as f32 * d[0]).collect()),
        (Data::I64(s), Data::I64(d)) => Data::I64((0..n as i64).map(|i| s[0] + i * d[0]).collect()),
        (Data::I32(s), Data::I32(d)) => Data::I32((0..n as i32).map(|i| s[0] + i * d[0]).collect()),
        _ => return Ok(None),
    };
    one(Tensor::new(vec![n], data))
}

fn expand(inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let data = req(inputs, 0)?;
    let spec = dims_of(&ints_of(req(inputs, 1)?, "Expand shape")?)?;
    let Some(shape) = broadcast_shapes(&data.shape, &spec) else {
        return Err(format!("cannot expand {:?} to {spec:?}", data.shape));
    };
    if numel(&shape) > MAX_FOLDED_ELEMENTS {
        return Ok(None);
    }
    let idx = broadcast_index(&data.shape, &shape);
    one(Tensor::new(shape, data.data.take(&idx)))
}

fn batch_norm(node: &NodeProto, inputs: &[Option<Rc<Tensor>>]) -> Eval {
    let x = req(inputs, 0)?;
    let (scale, bias) = (req(inputs, 1)?, req(inputs, 2)?);
    let Data::F32(xv) = &x.data else { return Ok(None) };
    if x.rank() < 2 {
        return Err(format!("input of rank {} (needs at least 2)", x.rank()));
    }
    let training = attr_i(node, "training_mode").unwrap_or(0) != 0;
    let real_outputs = node.output.iter().filter(|o| !o.is_empty()).count();
    if !training && real_outputs > 1 {
        // pre-opset-14 training outputs (saved mean/var): not handled here
        return Ok(None);
    }
    let eps = attr_f(node, "epsilon").unwrap_or(1e-5) as f64;
    let momentum = attr_f(node, "momentum").unwrap_or(0.9) as f64;
    let c = x.shape[1];
    let inner = numel(&x.shape[2..]);
    let outer = x.shape[0];
    let per_channel = |t: &Tensor, what: &str| -> std::result::Result<Vec<f64>, String> {
        if t.len() != c {
            return Err(format!("{what} has {} elements, expected {c}", t.len()));
        }
        Ok(t.as_f64s())
    };
    let scale = per_channel(scale, "scale")?;
    let bias = per_channel(bias, "B")?;
    let in_mean = input(inputs, 3).map(|t| per_channel(t, "input_mean")).transpose()?;
    let in_var = input(inputs, 4).map(|t| per_channel(t, "input_var")).transpose()?;
    let at = |n: usize, ch: usize, i: usize| (n * c + ch) * inner + i;
    let (mean, var) = if training {
        let count = (outer * inner) as f64;
        let mut mean = vec![0f64; c];
        let mut var = vec![0f64; c];
        for ch in 0..c {
            let mut s = 0f64;
            for n in 0..outer {
                for i in 0..inner {
                    s += xv[at(n, ch, i)] as f64;
                }
            }
            let m = s / count;
            let mut v = 0f64;
            for n in 0..outer {
                for i in 0..inner {
                    let d = xv[at(n, ch, i)] as f64 - m;
                    v += d * d;
                }
            }
            mean[ch] = m;
            var[ch] = v / count;
        }
        (mean, var)
    } else {
        match (in_mean.clone(), in_var.clone()) {
            (Some(m), Some(v)) => (m, v),
            _ => return Err("inference-mode BatchNormalization without mean and var".into()),
        }
    };
    let mut y = vec![0f32; xv.len()];
    for ch in 0..c {
        let k = scale[ch] / (var[ch] + eps).sqrt();
        for n in 0..outer {
            for i in 0..inner {
                let j = at(n, ch, i);
                y[j] = ((xv[j] as f64 - mean[ch]) * k + bias[ch]) as f32;
            }
        }
    }
    let mut outs = vec![Tensor::f32(x.shape.clone(), y)];
    if training && node.output.len() > 1 {
        let (Some(im), Some(iv)) = (in_mean, in_var) else { return Ok(None) };
        let run = |input: &[f64], cur: &[f64]| -> Vec<f32> {
            input
                .iter()
                .zip(cur)
                .map(|(&i, &c)| (i * momentum + c * (1.0 - momentum)) as f32)
                .collect()
        };
        outs.push(Tensor::f32(vec![c], run(&im, &mean)));
        outs.push(Tensor::f32(vec![c], run(&iv, &var)));
    }
    Ok(Some(outs))
}
