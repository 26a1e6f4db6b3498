//! Writes ONNX seeds: `seed_onnx DIR` the small graphs kept in git (a foreign model: one conv
//! and an activation; a QDQ conv with 16-bit activations in ONNX Runtime's contrib domain, with
//! int8 or int16 weights), `seed_onnx --real DIR` the micro MonoFormer (700 KB, scripts/fuzz puts it
//! in its working corpus beside `edge-depth models build --config tiny`).

use edge_depth_models::graph::{Attr, Graph};
use prost::Message;

fn foreign(tail: &str) -> Vec<u8> {
    let mut g = Graph::default();
    let x = g.input("image", &[1, 3, 32, 32]);
    let w = g.weight("w", &[1, 3, 1, 1], vec![0.3, 0.3, 0.4]);
    let y = g.node(
        "Conv",
        "conv",
        &[&x.name, &w.name],
        vec![("kernel_shape", Attr::Ints(vec![1, 1]))],
        vec![1, 1, 32, 32],
    );
    let y = g.node(tail, "act", &[&y.name], vec![], vec![1, 1, 32, 32]);
    g.output(&y);
    edge_depth_models::encode(&g.into_model("foreign", vec![]))
}

/// `Conv(DQ(Q(x)), DQ(W))` with int16 activation codes (contrib-domain pair) and int8 weights,
/// or int16 weights (contrib-domain, one code past the balanced split: the channel of ones).
fn qdq16(wide_weights: bool) -> Vec<u8> {
    use tract_onnx::pb::{tensor_proto::DataType, NodeProto, OperatorSetIdProto, TensorProto};
    let mut model = tract_onnx::pb::ModelProto::decode(&foreign("Relu")[..]).unwrap();
    let g = model.graph.as_mut().unwrap();
    let tensor = |name: &str, data_type: DataType, dims: Vec<i64>, raw_data: Vec<u8>| TensorProto {
        name: name.into(),
        data_type: data_type as i32,
        dims,
        raw_data,
        ..Default::default()
    };
    g.initializer.retain(|t| t.name != "w");
    g.initializer.extend([
        tensor("x_scale", DataType::Float, vec![], (1.0f32 / 4096.0).to_le_bytes().to_vec()),
        tensor("x_zero", DataType::Int16, vec![], 0i16.to_le_bytes().to_vec()),
    ]);
    if wide_weights {
        let codes: Vec<u8> =
            [24000i16, 24000, 32767].iter().flat_map(|c| c.to_le_bytes()).collect();
        g.initializer.extend([
            tensor("w_q", DataType::Int16, vec![1, 3, 1, 1], codes),
            tensor("w_scale", DataType::Float, vec![1], (0.4f32 / 32767.0).to_le_bytes().to_vec()),
        ]);
    } else {
        g.initializer.extend([
            tensor("w_q", DataType::Int8, vec![1, 3, 1, 1], vec![40, 40, 53]),
            tensor("w_scale", DataType::Float, vec![1], (0.4f32 / 53.0).to_le_bytes().to_vec()),
        ]);
    }
    let weight_domain = if wide_weights { "com.microsoft" } else { "" };
    let node = |op: &str, inputs: &[&str], output: &str, domain: &str| NodeProto {
        op_type: op.into(),
        name: output.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        domain: domain.into(),
        ..Default::default()
    };
    let pairs = [
        node("QuantizeLinear", &["image", "x_scale", "x_zero"], "x_q", "com.microsoft"),
        node("DequantizeLinear", &["x_q", "x_scale", "x_zero"], "x_dq", "com.microsoft"),
        node("DequantizeLinear", &["w_q", "w_scale"], "w", weight_domain),
    ];
    for n in &mut g.node {
        for i in &mut n.input {
            if i == "image" {
                *i = "x_dq".into();
            }
        }
    }
    g.node.splice(0..0, pairs);
    model.opset_import.push(OperatorSetIdProto { domain: "com.microsoft".into(), version: 1 });
    prost::Message::encode_to_vec(&model)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let first = args.next().ok_or("usage: seed_onnx [--real] DIR")?;
    if first == "--real" {
        let dir = args.next().ok_or("usage: seed_onnx --real DIR")?;
        std::fs::create_dir_all(&dir)?;
        std::fs::write(
            format!("{dir}/micro_monoformer_32x32.onnx"),
            edge_depth_fuzz::micro_monoformer()?,
        )?;
        return Ok(());
    }
    std::fs::create_dir_all(&first)?;
    std::fs::write(format!("{first}/foreign_conv_relu.onnx"), foreign("Relu"))?;
    std::fs::write(format!("{first}/foreign_conv_sigmoid.onnx"), foreign("Sigmoid"))?;
    std::fs::write(format!("{first}/qdq16_conv_relu.onnx"), qdq16(false))?;
    std::fs::write(format!("{first}/qdq16w_conv_relu.onnx"), qdq16(true))?;
    Ok(())
}
