//! Fixtures reproduce, node for node, what `torch.onnx.export` (opset 17) emits for timm's
//! StdConv2d and for DPT's "project" readout; tract 0.23.10 really loads and runs them.

use prost::Message;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tract_onnx::pb::attribute_proto::AttributeType;
use tract_onnx::pb::tensor_shape_proto::{dimension, Dimension};
use tract_onnx::pb::{
    type_proto, AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
};
use tract_onnx::prelude::*;

use super::*;

// ---------------------------------------------------------------- proto builders

fn raw_f32(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: 1,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn raw_i64(name: &str, dims: &[i64], v: &[i64]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: 7,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn a_int(name: &str, i: i64) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: AttributeType::Int as i32, i, ..Default::default() }
}

fn a_float(name: &str, f: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Float as i32,
        f,
        ..Default::default()
    }
}

fn a_ints(name: &str, ints: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: ints.to_vec(),
        ..Default::default()
    }
}

fn a_tensor(name: &str, t: TensorProto) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Tensor as i32,
        t: Some(t),
        ..Default::default()
    }
}

fn node(
    op: &str,
    name: &str,
    inputs: &[&str],
    outputs: &[&str],
    attrs: Vec<AttributeProto>,
) -> NodeProto {
    NodeProto {
        op_type: op.into(),
        name: name.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        attribute: attrs,
        ..Default::default()
    }
}

/// A torch-style `Constant` node: `name` is `/scope/Constant_k`, output `name_output_0`.
fn const_i64(name: &str, dims: &[i64], v: &[i64]) -> NodeProto {
    let out = format!("{name}_output_0");
    node("Constant", name, &[], &[&out], vec![a_tensor("value", raw_i64("", dims, v))])
}

fn const_f32(name: &str, dims: &[i64], v: &[f32]) -> NodeProto {
    let out = format!("{name}_output_0");
    node("Constant", name, &[], &[&out], vec![a_tensor("value", raw_f32("", dims, v))])
}

fn value_info(name: &str, dims: &[i64]) -> ValueInfoProto {
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: 1,
                shape: Some(TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|&d| Dimension {
                            value: Some(dimension::Value::DimValue(d)),
                            ..Default::default()
                        })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn model_of(graph: GraphProto) -> ModelProto {
    ModelProto {
        ir_version: 8,
        producer_name: "pytorch".into(),
        producer_version: "2.1.0".into(),
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
        graph: Some(graph),
        ..Default::default()
    }
}

fn uniform(rng: &mut StdRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-scale..scale)).collect()
}

// ---------------------------------------------------------------- tract helpers

/// Loads, optimises and makes runnable; the error text of the first failing stage otherwise.
fn tract_load(
    bytes: &[u8],
    input_shape: &[usize],
) -> std::result::Result<Arc<TypedRunnableModel>, String> {
    let model = tract_onnx::onnx()
        .model_for_read(&mut &bytes[..])
        .map_err(|e| format!("model_for_read: {e:#}"))?;
    let model = model
        .with_input_fact(0, f32::fact(input_shape.to_vec()).into())
        .map_err(|e| format!("with_input_fact: {e:#}"))?;
    let model = model.into_optimized().map_err(|e| format!("into_optimized: {e:#}"))?;
    model.into_runnable().map_err(|e| format!("into_runnable: {e:#}"))
}

fn tract_run(model: &Arc<TypedRunnableModel>, shape: &[usize], data: &[f32]) -> Vec<f32> {
    let input = tract_onnx::prelude::Tensor::from_shape(shape, data).expect("input tensor");
    let out = model.run(tvec!(input.into())).expect("tract run");
    out[0].to_plain_array_view::<f32>().expect("f32 output").iter().copied().collect()
}

fn prepared_bytes(bytes: &[u8]) -> (Vec<u8>, PrepareReport) {
    let (model, report) = prepare_bytes(bytes).expect("prepare");
    let encoded = model.encode_to_vec();
    // decode again: what we hand to tract is what a file would hold
    let again = ModelProto::decode(&encoded[..]).expect("re-decode");
    (again.encode_to_vec(), report)
}

fn assert_close(got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "output sizes differ");
    let mut worst = 0f64;
    for (g, w) in got.iter().zip(want) {
        worst = worst.max((*g as f64 - w).abs());
    }
    assert!(worst <= tol, "max abs difference {worst} > {tol}");
}

// ---------------------------------------------------------------- fixture: StdConv2d

const SC_IN: usize = 3;
const SC_OUT: usize = 8;
const SC_K: usize = 3;
const SC_HW: usize = 8;

