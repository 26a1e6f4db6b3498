//! `edge-depth info`: describe a model and its calibration manifest.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;

use edge_depth_runtime as rt;

use crate::{display, parse_size};
use edge_depth_models as models;

#[derive(Args)]
pub struct InfoArgs {
    pub model: PathBuf,
    /// Count compute at this size when the model's input size is symbolic.
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    #[arg(long)]
    pub json: bool,
    /// Write the graph tract runs (after preparation, int8 lowering and fusions) to this ONNX
    /// file.
    #[arg(long, value_name = "PATH")]
    pub write_graph: Option<PathBuf>,
    #[command(flatten)]
    pub kernels: super::KernelArgs,
}

pub fn info(a: InfoArgs) -> Result<ExitCode> {
    let model = rt::model::load_model(&a.model)?;
    let manifest_path = edge_depth_calibration::manifest::Manifest::path_for(&a.model);
    let manifest = if manifest_path.exists() {
        let m = edge_depth_calibration::manifest::Manifest::read(&manifest_path)?;
        let bytes = std::fs::read(&a.model).with_context(|| display(&a.model))?;
        m.verify(&manifest_path, &bytes)?;
        Some(m)
    } else {
        None
    };
    let info = rt::inspect::inspect(&model, a.size)?;
    // The plan tract would run at this size: which kernels, and which layers are integer.
    let session = match info.analysed_size {
        Some(size) => {
            let opts = rt::session::SessionOptions {
                write_graph: a.write_graph.clone(),
                ..a.kernels.session_options(1, Some(size))
            };
            Some(rt::session::Session::new(&model, &opts)?)
        }
        None => None,
    };
    if a.json {
        let mut v = serde_json::to_value(&info)?;
        let (mean, std) = model.normalisation()?;
        v["normalisation"] = serde_json::json!({ "mean": mean, "std": std });
        if let Some(s) = &session {
            v["kernels"] = serde_json::to_value(s.kernels())?;
            v["int8_layers"] = serde_json::to_value(&s.int8)?;
            v["int8_isa"] = serde_json::Value::from(s.int8_isa.map(|i| i.name()));
            v["kernels"] = serde_json::Value::from(s.isa.name());
            v["cpu"] = serde_json::Value::from(edge_depth_kernels::isa::cpu_model());
            v["f16_compute"] = serde_json::Value::from(s.f16);
            v["arithmetic"] = serde_json::Value::from(s.arithmetic());
        }
        out!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(ExitCode::SUCCESS);
    }
    let mut out = String::new();
    use std::fmt::Write as _;
    writeln!(out, "model:      {} ({:.1} MB)", info.path, info.file_bytes as f64 / 1e6)?;
    writeln!(out, "precision:  {}", info.precision)?;
    for i in &info.inputs {
        writeln!(out, "input:      {} {}", i.name, i.shape)?;
    }
    let (mean, std) = model.normalisation()?;
    if mean == [0.0; 3] && std == [1.0; 3] {
        writeln!(out, "frames:     RGB / 255, not normalised")?;
    } else {
        writeln!(out, "frames:     (RGB / 255 - mean {mean:?}) / std {std:?}")?;
    }
    for o in &info.outputs {
        writeln!(out, "output:     {} {}", o.name, o.shape)?;
    }
    writeln!(out, "parameters: {} ({:.2}M)", info.parameters, info.parameters as f64 / 1e6)?;
    if let Some(resnet) = info
        .metadata
        .get(models::meta::RESNET_PARAMETERS)
        .and_then(|v| v.parse::<u64>().ok())
        .filter(|&r| r > 0)
    {
        writeln!(
            out,
            "            {:.2}M outside the weight-standardised ResNet ({:.2}M), as a constant-folded export counts",
            info.parameters.saturating_sub(resnet) as f64 / 1e6,
            resnet as f64 / 1e6
        )?;
    }
    match (info.gflops, info.analysed_size) {
        (Some(g), Some((w, h))) => {
            writeln!(out, "compute:    {g:.1} GFLOPs at {w}x{h} (2 per multiply-add)")?
        }
        _ => writeln!(out, "compute:    unknown (symbolic input size: pass --size WxH)")?,
    }
    if let Some(cfg) = info.metadata.get(models::meta::CONFIG) {
        if let Ok(c) = serde_json::from_str::<models::Config>(cfg) {
            writeln!(out, "config:     {}", c.name)?;
        }
    }
    if let Some(w) = info.metadata.get(models::meta::WEIGHTS) {
        writeln!(out, "weights:    {w}")?;
    }
    if let Some(m) = &manifest {
        writeln!(
            out,
            "calibration: {} on {} frames, {} nodes int8, {} float (manifest {})",
            m.method,
            m.calibration_frames.len(),
            m.quantized_nodes.len(),
            m.excluded_nodes.len(),
            manifest_path.display()
        )?;
    }
    let prep = &model.prepare_report;
    if prep.is_noop() {
        writeln!(out, "prepared:   nothing to rewrite")?;
    } else {
        writeln!(
            out,
            "prepared:   folded {} constant nodes ({} BatchNorms), rewrote {} Gemms as MatMul and {} concat+MatMul readouts, {} -> {} nodes",
            prep.folded_nodes, prep.folded_batch_norms, prep.rewritten_gemms, prep.rewritten_concat_matmuls, prep.nodes_before, prep.nodes_after
        )?;
    }
    if let Some(s) = &session {
        match s.int8_isa {
            Some(isa) => writeln!(
                out,
                "int8 path:  {} Conv{} + {} MatMul on integer kernels ({}{}), {} bias Adds and {} Relus fused, {} Q/DQ pairs around float ops computed exactly",
                s.int8.convs,
                match s.int8.wide_weight_convs {
                    0 => String::new(),
                    n => format!(" ({n} with 16-bit weights, as two int8 planes)"),
                },
                s.int8.matmuls,
                isa.name(),
                match s.int8.six_bit_weight_products {
                    0 => String::new(),
                    n => format!("; {n} with 6-bit weights"),
                },
                s.int8.fused_bias_adds,
                s.int8.fused_relus,
                s.int8.quant_dequants
            )?,
            None if info.precision == "int8" => writeln!(out, "int8 path:  QDQ layers run in f32 through tract (--int8 float, or no VNNI / dotprod on this CPU)")?,
            None => {}
        }
        if s.f16 {
            let convs = if s.fused.float_convs > 0 && rt::half::f16_conv_tiles() {
                "stride-1 convolutions on our f16 tiles, the other products on tract's half kernels"
            } else {
                "on tract's half kernels"
            };
            writeln!(out, "fp16 path:  f16 products ({convs}; kernels: below); norms, attention, resize and element-wise ops in f32")?;
        } else if info.precision == "fp16" {
            writeln!(out, "fp16 path:  weights stored as half, widened to f32 at load (f32 kernels; f16 compute needs an aarch64 core with FEAT_FP16)")?;
        }
        if let Some(why) = &s.f16_fallback {
            writeln!(out, "            f16 compute refused by tract, f32 instead: {why}")?;
        }
        writeln!(out, "arithmetic: {}", s.arithmetic())?;
        writeln!(
            out,
            "cpu:        {}; every op of ours on the {} kernels ({}=<family> picks another: {})",
            edge_depth_kernels::isa::cpu_model(),
            s.isa.name(),
            edge_depth_kernels::isa::KERNELS_VAR,
            edge_depth_kernels::Isa::supported()
                .iter()
                .map(|i| i.name())
                .collect::<Vec<_>>()
                .join(", ")
        )?;
        let f = &s.fused;
        match &f.fallback {
            Some(why) => writeln!(out, "fused ops:  none: tract refused the fused graph ({why})")?,
            None => writeln!(
                out,
                "fused ops:  {} attentions, {} resizes ({} inside an int8 conv), {} group norms, {} layer norms ({} inside an int8 product), {} gated channel transforms, {} max pools, {} float convolutions; into int8 ops: {} GELUs, {} residual Adds, {} input Relus",
                f.attentions, f.resizes, f.resizes_into_conv, f.group_norms, f.layer_norms, f.layer_norms_into_matmul, f.gcts, f.max_pools, f.float_convs, f.gelus_in_matmul, f.residuals_in_matmul, f.relus_into_conv
            )?,
        }
        if f.absorbed_quant_dequants > 0 {
            writeln!(
                out,
                "            {} Q/DQ pairs of the file sit inside fused norms and attentions, which compute in f32 without their rounding",
                f.absorbed_quant_dequants
            )?;
        }
        for (node, why) in &s.int8.left_to_tract {
            writeln!(out, "            left to tract: {node}: {why}")?;
        }
        writeln!(out, "kernels:")?;
        for k in s.kernels() {
            writeln!(out, "  {:<24} {:>4} x {}", k.op, k.nodes, k.kernel)?;
        }
    }
    writeln!(out, "ops:")?;
    let mut ops: Vec<_> = info.op_histogram.iter().collect();
    ops.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
    for (op, n) in ops {
        writeln!(out, "  {op:<24} {n}")?;
    }
    crate::write_stdout(&out);
    Ok(ExitCode::SUCCESS)
}
