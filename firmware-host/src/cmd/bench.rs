//! `edge-depth bench`: latency and memory on a fixed input, or, with `--budgets`, every target of
//! a budgets file (latency, memory, drift, within/over budget) into a report folder.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Args;

use edge_depth_runtime as rt;

use crate::{display, parse_size, progress_bar};

#[derive(Args)]
pub struct BenchArgs {
    /// The model to time (not with --budgets, which builds its own).
    #[arg(long, required_unless_present = "budgets", conflicts_with = "budgets")]
    pub model: Option<PathBuf>,
    /// A budgets file (TOML): run every target in it.
    #[arg(long, requires_all = ["dataset", "report"])]
    pub budgets: Option<PathBuf>,
    /// With --budgets: images (folder, glob or file) for drift and int8 calibration.
    #[arg(long)]
    pub dataset: Option<String>,
    /// With --budgets: output folder for report.json, report.md and drift_vs_latency.png.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// With --budgets: exit 1 when a target is over its budget (otherwise it is only reported).
    #[arg(long)]
    pub enforce: bool,
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    #[command(flatten)]
    pub kernels: super::KernelArgs,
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
    if let Some(budgets) = &a.budgets {
        return bench_budgets(budgets, &a);
    }
    let Some(model_path) = a.model.clone() else { bail!("give --model FILE or --budgets FILE") };
    let model = rt::model::load_model(&model_path)?;
    let stored = rt::inspect::precision_of(&model.proto);
    let session =
        rt::session::Session::from_model(model, &a.kernels.session_options(a.threads, a.size))
            .with_context(|| format!("loading {}", display(&model_path)))?;
    // Say how an int8 file really ran: on the integer kernels, or folded back to f32 by tract.
    let precision = match (stored, session.int8_isa) {
        ("int8", Some(isa)) if session.fused.bf16_attention => format!(
            "int8 ({} kernels, {} layers, bf16 attention)",
            isa.name(),
            session.int8.lowered()
        ),
        ("int8", Some(isa)) => {
            format!("int8 ({} kernels, {} layers)", isa.name(), session.int8.lowered())
        }
        ("int8", None) => "int8 (QDQ in f32)".to_string(),
        ("fp16", _) if session.f16 => "fp16 (f16 compute)".to_string(),
        ("fp16", _) => "fp16 (f32 compute)".to_string(),
        (p, _) => p.to_string(),
    };
    let pb = progress_bar(Some(a.iters), a.json);
    let report =
        rt::bench::bench(&session, &precision, a.iters, a.warmup, |i| pb.set_position(i as u64))?;
    pb.finish_and_clear();
    let profile = match a.profile {
        Some(runs) => Some(rt::bench::profile_by_op(&session, runs)?),
        None => None,
    };
    if a.json {
        let mut v = serde_json::to_value(&report)?;
        v["model"] = serde_json::Value::String(model_path.display().to_string());
        if let Some(p) = &profile {
            v["profile"] = serde_json::to_value(p)?;
        }
        out!("{}", serde_json::to_string(&v)?);
    } else {
        out!(
            "{}: {}x{} {} {} thread(s), {} kernels on {}: median {:.1} ms, p95 {:.1} ms, p99 {:.1} ms over {} iters; load {:.0} ms; peak RSS {:.0} MB",
            model_path.display(),
            report.width,
            report.height,
            report.precision,
            report.threads,
            report.kernels,
            report.cpu,
            report.median_ms,
            report.p95_ms,
            report.p99_ms,
            report.iters,
            report.load_ms,
            report.peak_rss_mb
        );
        if a.slowest > 0 {
            out!("{:<52} {:<22} {:>9}  kernel", "node", "op", "ms");
            for n in rt::bench::slowest_nodes(&session, a.slowest)? {
                out!("{:<52} {:<22} {:>9.2}  {}", n.node, n.op, n.ms, n.kernel.unwrap_or_default());
            }
        }
        if let Some(p) = &profile {
            out!("{:<28} {:>6} {:>10} {:>7}  kernel", "op", "nodes", "ms/run", "share");
            for row in p {
                out!(
                    "{:<28} {:>6} {:>10.2} {:>6.1}%  {}",
                    row.op,
                    row.nodes,
                    row.ms_per_run,
                    100.0 * row.share,
                    row.kernels.join(", ")
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn bench_budgets(path: &std::path::Path, a: &BenchArgs) -> Result<ExitCode> {
    use edge_depth_eval::budgets::{self, Budgets};
    let (Some(dataset), Some(dir)) = (&a.dataset, &a.report) else {
        bail!("--budgets needs --dataset and --report")
    };
    let file = Budgets::read(path)?;
    let pb = progress_bar(Some(file.targets.len()), a.json);
    let result = budgets::run(&file, dataset, dir, &mut |name, done, _| {
        pb.set_message(name.to_string());
        pb.set_position(done as u64);
    });
    pb.finish_and_clear();
    let report = result?;
    report.write(dir)?;
    if a.json {
        out!("{}", serde_json::to_string(&report)?);
    } else {
        crate::write_stdout(&report.markdown());
    }
    let misses = report.misses();
    eprintln!(
        "wrote {} ({} of {} target(s) over budget)",
        dir.join("report.json").display(),
        misses,
        report.rows.len()
    );
    Ok(if misses > 0 && a.enforce { ExitCode::from(1) } else { ExitCode::SUCCESS })
}
