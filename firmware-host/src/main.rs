//! `edge-depth`: parses the command line, dispatches to the library crates, prints one clear
//! message on error and sets the exit code. No logic of its own beyond presentation.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use edge_depth_models as models;
use edge_depth_runtime as rt;

#[derive(Parser)]
#[command(name = "edge-depth", version, about = "MonoFormer monocular depth on edge CPUs")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Build MonoFormer graphs as ONNX files.
    Models {
        #[command(subcommand)]
        command: ModelsCommand,
    },
    /// Describe an ONNX model: inputs, outputs, parameters, GFLOPs, op histogram, precision.
    Info(InfoArgs),
    /// Run a model over images, a folder, a glob, a Y4M file, an MJPEG stream or `-` (Y4M on stdin).
    Run(RunArgs),
    /// Measure inference latency and peak memory on a fixed input.
    Bench(BenchArgs),
    /// Post-training int8 calibration: write a QDQ model and its manifest.
    Calibrate(CalibrateArgs),
}

#[derive(Args)]
struct CalibrateArgs {
    /// The float (fp32) model.
    #[arg(long)]
    model: PathBuf,
    /// Calibration images: a folder, a glob or a file.
    #[arg(long)]
    images: String,
    /// minmax, percentile, entropy or mse.
    #[arg(long, default_value = "entropy")]
    method: String,
    /// Percentile of |x| for --method percentile.
    #[arg(long, default_value_t = 99.99)]
    percentile: f64,
    /// Use at most this many frames.
    #[arg(long, default_value_t = 64)]
    frames: usize,
    /// Fail with fewer usable frames than this.
    #[arg(long, default_value_t = 4)]
    min_frames: usize,
    /// Keep nodes whose name contains this in float (repeatable).
    #[arg(long)]
    exclude: Vec<String>,
    /// Quantize the final head convolution too.
    #[arg(long)]
    quantize_head: bool,
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// The QDQ model; its manifest goes beside it as <out>.manifest.json.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Subcommand)]
enum ModelsCommand {
    /// Write MonoFormer (hybrid, vit or tiny) to an ONNX file.
    Build(BuildArgs),
}

/// WxH, e.g. 640x192.
fn parse_size(s: &str) -> std::result::Result<(usize, usize), String> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| format!("{s:?} is not WIDTHxHEIGHT"))?;
    let w: usize = w.trim().parse().map_err(|_| format!("bad width in {s:?}"))?;
    let h: usize = h.trim().parse().map_err(|_| format!("bad height in {s:?}"))?;
    if w == 0 || h == 0 {
        return Err(format!("{s:?}: size must be non-zero"));
    }
    Ok((w, h))
}