/// timm StdConv2d as exported: W -> Reshape([1, out, -1]) -> BatchNormalization(training_mode=1,
/// 3 outputs) -> Reshape(Shape(W)) -> Conv. The first shape comes from a
/// Shape/Gather/Unsqueeze/Concat chain, the second straight from Shape(W).
fn stdconv_fixture(w: &[f32]) -> ModelProto {
    let s = "/stem/conv";
    let n = |k: &str| format!("{s}/{k}");
    let o = |k: &str| format!("{s}/{k}_output_0");
    let wname = "stem.conv.weight";
    let ones = vec![1f32; SC_OUT];
    let zeros = vec![0f32; SC_OUT];
    let nodes = vec![
        node("Shape", &n("Shape"), &[wname], &[&o("Shape")], vec![]),
        const_i64(&n("Constant"), &[], &[0]),
        node(
            "Gather",
            &n("Gather"),
            &[&o("Shape"), &o("Constant")],
            &[&o("Gather")],
            vec![a_int("axis", 0)],
        ),
        const_i64(&n("Constant_1"), &[1], &[0]),
        node(
            "Unsqueeze",
            &n("Unsqueeze"),
            &[&o("Gather"), &o("Constant_1")],
            &[&o("Unsqueeze")],
            vec![],
        ),
        const_i64(&n("Constant_2"), &[1], &[1]),
        const_i64(&n("Constant_3"), &[1], &[-1]),
        node(
            "Concat",
            &n("Concat"),
            &[&o("Constant_2"), &o("Unsqueeze"), &o("Constant_3")],
            &[&o("Concat")],
            vec![a_int("axis", 0)],
        ),
        node(
            "Reshape",
            &n("Reshape"),
            &[wname, &o("Concat")],
            &[&o("Reshape")],
            vec![a_int("allowzero", 0)],
        ),
        const_f32(&n("Constant_4"), &[SC_OUT as i64], &ones),
        const_f32(&n("Constant_5"), &[SC_OUT as i64], &zeros),
        const_f32(&n("Constant_6"), &[SC_OUT as i64], &zeros),
        const_f32(&n("Constant_7"), &[SC_OUT as i64], &ones),
        node(
            "BatchNormalization",
            &n("BatchNormalization"),
            &[
                &o("Reshape"),
                &o("Constant_4"),
                &o("Constant_5"),
                &o("Constant_6"),
                &o("Constant_7"),
            ],
            &[
                &o("BatchNormalization"),
                &format!("{s}/BatchNormalization_output_1"),
                &format!("{s}/BatchNormalization_output_2"),
            ],
            vec![a_float("epsilon", 1e-8), a_float("momentum", 1.0), a_int("training_mode", 1)],
        ),
        node("Shape", &n("Shape_1"), &[wname], &[&o("Shape_1")], vec![]),
        node(
            "Reshape",
            &n("Reshape_1"),
            &[&o("BatchNormalization"), &o("Shape_1")],
            &[&o("Reshape_1")],
            vec![a_int("allowzero", 0)],
        ),
        node(
            "Conv",
            &n("Conv"),
            &["input", &o("Reshape_1")],
            &["output"],
            vec![
                a_ints("dilations", &[1, 1]),
                a_int("group", 1),
                a_ints("kernel_shape", &[SC_K as i64, SC_K as i64]),
                a_ints("pads", &[1, 1, 1, 1]),
                a_ints("strides", &[1, 1]),
            ],
        ),
    ];
    let graph = GraphProto {
        name: "main_graph".into(),
        node: nodes,
        initializer: vec![raw_f32(
            wname,
            &[SC_OUT as i64, SC_IN as i64, SC_K as i64, SC_K as i64],
            w,
        )],
        input: vec![value_info("input", &[1, SC_IN as i64, SC_HW as i64, SC_HW as i64])],
        output: vec![value_info("output", &[1, SC_OUT as i64, SC_HW as i64, SC_HW as i64])],
        ..Default::default()
    };
    model_of(graph)
}

/// Weight standardisation (biased variance, eps 1e-8) then a 3x3 stride-1 pad-1 convolution.
fn stdconv_reference(x: &[f32], w: &[f32]) -> Vec<f64> {
    let per = SC_IN * SC_K * SC_K;
    let mut ws = vec![0f64; w.len()];
    for o in 0..SC_OUT {
        let row = &w[o * per..(o + 1) * per];
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / per as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / per as f64;
        for i in 0..per {
            ws[o * per + i] = (row[i] as f64 - mean) / (var + 1e-8f32 as f64).sqrt();
        }
    }
    let hw = SC_HW as i64;
    let mut y = vec![0f64; SC_OUT * SC_HW * SC_HW];
    for o in 0..SC_OUT {
        for r in 0..hw {
            for c in 0..hw {
                let mut acc = 0f64;
                for i in 0..SC_IN {
                    for kr in 0..SC_K as i64 {
                        for kc in 0..SC_K as i64 {
                            let (yr, yc) = (r + kr - 1, c + kc - 1);
                            if yr < 0 || yc < 0 || yr >= hw || yc >= hw {
                                continue;
                            }
                            let xv = x[(i * SC_HW + yr as usize) * SC_HW + yc as usize] as f64;
                            let wv =
                                ws[((o * SC_IN + i) * SC_K + kr as usize) * SC_K + kc as usize];
                            acc += xv * wv;
                        }
                    }
                }
                y[(o * SC_HW + r as usize) * SC_HW + c as usize] = acc;
            }
        }
    }
    y
}

