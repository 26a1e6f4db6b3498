//! `Gemm` with a constant weight as `MatMul` (+ `Add`).
//!
//! onnxsim and the exporters flatten `nn.Linear` on 3-D tokens into `Reshape -> Gemm ->
//! Reshape`, with the weight transposed (`transB = 1`). Everything after this pass (the DPT
//! readout rewrite, calibration, the int8 lowering, the fusions) knows one form of a product
//! with a constant weight: `MatMul(x, W[K, N])`, its bias a following `Add`. So
//! `Gemm(A, B, C; alpha, beta, transB)` with constant B (and C) becomes
//! `MatMul(A, alpha * op(B)) (+ Add(beta * C))`: exactly Gemm's definition for a 2-D `A`, and
//! the Add broadcasts C as Gemm does (to [M, N] from [N], [1, N], [M, 1] or [M, N]).
//! `transA = 1` or a weight that is not a float constant is left as it is.

use std::collections::HashMap;

use tract_onnx::pb::{GraphProto, NodeProto, TensorProto};

use super::fold::{attr_f, attr_i, is_standard};
use super::tensor::{Data, Tensor};
use super::{node_label, Names};

/// A `DequantizeLinear` node and, when they are a rank-2 int8 / uint8 constant with inline
/// data, its codes.
struct Dequantizer {
    node: NodeProto,
    codes: Option<TensorProto>,
}

/// Rewrites every such Gemm of `graph` in place; returns how many.
pub(crate) fn rewrite(graph: &mut GraphProto) -> usize {
    let inits: HashMap<String, Tensor> = graph
        .initializer
        .iter()
        .filter_map(|t| Some((t.name.clone(), Tensor::from_proto(t)?)))
        .collect();
    let protos: HashMap<&str, &TensorProto> =
        graph.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
    let dequantizers: HashMap<String, Dequantizer> = graph
        .node
        .iter()
        .filter(|n| n.op_type == "DequantizeLinear" && is_standard(n) && n.output.len() == 1)
        .map(|n| {
            let codes = n
                .input
                .first()
                .and_then(|c| protos.get(c.as_str()))
                .filter(|t| t.dims.len() == 2 && (t.data_type == 2 || t.data_type == 3))
                .map(|t| (*t).clone());
            (n.output[0].clone(), Dequantizer { node: n.clone(), codes })
        })
        .collect();
    // a weight read elsewhere too keeps its own initializer; only a transposed copy is new
    let mut names = Names::of(graph);
    let mut added: Vec<TensorProto> = vec![];
    let mut count = 0;
    let old = std::mem::take(&mut graph.node);
    for node in old {
        match replacement(&node, &inits, &dequantizers, &mut names, &mut added) {
            Some(nodes) => {
                graph.node.extend(nodes);
                count += 1;
            }
            None => graph.node.push(node),
        }
    }
    graph.initializer.extend(added);
    count
}

fn replacement(
    node: &NodeProto,
    inits: &HashMap<String, Tensor>,
    dequantizers: &HashMap<String, Dequantizer>,
    names: &mut Names,
    added: &mut Vec<TensorProto>,
) -> Option<Vec<NodeProto>> {
    if node.op_type != "Gemm" || !is_standard(node) || node.output.len() != 1 {
        return None;
    }
    if !(2..=3).contains(&node.input.len()) || attr_i(node, "transA").unwrap_or(0) != 0 {
        return None;
    }
    let alpha = attr_f(node, "alpha").unwrap_or(1.0);
    let beta = attr_f(node, "beta").unwrap_or(1.0);
    let trans_b = attr_i(node, "transB").unwrap_or(0) != 0;
    let c_name = node.input.get(2).filter(|c| !c.is_empty());
    // A bias read as it is (a float constant, or int32 codes dequantized later) needs beta 1.
    let c = match c_name.map(|name| inits.get(name)) {
        Some(Some(t @ Tensor { data: Data::F32(_), .. })) => Some(t),
        Some(_) if beta != 1.0 => return None,
        _ => None,
    };
    let Some(b) = inits.get(&node.input[1]) else {
        // a quantized weight, DequantizeLinear(int8 codes): transposed as codes
        let mut extra = vec![];
        let weight =
            dequantized_weight(node, dequantizers, trans_b, alpha, names, added, &mut extra)?;
        extra.extend(matmul_and_bias(node, weight, c_name.cloned(), names));
        return Some(extra);
    };
    let Data::F32(bv) = &b.data else { return None };
    if b.rank() != 2 {
        return None;
    }

    let weight = if !trans_b && alpha == 1.0 {
        node.input[1].clone()
    } else {
        let (rows, cols) = (b.shape[0], b.shape[1]);
        let (k, n) = if trans_b { (cols, rows) } else { (rows, cols) };
        let mut w = vec![0f32; k * n];
        for i in 0..k {
            for j in 0..n {
                let v = if trans_b { bv[j * cols + i] } else { bv[i * cols + j] };
                w[i * n + j] = alpha * v;
            }
        }
        let name = names.fresh(&format!("{}_kn", node.input[1]));
        added.push(Tensor::f32(vec![k, n], w).to_proto(&name));
        name
    };
    let bias = match (c, c_name) {
        (Some(c), Some(c_name)) if beta != 1.0 => {
            let Data::F32(cv) = &c.data else { return None };
            let name = names.fresh(&format!("{c_name}_scaled"));
            added.push(
                Tensor::f32(c.shape.clone(), cv.iter().map(|v| beta * v).collect()).to_proto(&name),
            );
            Some(name)
        }
        _ => c_name.cloned(),
    };
    Some(matmul_and_bias(node, weight, bias, names))
}