#[derive(Args)]
struct BuildArgs {
    /// hybrid, vit or tiny.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Input size WxH (multiples of 32); defaults to the configuration's.
    #[arg(long, value_parser = parse_size)]
    size: Option<(usize, usize)>,
    /// Checkpoint in safetensors, keyed by the official MonoFormer names.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Seed of the documented initialisation when no --weights is given.
    #[arg(long, default_value_t = 42)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct InfoArgs {
    model: PathBuf,
    /// Count compute at this size when the model's input size is symbolic.
    #[arg(long, value_parser = parse_size)]
    size: Option<(usize, usize)>,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct RunArgs {
    #[arg(long)]
    model: PathBuf,
    /// Image, folder, glob, .y4m, .mjpeg, or - for Y4M on stdin.
    #[arg(long)]
    input: String,
    #[arg(long)]
    output: PathBuf,
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Input size for models with a symbolic input shape.
    #[arg(long, value_parser = parse_size)]
    size: Option<(usize, usize)>,
    /// Write depth maps at the input frame's size instead of the model's.
    #[arg(long)]
    resize_to_source: bool,
    /// Print one JSON record per frame on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchArgs {
    #[arg(long)]
    model: PathBuf,
    #[arg(long, default_value_t = 1)]
    threads: usize,
    #[arg(long, default_value_t = 10)]
    iters: usize,
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    #[arg(long, value_parser = parse_size)]
    size: Option<(usize, usize)>,
    /// One JSON object on stdout instead of text.
    #[arg(long)]
    json: bool,
    /// Also time every node over this many runs and report the time per op type.
    #[arg(long, value_name = "RUNS", num_args = 0..=1, default_missing_value = "1")]
    profile: Option<usize>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Models { command: ModelsCommand::Build(a) } => build(a),
        Command::Info(a) => info(a),
        Command::Run(a) => run(a),
        Command::Bench(a) => bench(a),
        Command::Calibrate(a) => calibrate(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("edge-depth: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn build(a: BuildArgs) -> Result<ExitCode> {
    let mut config = models::Config::preset(&a.config)?;
    if let Some((w, h)) = a.size {
        config = config.with_size(w, h);
    }
    let (weights, label) = match &a.weights {
        Some(p) => (models::Weights::from_safetensors(p)?, format!("safetensors:{}", p.display())),
        None => (models::Weights::seeded(a.seed), format!("seed:{}", a.seed)),
    };
    let built = models::build(&config, weights, &label)?;
    let bytes = models::encode(&built.model);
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

fn info(a: InfoArgs) -> Result<ExitCode> {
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
    if a.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
        return Ok(ExitCode::SUCCESS);
    }
    let mut out = String::new();
    use std::fmt::Write as _;
    writeln!(out, "model:      {} ({:.1} MB)", info.path, info.file_bytes as f64 / 1e6)?;
    writeln!(out, "precision:  {}", info.precision)?;
    for i in &info.inputs {
        writeln!(out, "input:      {} {}", i.name, i.shape)?;
    }
    for o in &info.outputs {
        writeln!(out, "output:     {} {}", o.name, o.shape)?;
    }
    writeln!(out, "parameters: {} ({:.2}M)", info.parameters, info.parameters as f64 / 1e6)?;
    if let Some(resnet) = info.metadata.get(models::meta::RESNET_PARAMETERS).and_then(|v| v.parse::<u64>().ok()).filter(|&r| r > 0) {
        writeln!(
            out,
            "            {:.2}M outside the weight-standardised ResNet ({:.2}M), as a constant-folded export counts",
            info.parameters.saturating_sub(resnet) as f64 / 1e6,
            resnet as f64 / 1e6
        )?;
    }
    match (info.gflops, info.analysed_size) {
        (Some(g), Some((w, h))) => writeln!(out, "compute:    {g:.1} GFLOPs at {w}x{h} (2 per multiply-add)")?,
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
            "prepared:   folded {} constant nodes ({} training-mode BatchNorms), rewrote {} concat+MatMul readouts, {} -> {} nodes",
            prep.folded_nodes, prep.folded_batch_norms, prep.rewritten_concat_matmuls, prep.nodes_before, prep.nodes_after
        )?;
    }
    writeln!(out, "ops:")?;
    let mut ops: Vec<_> = info.op_histogram.iter().collect();
    ops.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
    for (op, n) in ops {
        writeln!(out, "  {op:<24} {n}")?;
    }
    print!("{out}");
    Ok(ExitCode::SUCCESS)
}

fn progress_bar(len: Option<usize>, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = match len {
        Some(n) => ProgressBar::new(n as u64),
        None => ProgressBar::new_spinner(),
    };
    let template = if len.is_some() {
        "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} frames {msg}"
    } else {
        "{spinner} [{elapsed_precise}] {pos} frames {msg}"
    };
    if let Ok(style) = ProgressStyle::with_template(template) {
        pb.set_style(style);
    }
    pb
}

fn run(a: RunArgs) -> Result<ExitCode> {
    let session = rt::session::Session::load(&a.model, &rt::session::SessionOptions { threads: a.threads, size: a.size })?;
    let mut source = rt::source::open_source(&a.input)?;
    let mut sink = rt::sink::DepthDirSink::new(&a.output)?.resize_to_source(a.resize_to_source);
    let pb = progress_bar(source.len_hint(), false);
    let stdout = std::io::stdout();
    let mut json_err: Option<std::io::Error> = None;
    let summary = rt::pipeline::run(&session, source.as_mut(), &mut sink, |event| match event {
        rt::pipeline::Event::Done(record, _, _) => {
            pb.inc(1);
            pb.set_message(format!("{:.0} ms", record.latency_ms));
            if a.json {
                if let Ok(line) = serde_json::to_string(record) {
                    if let Err(e) = writeln!(stdout.lock(), "{line}") {
                        json_err.get_or_insert(e);
                    }
                }
            }
        }
        rt::pipeline::Event::Skipped(e) => {
            pb.suspend(|| eprintln!("edge-depth: warning: skipped {e}"));
        }
    })?;
    pb.finish_and_clear();
    if let Some(e) = json_err {
        bail!("writing JSON records to stdout: {e}");
    }
    let summary_path = a.output.join("summary.json");
    rt::atomic::write_atomic(&summary_path, serde_json::to_string_pretty(&summary)?.as_bytes())?;
    let l = &summary.latency;
    eprintln!(
        "{} frames ({} skipped) from {} -> {}; latency p50 {:.1} ms, p95 {:.1} ms, p99 {:.1} ms ({} thread{})",
        summary.frames,
        summary.skipped,
        summary.source,
        a.output.display(),
        l.p50_ms,
        l.p95_ms,
        l.p99_ms,
        summary.threads,
        if summary.threads == 1 { "" } else { "s" }
    );
    if summary.frames == 0 && summary.skipped == 0 {
        bail!("{}: no frames", a.input);
    }
    Ok(if summary.skipped > 0 { ExitCode::from(1) } else { ExitCode::SUCCESS })
}

fn bench(a: BenchArgs) -> Result<ExitCode> {
    let model = rt::model::load_model(&a.model)?;
    let precision = rt::inspect::precision_of(&model.proto);
    let session = rt::session::Session::new(&model, &rt::session::SessionOptions { threads: a.threads, size: a.size })
        .with_context(|| format!("loading {}", display(&a.model)))?;
    drop(model);
    let pb = progress_bar(Some(a.iters), a.json);
    let report = rt::bench::bench(&session, precision, a.iters, a.warmup, |i| pb.set_position(i as u64))?;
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
        if let Some(p) = &profile {
            println!("{:<28} {:>6} {:>10} {:>7}", "op", "nodes", "ms/run", "share");
            for row in p {
                println!("{:<28} {:>6} {:>10.2} {:>6.1}%", row.op, row.nodes, row.ms_per_run, 100.0 * row.share);
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn calibrate(a: CalibrateArgs) -> Result<ExitCode> {
    use edge_depth_calibration as cal;
    let opts = cal::CalibrationOptions {
        method: a.method.parse()?,
        percentile: a.percentile,
        max_frames: a.frames,
        min_frames: a.min_frames,
        threads: a.threads,
        plan: cal::plan::PlanOptions { exclude: a.exclude.clone(), quantize_head: a.quantize_head },
    };
    if !(0.0..=100.0).contains(&a.percentile) {
        bail!("--percentile {} is not within 0..100", a.percentile);
    }
    let pb = progress_bar(None, false);
    let result = cal::calibrate(&a.model, &a.images, &a.out, &opts, &mut |pass, done, total| {
        pb.set_message(format!("pass {pass}: frame {done}/{total}"));
        pb.tick();
    });
    pb.finish_and_clear();
    let calibrated = result?;
    for s in &calibrated.skipped {
        eprintln!("edge-depth: warning: skipped {s}");
    }
    let manifest_path = cal::manifest::Manifest::path_for(&a.out);
    // Model first, manifest second: a manifest never describes a file that is not there.
    rt::atomic::write_atomic(&a.out, &calibrated.model_bytes)?;
    rt::atomic::write_atomic(&manifest_path, serde_json::to_string_pretty(&calibrated.manifest)?.as_bytes())?;
    let m = &calibrated.manifest;
    eprintln!(
        "wrote {} ({} method, {} frames, {} nodes int8, {} kept float) and {}",
        a.out.display(),
        m.method,
        m.calibration_frames.len(),
        m.quantized_nodes.len(),
        m.excluded_nodes.len(),
        manifest_path.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn display(p: &Path) -> String {
    p.display().to_string()
}