#[test]
fn stdconv_fixture_fails_raw_and_runs_prepared() {
    let mut rng = StdRng::seed_from_u64(7);
    let w = uniform(&mut rng, SC_OUT * SC_IN * SC_K * SC_K, 0.5);
    let x = uniform(&mut rng, SC_IN * SC_HW * SC_HW, 1.0);
    let shape = [1, SC_IN, SC_HW, SC_HW];
    let raw = stdconv_fixture(&w).encode_to_vec();

    match tract_load(&raw, &shape) {
        Err(e) => eprintln!("raw StdConv fixture, tract error: {e}"),
        Ok(_) => panic!("tract unexpectedly loads the raw StdConv fixture"),
    }

    let (bytes, report) = prepared_bytes(&raw);
    eprintln!("StdConv report: {}", serde_json::to_string(&report).unwrap_or_default());
    assert_eq!(report.folded_batch_norms, 1);
    let prepared = ModelProto::decode(&bytes[..]).expect("decode");
    let graph = prepared.graph.as_ref().expect("graph");
    assert_eq!(graph.node.len(), 1, "only the Conv is left");
    assert_eq!(graph.node[0].op_type, "Conv");
    assert_eq!(graph.node[0].name, "/stem/conv/Conv");
    assert_eq!(
        graph.node[0].input[1], "/stem/conv/Reshape_1_output_0",
        "folded value keeps its name"
    );
    assert_eq!(graph.initializer.len(), 1, "the raw weight is gone, the standardised one is in");
    assert_eq!(prepared.opset_import, stdconv_fixture(&w).opset_import);

    let model = tract_load(&bytes, &shape).expect("tract loads the prepared StdConv fixture");
    let got = tract_run(&model, &shape, &x);
    assert_close(&got, &stdconv_reference(&x, &w), 1e-4);
}

// ---------------------------------------------------------------- fixture: DPT project readout

const RO_N: usize = 480; // patch tokens (24 x 20)
const RO_C: usize = 768;

#[derive(Clone, Copy, PartialEq)]
enum Readout {
    /// `x[:, 0]` as Gather, Expand to Shape(t), Concat([t, r], -1), Add(bias, MatMul).
    GatherShapeExpand,
    /// `x[:, 0]` as Slice + Squeeze, Expand to a Constant shape, Concat([r, t], 2), Add(MatMul, bias).
    SliceConstExpandSwapped,
}

fn readout_fixture(kind: Readout, w: &[f32], b: &[f32]) -> ModelProto {
    let s = "/scratch/act_postprocess1/readout_oper";
    let n = |k: &str| format!("{s}/{k}");
    let o = |k: &str| format!("{s}/{k}_output_0");
    let mut nodes = vec![
        const_i64(&n("Constant"), &[1], &[1]),
        const_i64(&n("Constant_1"), &[1], &[i64::MAX]),
        const_i64(&n("Constant_2"), &[1], &[1]),
        const_i64(&n("Constant_3"), &[1], &[1]),
        node(
            "Slice",
            &n("Slice"),
            &["tokens", &o("Constant"), &o("Constant_1"), &o("Constant_2"), &o("Constant_3")],
            &[&o("Slice")],
            vec![],
        ),
    ];
    let readout = match kind {
        Readout::GatherShapeExpand => {
            nodes.push(const_i64(&n("Constant_4"), &[], &[0]));
            nodes.push(node(
                "Gather",
                &n("Gather"),
                &["tokens", &o("Constant_4")],
                &[&o("Gather")],
                vec![a_int("axis", 1)],
            ));
            o("Gather")
        }
        Readout::SliceConstExpandSwapped => {
            nodes.push(const_i64(&n("Constant_4"), &[1], &[0]));
            nodes.push(const_i64(&n("Constant_5"), &[1], &[1]));
            nodes.push(const_i64(&n("Constant_6"), &[1], &[1]));
            nodes.push(const_i64(&n("Constant_7"), &[1], &[1]));
            nodes.push(node(
                "Slice",
                &n("Slice_1"),
                &["tokens", &o("Constant_4"), &o("Constant_5"), &o("Constant_6"), &o("Constant_7")],
                &[&o("Slice_1")],
                vec![],
            ));
            nodes.push(const_i64(&n("Constant_8"), &[1], &[1]));
            nodes.push(node(
                "Squeeze",
                &n("Squeeze"),
                &[&o("Slice_1"), &o("Constant_8")],
                &[&o("Squeeze")],
                vec![],
            ));
            o("Squeeze")
        }
    };
    nodes.push(const_i64(&n("Constant_9"), &[1], &[1]));
    nodes.push(node(
        "Unsqueeze",
        &n("Unsqueeze"),
        &[&readout, &o("Constant_9")],
        &[&o("Unsqueeze")],
        vec![],
    ));
    let shape_name = match kind {
        Readout::GatherShapeExpand => {
            nodes.push(node("Shape", &n("Shape"), &[&o("Slice")], &[&o("Shape")], vec![]));
            o("Shape")
        }
        Readout::SliceConstExpandSwapped => {
            nodes.push(const_i64(&n("Constant_10"), &[3], &[1, RO_N as i64, RO_C as i64]));
            o("Constant_10")
        }
    };
    nodes.push(node(
        "Expand",
        &n("Expand"),
        &[&o("Unsqueeze"), &shape_name],
        &[&o("Expand")],
        vec![],
    ));
    let (cat_inputs, axis) = match kind {
        Readout::GatherShapeExpand => ([o("Slice"), o("Expand")], -1),
        Readout::SliceConstExpandSwapped => ([o("Expand"), o("Slice")], 2),
    };
    nodes.push(node(
        "Concat",
        &n("Concat"),
        &[&cat_inputs[0], &cat_inputs[1]],
        &[&o("Concat")],
        vec![a_int("axis", axis)],
    ));
    let wname = "onnx::MatMul_1234";
    let bname = "scratch.act_postprocess1.readout_oper.project.0.bias";
    nodes.push(node(
        "MatMul",
        &format!("{s}/project/project.0/MatMul"),
        &[&o("Concat"), wname],
        &["/mm_out"],
        vec![],
    ));
    let add_inputs = match kind {
        Readout::GatherShapeExpand => [bname, "/mm_out"],
        Readout::SliceConstExpandSwapped => ["/mm_out", bname],
    };
    nodes.push(node(
        "Add",
        &format!("{s}/project/project.0/Add"),
        &add_inputs,
        &["/lin_out"],
        vec![],
    ));
    // F.gelu (exact) at opset 17: x * 0.5 * (1 + erf(x / sqrt(2)))
    let g = |k: &str| format!("{s}/project/project.1/{k}");
    let go = |k: &str| format!("{s}/project/project.1/{k}_output_0");
    nodes.push(const_f32(&g("Constant"), &[], &[std::f32::consts::SQRT_2]));
    nodes.push(node("Div", &g("Div"), &["/lin_out", &go("Constant")], &[&go("Div")], vec![]));
    nodes.push(node("Erf", &g("Erf"), &[&go("Div")], &[&go("Erf")], vec![]));
    nodes.push(const_f32(&g("Constant_1"), &[], &[1.0]));
    nodes.push(node("Add", &g("Add"), &[&go("Erf"), &go("Constant_1")], &[&go("Add")], vec![]));
    nodes.push(node("Mul", &g("Mul"), &["/lin_out", &go("Add")], &[&go("Mul")], vec![]));
    nodes.push(const_f32(&g("Constant_2"), &[], &[0.5]));
    nodes.push(node("Mul", &g("Mul_1"), &[&go("Mul"), &go("Constant_2")], &["features"], vec![]));
    let graph = GraphProto {
        name: "main_graph".into(),
        node: nodes,
        initializer: vec![
            raw_f32(bname, &[RO_C as i64], b),
            raw_f32(wname, &[2 * RO_C as i64, RO_C as i64], w),
        ],
        input: vec![value_info("tokens", &[1, RO_N as i64 + 1, RO_C as i64])],
        output: vec![value_info("features", &[1, RO_N as i64, RO_C as i64])],
        ..Default::default()
    };
    model_of(graph)
}