/// `MatMul(A, weight)`, then `Add(bias)` when there is one, writing the Gemm's output.
fn matmul_and_bias(
    node: &NodeProto,
    weight: String,
    bias: Option<String>,
    names: &mut Names,
) -> Vec<NodeProto> {
    let base = node_label(node);
    let out = node.output[0].clone();
    let product = if bias.is_some() { names.fresh(&format!("{out}_product")) } else { out.clone() };
    let mut nodes = vec![NodeProto {
        name: names.fresh(&format!("{base}_matmul")),
        op_type: "MatMul".into(),
        input: vec![node.input[0].clone(), weight],
        output: vec![product.clone()],
        ..Default::default()
    }];
    if let Some(bias) = bias {
        nodes.push(NodeProto {
            name: names.fresh(&format!("{base}_bias")),
            op_type: "Add".into(),
            input: vec![product, bias],
            output: vec![out],
            ..Default::default()
        });
    }
    nodes
}

/// The weight of a Gemm reading `DequantizeLinear(codes, scale[, zero point])` of constants
/// (int8 or uint8 codes of rank 2): as is without `transB`, else a new DequantizeLinear of the
/// transposed codes, its per-channel axis moved with them. `alpha` must be 1 (scaling codes
/// is not exact).
fn dequantized_weight(
    node: &NodeProto,
    dequantizers: &HashMap<String, Dequantizer>,
    trans_b: bool,
    alpha: f32,
    names: &mut Names,
    added: &mut Vec<TensorProto>,
    extra: &mut Vec<NodeProto>,
) -> Option<String> {
    let dq = dequantizers.get(&node.input[1])?;
    if alpha != 1.0 {
        return None;
    }
    if !trans_b {
        return Some(node.input[1].clone());
    }
    let (codes, scale) = (dq.codes.as_ref()?, dq.node.input.get(1)?);
    let (rows, cols) = (codes.dims[0] as usize, codes.dims[1] as usize);
    let elem = codes.raw_data.len() / (rows * cols).max(1);
    if elem != 1 || codes.raw_data.len() != rows * cols {
        return None;
    }
    let mut t = vec![0u8; rows * cols];
    for i in 0..rows {
        for j in 0..cols {
            t[j * rows + i] = codes.raw_data[i * cols + j];
        }
    }
    let codes_name = names.fresh(&format!("{}_kn", dq.node.input[0]));
    added.push(TensorProto {
        name: codes_name.clone(),
        dims: vec![cols as i64, rows as i64],
        data_type: codes.data_type,
        raw_data: t,
        ..Default::default()
    });
    let axis = match attr_i(&dq.node, "axis").unwrap_or(1) {
        0 | -2 => 1,
        _ => 0,
    };
    let out = names.fresh(&format!("{}_kn", node.input[1]));
    let mut inputs = vec![codes_name, scale.clone()];
    inputs.extend(dq.node.input.get(2).cloned());
    extra.push(NodeProto {
        name: names.fresh(&format!("{}_kn", node_label(&dq.node))),
        op_type: "DequantizeLinear".into(),
        input: inputs,
        output: vec![out.clone()],
        attribute: vec![tract_onnx::pb::AttributeProto {
            name: "axis".into(),
            r#type: tract_onnx::pb::attribute_proto::AttributeType::Int as i32,
            i: axis,
            ..Default::default()
        }],
        ..Default::default()
    });
    Some(out)
}
