//! `edge-depth bench`: latency and memory on a fixed input.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;

use edge_depth_runtime as rt;

use crate::{display, parse_size, progress_bar};

#[derive(Args)]
pub struct BenchArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Quantized layers: auto (integer kernels where the CPU has VNNI), int8, or float (tract's QDQ path).
    #[arg(long, default_value = "auto")]
    pub int8: rt::quantized::Int8Path,
    /// Run attention and resize on tract's own ops instead of the fused ones.
    #[arg(long)]
    pub no_fuse: bool,
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// One JSON object on stdout instead of text.
    #[arg(long)]
    pub json: bool,
    /// Also time every node over this many runs and report the time per op type.
    #[arg(long, value_name = "RUNS", num_args = 0..=1, default_missing_value = "1")]
    pub profile: Option<usize>,
    /// With --profile: also list this many slowest nodes.
    #[arg(long, default_value_t = 0)]
    pub slowest: usize,
}

pub fn bench(a: BenchArgs) -> Result<ExitCode> {
    let model = rt::model::load_model(&a.model)?;
    let stored = rt::inspect::precision_of(&model.proto);
    let session = rt::session::Session::new(&model, &rt::session::SessionOptions { threads: a.threads, size: a.size, int8: a.int8, fuse: !a.no_fuse })
        .with_context(|| format!("loading {}", display(&a.model)))?;
    drop(model);
    // Say how an int8 file really ran: on the integer kernels, or folded back to f32 by tract.
    let precision = match (stored, session.int8_isa) {
        ("int8", Some(isa)) => format!("int8 ({} kernels, {} layers)", isa.name(), session.int8.lowered()),
        ("int8", None) => "int8 (QDQ in f32)".to_string(),
        (p, _) => p.to_string(),
    };
    let pb = progress_bar(Some(a.iters), a.json);
    let report = rt::bench::bench(&session, &precision, a.iters, a.warmup, |i| pb.set_position(i as u64))?;
    pb.finish_and_clear();
    let profile = match a.profile {
        Some(runs) => Some(rt::bench::profile_by_op(&session, runs)?),
        None => None,
    };
    if a.json {
        let mut v = serde_json::to_value(&report)?;
        v["model"] = serde_json::Value::String(a.model.display().to_string());
        if let Some(p) = &profile {
            v["profile"] = serde_json::to_value(p)?;
        }
        println!("{}", serde_json::to_string(&v)?);
    } else {
        println!(
            "{}: {}x{} {} {} thread(s): median {:.1} ms, p95 {:.1} ms, p99 {:.1} ms over {} iters; load {:.0} ms; peak RSS {:.0} MB",
            a.model.display(),
            report.width,
            report.height,
            report.precision,
            report.threads,
            report.median_ms,
            report.p95_ms,
            report.p99_ms,
            report.iters,
            report.load_ms,
            report.peak_rss_mb
        );
        if a.slowest > 0 {
            println!("{:<52} {:<22} {:>9}  kernel", "node", "op", "ms");
            for n in rt::bench::slowest_nodes(&session, a.slowest)? {
                println!("{:<52} {:<22} {:>9.2}  {}", n.node, n.op, n.ms, n.kernel.unwrap_or_default());
            }
        }
        if let Some(p) = &profile {
            println!("{:<28} {:>6} {:>10} {:>7}  kernel", "op", "nodes", "ms/run", "share");
            for row in p {
                println!("{:<28} {:>6} {:>10.2} {:>6.1}%  {}", row.op, row.nodes, row.ms_per_run, 100.0 * row.share, row.kernels.join(", "));
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