fn erf(x: f64) -> f64 {
    // Taylor series near 0, erfc continued fraction further out: accurate to ~1e-12.
    if x.abs() < 2.5 {
        let mut sum = x;
        let mut term = x;
        let x2 = x * x;
        for k in 1..200 {
            term *= -x2 / k as f64;
            let add = term / (2 * k + 1) as f64;
            sum += add;
            if add.abs() < 1e-17 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc continued fraction (Lentz), then erf = 1 - erfc
        let z = x.abs();
        let mut f = 0f64;
        for k in (1..200).rev() {
            f = (k as f64 / 2.0) / (z + f);
        }
        let erfc = (-z * z).exp() / std::f64::consts::PI.sqrt() / (z + f);
        x.signum() * (1.0 - erfc)
    }
}

fn readout_reference(kind: Readout, x: &[f32], w: &[f32], b: &[f32]) -> Vec<f64> {
    let (t_rows, r_rows) = match kind {
        Readout::GatherShapeExpand => (0, RO_C),
        Readout::SliceConstExpandSwapped => (RO_C, 0),
    };
    let r = &x[..RO_C];
    // the readout part is the same for every token
    let mut rpart = vec![0f64; RO_C];
    for c in 0..RO_C {
        for o in 0..RO_C {
            rpart[o] += r[c] as f64 * w[(r_rows + c) * RO_C + o] as f64;
        }
    }
    let mut y = vec![0f64; RO_N * RO_C];
    for tok in 0..RO_N {
        let t = &x[(tok + 1) * RO_C..(tok + 2) * RO_C];
        let acc = &mut y[tok * RO_C..(tok + 1) * RO_C];
        for c in 0..RO_C {
            let tv = t[c] as f64;
            let wrow = &w[(t_rows + c) * RO_C..(t_rows + c + 1) * RO_C];
            for o in 0..RO_C {
                acc[o] += tv * wrow[o] as f64;
            }
        }
        for o in 0..RO_C {
            let lin = acc[o] + rpart[o] + b[o] as f64;
            acc[o] = lin * 0.5 * (1.0 + erf(lin / std::f64::consts::SQRT_2));
        }
    }
    y
}

fn readout_case(kind: Readout, seed: u64) {
    let mut rng = StdRng::seed_from_u64(seed);
    let w = uniform(&mut rng, 2 * RO_C * RO_C, 0.05);
    let b = uniform(&mut rng, RO_C, 0.1);
    let x = uniform(&mut rng, (RO_N + 1) * RO_C, 1.0);
    let shape = [1, RO_N + 1, RO_C];
    let raw = readout_fixture(kind, &w, &b).encode_to_vec();

    match tract_load(&raw, &shape) {
        Err(e) => eprintln!("raw readout fixture, tract error: {e}"),
        Ok(_) => panic!("tract unexpectedly loads the raw readout fixture"),
    }

    let (bytes, report) = prepared_bytes(&raw);
    eprintln!("readout report: {}", serde_json::to_string(&report).unwrap_or_default());
    assert_eq!(report.rewritten_concat_matmuls, 1);
    let prepared = ModelProto::decode(&bytes[..]).expect("decode");
    let graph = prepared.graph.as_ref().expect("graph");
    assert!(!graph.node.iter().any(|n| n.op_type == "Concat" || n.op_type == "Expand"));
    assert_eq!(graph.node.iter().filter(|n| n.op_type == "MatMul").count(), 2);
    assert!(
        graph.node.iter().any(|n| n.output.iter().any(|o| o == "/mm_out")),
        "MatMul output name kept"
    );
    assert!(graph.node.iter().any(|n| n.name.ends_with("project.0/Add")), "bias Add kept");
    assert_eq!(graph.output[0].name, "features");

    let model = tract_load(&bytes, &shape).expect("tract loads the prepared readout fixture");
    let got = tract_run(&model, &shape, &x);
    assert_close(&got, &readout_reference(kind, &x, &w, &b), 1e-4);
}

#[test]
fn readout_gather_fixture_fails_raw_and_runs_prepared() {
    readout_case(Readout::GatherShapeExpand, 11);
}

#[test]
fn readout_slice_swapped_fixture_fails_raw_and_runs_prepared() {
    readout_case(Readout::SliceConstExpandSwapped, 12);
}

// ---------------------------------------------------------------- other behaviours

/// Conv + MatMul graph in the style edge-depth writes itself: nothing to do.
fn plain_fixture(rng: &mut StdRng) -> ModelProto {
    let nodes = vec![
        node(
            "Conv",
            "conv",
            &["input", "conv.weight", "conv.bias"],
            &["c"],
            vec![a_ints("kernel_shape", &[3, 3]), a_ints("pads", &[1, 1, 1, 1])],
        ),
        node("Relu", "relu", &["c"], &["r"], vec![]),
        node("Reshape", "flat", &["r", "flat.shape"], &["f"], vec![]),
        node("MatMul", "fc", &["f", "fc.weight"], &["m"], vec![]),
        node("Add", "fc_bias", &["m", "fc.bias"], &["output"], vec![]),
    ];
    let graph = GraphProto {
        name: "plain".into(),
        node: nodes,
        initializer: vec![
            raw_f32("conv.weight", &[4, 3, 3, 3], &uniform(rng, 108, 0.3)),
            raw_f32("conv.bias", &[4], &uniform(rng, 4, 0.1)),
            raw_i64("flat.shape", &[3], &[1, 4, -1]),
            raw_f32("fc.weight", &[16, 5], &uniform(rng, 80, 0.3)),
            raw_f32("fc.bias", &[5], &uniform(rng, 5, 0.1)),
        ],
        input: vec![value_info("input", &[1, 3, 4, 4])],
        output: vec![value_info("output", &[1, 4, 5])],
        ..Default::default()
    };
    model_of(graph)
}

#[test]
fn plain_graph_passes_through_unchanged() {
    let mut rng = StdRng::seed_from_u64(3);
    let raw = plain_fixture(&mut rng).encode_to_vec();
    let (bytes, report) = prepare_to_bytes(&raw).expect("prepare");
    assert!(report.is_noop(), "{report:?}");
    assert_eq!(bytes, raw);
    let x = uniform(&mut rng, 48, 1.0);
    let a = tract_run(&tract_load(&raw, &[1, 3, 4, 4]).expect("raw loads"), &[1, 3, 4, 4], &x);
    let b =
        tract_run(&tract_load(&bytes, &[1, 3, 4, 4]).expect("prepared loads"), &[1, 3, 4, 4], &x);
    assert_eq!(a, b);
}

#[test]
fn prepare_is_idempotent() {
    let mut rng = StdRng::seed_from_u64(5);
    let w = uniform(&mut rng, SC_OUT * SC_IN * SC_K * SC_K, 0.5);
    let (once, _) = prepare_to_bytes(&stdconv_fixture(&w).encode_to_vec()).expect("first");
    let (twice, report) = prepare_to_bytes(&once).expect("second");
    assert!(report.is_noop(), "{report:?}");
    assert_eq!(once, twice);

    let w = uniform(&mut rng, 2 * RO_C * RO_C, 0.05);
    let b = uniform(&mut rng, RO_C, 0.1);
    let (once, _) =
        prepare_to_bytes(&readout_fixture(Readout::GatherShapeExpand, &w, &b).encode_to_vec())
            .expect("first");
    let (twice, report) = prepare_to_bytes(&once).expect("second");
    assert!(report.is_noop(), "{report:?}");
    assert_eq!(once, twice);
}

#[test]
fn unfoldable_node_is_left_alone() {
    // Sin over a constant: the folder does not know Sin; Cast to float16 it does not handle.
    let nodes = vec![
        const_f32("/Constant", &[3], &[0.1, 0.2, 0.3]),
        node("Sin", "/Sin", &["/Constant_output_0"], &["/Sin_output_0"], vec![]),
        node("Cast", "/Cast", &["/Constant_output_0"], &["/Cast_output_0"], vec![a_int("to", 10)]),
        node("Cast", "/Cast_1", &["/Cast_output_0"], &["/Cast_1_output_0"], vec![a_int("to", 1)]),
        node("Add", "/Add", &["input", "/Sin_output_0"], &["/Add_output_0"], vec![]),
        node("Add", "/Add_1", &["/Add_output_0", "/Cast_1_output_0"], &["output"], vec![]),
    ];
    let graph = GraphProto {
        name: "g".into(),
        node: nodes,
        input: vec![value_info("input", &[3])],
        output: vec![value_info("output", &[3])],
        ..Default::default()
    };
    let raw = model_of(graph).encode_to_vec();
    let (bytes, report) = prepared_bytes(&raw);
    let graph = ModelProto::decode(&bytes[..]).expect("decode").graph.expect("graph");
    let ops: Vec<&str> = graph.node.iter().map(|n| n.op_type.as_str()).collect();
    assert_eq!(ops, ["Sin", "Cast", "Cast", "Add", "Add"], "only the Constant was folded");
    assert_eq!(report.folded_nodes, 1);
    assert_eq!(report.unfolded_constant_nodes, ["/Sin", "/Cast"]);
    assert_eq!(graph.initializer.len(), 1);
    assert_eq!(graph.initializer[0].name, "/Constant_output_0");
    let model = tract_load(&bytes, &[3]).expect("tract loads");
    let got = tract_run(&model, &[3], &[1.0, 2.0, 3.0]);
    let want: Vec<f64> = [0.1f32, 0.2, 0.3]
        .iter()
        .zip([1.0, 2.0, 3.0])
        .map(|(&c, x)| x + (c as f64).sin() + c as f64)
        .collect();
    assert_close(&got, &want, 1e-3);
}

#[test]
fn impossible_reshape_is_an_error_naming_the_node() {
    let nodes = vec![
        const_i64("/Constant", &[2], &[4, 4]),
        node("Reshape", "/blocks.0/Reshape", &["w", "/Constant_output_0"], &["/r"], vec![]),
        node("Add", "/Add", &["input", "/r"], &["output"], vec![]),
    ];
    let graph = GraphProto {
        name: "g".into(),
        node: nodes,
        initializer: vec![raw_f32("w", &[2, 3], &[0.0; 6])],
        input: vec![value_info("input", &[4, 4])],
        output: vec![value_info("output", &[4, 4])],
        ..Default::default()
    };
    let mut model = model_of(graph);
    match prepare(&mut model) {
        Err(crate::Error::Prepare(msg)) => {
            assert!(msg.contains("/blocks.0/Reshape"), "{msg}");
            assert!(msg.contains("Reshape"), "{msg}");
        }
        other => panic!("expected Error::Prepare, got {other:?}"),
    }
    assert!(matches!(prepare_bytes(b"\xff\xff not onnx"), Err(crate::Error::Prepare(_))));
    let mut no_graph = ModelProto::default();
    assert!(matches!(prepare(&mut no_graph), Err(crate::Error::Prepare(_))));
}

#[test]
fn graph_outputs_are_never_removed() {
    // a graph output computed from constants only, and a dead branch
    let nodes = vec![
        const_i64("/Constant", &[2], &[2, 3]),
        node("Reshape", "/Reshape", &["w", "/Constant_output_0"], &["const_out"], vec![]),
        node("Relu", "/dead", &["input"], &["/dead_out"], vec![]),
        node("Relu", "/Relu", &["input"], &["output"], vec![]),
    ];
    let graph = GraphProto {
        name: "g".into(),
        node: nodes,
        initializer: vec![raw_f32("w", &[6], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])],
        input: vec![value_info("input", &[3])],
        output: vec![value_info("output", &[3]), value_info("const_out", &[2, 3])],
        ..Default::default()
    };
    let mut model = model_of(graph);
    let report = prepare(&mut model).expect("prepare");
    let graph = model.graph.expect("graph");
    let names: Vec<&str> = graph.node.iter().map(|n| n.name.as_str()).collect();
    assert_eq!(names, ["/Reshape", "/Relu"]);
    assert_eq!(report.removed_nodes, 1);
    assert_eq!(graph.output.len(), 2);
}

