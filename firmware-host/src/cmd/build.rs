//! `edge-depth models build`: write a MonoFormer graph as ONNX.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Args;

use edge_depth_runtime as rt;

use crate::parse_size;
use edge_depth_models as models;

#[derive(Args)]
pub struct BuildArgs {
    /// hybrid, vit or tiny.
    #[arg(long, default_value = "tiny")]
    pub config: String,
    /// Input size WxH (multiples of 32); defaults to the configuration's.
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// Checkpoint in safetensors, keyed by the official MonoFormer names.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Seed of the documented initialisation when no --weights is given.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// fp32, or fp16: weights stored as IEEE half behind Cast nodes (half the file; f32 compute).
    #[arg(long, default_value = "fp32", value_parser = ["fp32", "fp16"])]
    pub precision: String,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args)]
pub struct ConfigArgs {
    /// hybrid, vit or tiny.
    #[arg(long, default_value = "tiny")]
    pub config: String,
    /// Input size WxH (multiples of 32); defaults to the configuration's.
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
}

fn preset(name: &str, size: Option<(usize, usize)>) -> Result<models::Config> {
    let mut config = models::Config::preset(name)?;
    if let Some((w, h)) = size {
        config = config.with_size(w, h);
    }
    config.validate()?;
    Ok(config)
}

pub fn config(a: ConfigArgs) -> Result<ExitCode> {
    let config = preset(&a.config, a.size)?;
    out!("{}", serde_json::to_string_pretty(&config)?);
    Ok(ExitCode::SUCCESS)
}

pub fn build(a: BuildArgs) -> Result<ExitCode> {
    let config = preset(&a.config, a.size)?;
    let (weights, label) = match &a.weights {
        Some(p) => (models::Weights::from_safetensors(p)?, format!("safetensors:{}", p.display())),
        None => (models::Weights::seeded(a.seed), format!("seed:{}", a.seed)),
    };
    let built = models::build(&config, weights, &label)?;
    let mut model = built.model;
    if a.precision == "fp16" {
        let r = edge_depth_calibration::fp16::to_fp16_storage(&mut model)?;
        eprintln!(
            "fp16: {} tensors ({:.2}M values) stored as half, largest relative rounding {:.1e}, {} subnormal, {} saturated",
            r.converted_tensors,
            r.converted_values as f64 / 1e6,
            r.max_relative_error,
            r.subnormal_values,
            r.saturated_values
        );
    }
    let bytes = models::encode(&model);
    rt::atomic::write_atomic(&a.out, &bytes)?;
    eprintln!(
        "wrote {} ({} {}x{}, {:.2}M parameters, {:.1} GFLOPs, {:.1} MB)",
        a.out.display(),
        config.name,
        config.width,
        config.height,
        built.counts.parameters as f64 / 1e6,
        built.counts.gflops(),
        bytes.len() as f64 / 1e6
    );
    Ok(ExitCode::SUCCESS)
}
