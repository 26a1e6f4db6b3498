//! Writes ONNX seeds: `seed_onnx DIR` the small graphs kept in git (a foreign model: one conv
//! and an activation), `seed_onnx --real DIR` the micro MonoFormer (700 KB, scripts/fuzz puts it
//! in its working corpus beside `edge-depth models build --config tiny`).

use edge_depth_models::graph::{Attr, Graph};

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
    Ok(())
}