// ---------------------------------------------------------------- folder unit checks

fn t_f32(shape: &[usize], v: &[f32]) -> Option<Rc<tensor::Tensor>> {
    Some(Rc::new(tensor::Tensor::f32(shape.to_vec(), v.to_vec())))
}

fn t_i64(shape: &[usize], v: &[i64]) -> Option<Rc<tensor::Tensor>> {
    Some(Rc::new(tensor::Tensor::i64(shape.to_vec(), v.to_vec())))
}

fn eval1(n: &NodeProto, inputs: &[Option<Rc<tensor::Tensor>>]) -> tensor::Tensor {
    fold::eval(n, inputs).expect("valid").expect("handled").remove(0)
}

#[test]
fn folder_semantics() {
    let x: Vec<f32> = (0..24).map(|i| i as f32).collect();
    // Reshape with 0 and -1
    let r = eval1(
        &node("Reshape", "r", &["a", "b"], &["o"], vec![]),
        &[t_f32(&[2, 3, 4], &x), t_i64(&[2], &[0, -1])],
    );
    assert_eq!(r.shape, [2, 12]);
    // Slice with negative step and clamped ends
    let s = eval1(
        &node("Slice", "s", &["a", "b", "c", "d", "e"], &["o"], vec![]),
        &[
            t_f32(&[2, 3, 4], &x),
            t_i64(&[1], &[-1]),
            t_i64(&[1], &[i64::MIN]),
            t_i64(&[1], &[2]),
            t_i64(&[1], &[-2]),
        ],
    );
    assert_eq!(s.shape, [2, 3, 2]);
    assert_eq!(
        s.data,
        tensor::Data::F32(vec![3., 1., 7., 5., 11., 9., 15., 13., 19., 17., 23., 21.])
    );
    // Transpose
    let t = eval1(
        &node("Transpose", "t", &["a"], &["o"], vec![a_ints("perm", &[2, 0, 1])]),
        &[t_f32(&[2, 3, 4], &x)],
    );
    assert_eq!(t.shape, [4, 2, 3]);
    assert_eq!(&t.as_f64s()[..4], &[0., 4., 8., 12.]);
    // Broadcasting Sub
    let b = eval1(
        &node("Sub", "b", &["a", "b"], &["o"], vec![]),
        &[t_f32(&[2, 1], &[10., 20.]), t_f32(&[3], &[1., 2., 3.])],
    );
    assert_eq!(b.shape, [2, 3]);
    assert_eq!(b.data, tensor::Data::F32(vec![9., 8., 7., 19., 18., 17.]));
    // Gather with a negative index on axis 1
    let g = eval1(
        &node("Gather", "g", &["a", "b"], &["o"], vec![a_int("axis", 1)]),
        &[t_f32(&[2, 3, 4], &x), t_i64(&[], &[-1])],
    );
    assert_eq!(g.shape, [2, 4]);
    assert_eq!(g.as_f64s(), [8., 9., 10., 11., 20., 21., 22., 23.]);
    // Unsqueeze, attribute form (opset < 13)
    let u = eval1(
        &node("Unsqueeze", "u", &["a"], &["o"], vec![a_ints("axes", &[0, -1])]),
        &[t_f32(&[3], &[1., 2., 3.])],
    );
    assert_eq!(u.shape, [1, 3, 1]);
    // Range, ConstantOfShape, Expand
    let rg = eval1(
        &node("Range", "r", &["a", "b", "c"], &["o"], vec![]),
        &[t_i64(&[], &[10]), t_i64(&[], &[0]), t_i64(&[], &[-3])],
    );
    assert_eq!(rg.data, tensor::Data::I64(vec![10, 7, 4, 1]));
    let c = eval1(
        &node(
            "ConstantOfShape",
            "c",
            &["a"],
            &["o"],
            vec![a_tensor("value", raw_i64("", &[1], &[7]))],
        ),
        &[t_i64(&[1], &[2])],
    );
    assert_eq!(c.data, tensor::Data::I64(vec![7, 7]));
    let e = eval1(
        &node("Expand", "e", &["a", "b"], &["o"], vec![]),
        &[t_f32(&[3, 1], &[1., 2., 3.]), t_i64(&[2], &[1, 2])],
    );
    assert_eq!(e.shape, [3, 2]);
    assert_eq!(e.data, tensor::Data::F32(vec![1., 1., 2., 2., 3., 3.]));
    // inference-mode BatchNormalization
    let bn = eval1(
        &node(
            "BatchNormalization",
            "bn",
            &["x", "s", "b", "m", "v"],
            &["o"],
            vec![a_float("epsilon", 0.0)],
        ),
        &[
            t_f32(&[1, 2, 2], &[1., 2., 3., 4.]),
            t_f32(&[2], &[2., 1.]),
            t_f32(&[2], &[0., 1.]),
            t_f32(&[2], &[1., 3.]),
            t_f32(&[2], &[4., 1.]),
        ],
    );
    assert_eq!(bn.data, tensor::Data::F32(vec![0., 1., 1., 2.]));
    // training-mode BatchNormalization running outputs
    let outs = fold::eval(
        &node(
            "BatchNormalization",
            "bn",
            &["x", "s", "b", "m", "v"],
            &["y", "rm", "rv"],
            vec![a_float("epsilon", 0.0), a_float("momentum", 0.5), a_int("training_mode", 1)],
        ),
        &[
            t_f32(&[2, 1], &[1., 3.]),
            t_f32(&[1], &[1.]),
            t_f32(&[1], &[0.]),
            t_f32(&[1], &[0.]),
            t_f32(&[1], &[1.]),
        ],
    )
    .expect("valid")
    .expect("handled");
    assert_eq!(outs[0].data, tensor::Data::F32(vec![-1., 1.]));
    assert_eq!(outs[1].data, tensor::Data::F32(vec![1.]));
    assert_eq!(outs[2].data, tensor::Data::F32(vec![1.]));
    // errors
    assert!(fold::eval(
        &node("Gather", "g", &["a", "b"], &["o"], vec![]),
        &[t_f32(&[2], &[1., 2.]), t_i64(&[], &[2])]
    )
    .is_err());
    assert!(fold::resolve_reshape(&[2, 3], &[-1, -1], false).is_err());
}

#[test]
fn reduce_mean_folds_with_axes_as_attribute_or_input() {
    let x: Vec<f32> = (0..12).map(|i| i as f32).collect();
    // opset 13-17: axes attribute; keepdims 0
    let r = eval1(
        &node(
            "ReduceMean",
            "m",
            &["a"],
            &["o"],
            vec![a_ints("axes", &[0, 2]), a_int("keepdims", 0)],
        ),
        &[t_f32(&[2, 3, 2], &x)],
    );
    assert_eq!(r.shape, [3]);
    // mean over [i, :, k] of 0..12 laid out [2, 3, 2]: channel 0 = (0 + 1 + 6 + 7) / 4
    assert_eq!(r.data, tensor::Data::F32(vec![3.5, 5.5, 7.5]));
    // opset 18: axes input, keepdims by default, a negative axis
    let r = eval1(
        &node("ReduceMean", "m", &["a", "axes"], &["o"], vec![]),
        &[t_f32(&[2, 3, 2], &x), t_i64(&[1], &[-1])],
    );
    assert_eq!(r.shape, [2, 3, 1]);
    assert_eq!(r.data, tensor::Data::F32(vec![0.5, 2.5, 4.5, 6.5, 8.5, 10.5]));
    // no axes: every axis
    let r = eval1(&node("ReduceMean", "m", &["a"], &["o"], vec![]), &[t_f32(&[2, 3, 2], &x)]);
    assert_eq!((r.shape.clone(), r.data), (vec![1, 1, 1], tensor::Data::F32(vec![5.5])));
}

/// `Gemm(x, W^T, C; alpha, beta, transB = 1)` as onnxsim leaves `nn.Linear`: prepared, it is
/// a MatMul with the transposed, scaled weight and an Add, and tract computes the same values.
#[test]
fn a_gemm_with_a_constant_weight_becomes_matmul_and_add() {
    let (m, k, n) = (4usize, 6usize, 5usize);
    let mut rng = StdRng::seed_from_u64(11);
    let w = uniform(&mut rng, n * k, 1.0);
    let c = uniform(&mut rng, n, 1.0);
    let x = uniform(&mut rng, m * k, 1.0);
    let (alpha, beta) = (0.5f32, 2.0f32);
    let graph = GraphProto {
        name: "gemm".into(),
        node: vec![node(
            "Gemm",
            "fc",
            &["x", "w", "c"],
            &["y"],
            vec![a_float("alpha", alpha), a_float("beta", beta), a_int("transB", 1)],
        )],
        initializer: vec![raw_f32("w", &[n as i64, k as i64], &w), raw_f32("c", &[n as i64], &c)],
        input: vec![value_info("x", &[m as i64, k as i64])],
        output: vec![value_info("y", &[m as i64, n as i64])],
        ..Default::default()
    };
    let (bytes, report) = prepared_bytes(&model_of(graph).encode_to_vec());
    assert_eq!(report.rewritten_gemms, 1, "{report:?}");
    let prepared = ModelProto::decode(&bytes[..]).unwrap();
    let ops: Vec<&str> =
        prepared.graph.as_ref().unwrap().node.iter().map(|n| n.op_type.as_str()).collect();
    assert_eq!(ops, ["MatMul", "Add"]);
    let want: Vec<f64> = (0..m * n)
        .map(|i| {
            let (r, j) = (i / n, i % n);
            let dot: f64 = (0..k).map(|t| x[r * k + t] as f64 * w[j * k + t] as f64).sum();
            alpha as f64 * dot + beta as f64 * c[j] as f64
        })
        .collect();
    let plan = tract_load(&bytes, &[m, k]).expect("prepared Gemm loads");
    assert_close(&tract_run(&plan, &[m, k], &x), &want, 1e-5);
}

/// The TorchScript exporter's shape arithmetic on an activation: `Reshape(x, Concat(Gather(
/// Shape(x), 0), [-1]))`. With the input size fixed, the Shape becomes a constant, the chain
/// folds, and the Reshape reads a constant shape (which the fusion rules need).
#[test]
fn shapes_of_activations_fold_when_the_input_size_is_fixed() {
    let graph = GraphProto {
        name: "shapes".into(),
        node: vec![
            node("Relu", "act", &["x"], &["a"], vec![]),
            node("Shape", "shape", &["a"], &["s"], vec![]),
            const_i64("/c0", &[], &[0]),
            node("Gather", "batch", &["s", "/c0_output_0"], &["b"], vec![a_int("axis", 0)]),
            const_i64("/axes", &[1], &[0]),
            node("Unsqueeze", "unsq", &["b", "/axes_output_0"], &["b1"], vec![]),
            const_i64("/rest", &[1], &[-1]),
            node("Concat", "cat", &["b1", "/rest_output_0"], &["target"], vec![a_int("axis", 0)]),
            node("Reshape", "flat", &["a", "target"], &["y"], vec![]),
        ],
        input: vec![value_info("x", &[1, 3, 4, 4])],
        output: vec![value_info("y", &[1, 48])],
        ..Default::default()
    };
    let (bytes, report) = prepared_bytes(&model_of(graph).encode_to_vec());
    assert_eq!(report.folded_shapes, 1, "{report:?}");
    let prepared = ModelProto::decode(&bytes[..]).unwrap();
    let g = prepared.graph.as_ref().unwrap();
    let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
    assert_eq!(ops, ["Relu", "Reshape"], "the shape chain folded away");
    assert!(g.initializer.iter().any(|i| i.name == g.node[1].input[1]), "a constant shape");
    let x: Vec<f32> = (0..48).map(|i| i as f32 - 20.0).collect();
    let plan = tract_load(&bytes, &[1, 3, 4, 4]).expect("loads");
    let want: Vec<f64> = x.iter().map(|&v| v.max(0.0) as f64).collect();
    assert_close(&tract_run(&plan, &[1, 3, 4, 4], &x), &want, 0.0);
}
