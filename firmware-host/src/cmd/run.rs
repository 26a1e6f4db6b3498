//! `edge-depth run`: depth maps for a file stream.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::Args;

use edge_depth_runtime as rt;

use super::live::{LiveArgs, LiveRun};
use super::signals;
use crate::{parse_size, progress_bar};
use std::io::Write;

#[derive(Args)]
pub struct RunArgs {
    #[arg(long)]
    pub model: PathBuf,
    /// Image, folder, glob, .y4m, .mjpeg, or - for Y4M on stdin.
    #[arg(long)]
    pub input: String,
    /// Folder for depth PNGs and summary.json (optional when the run is only watched live).
    #[arg(long)]
    pub output: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    #[command(flatten)]
    pub kernels: super::KernelArgs,
    /// Input size for models with a symbolic input shape.
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// Write depth maps at the input frame's size instead of the model's.
    #[arg(long)]
    pub resize_to_source: bool,
    /// Print one JSON record per frame on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub live: LiveArgs,
}

/// What outputs must never replace: the model, the input path itself and every listed image.
fn protected_inputs(a: &RunArgs, source: &dyn rt::source::FrameSource) -> rt::atomic::Protected {
    let mut protected = rt::atomic::Protected::default().with("model", &a.model);
    if a.input != "-" {
        protected.add("input", Path::new(&a.input));
    }
    for file in source.files() {
        protected.add("input", file);
    }
    protected
}

/// The depth PNG folder of a run, refused when it is the input folder or when an output would
/// replace an input, the model or another frame's output.
fn depth_sink(
    a: &RunArgs,
    output: &Path,
    source: &dyn rt::source::FrameSource,
) -> Result<rt::sink::DepthDirSink> {
    let input = Path::new(&a.input);
    if input.is_dir()
        && input.canonicalize().ok().is_some_and(|i| output.canonicalize().ok() == Some(i))
    {
        bail!("--output {} is the input folder: depth maps would be written among (and over) the images; choose another folder", output.display());
    }
    let sink = rt::sink::DepthDirSink::new(output)?
        .resize_to_source(a.resize_to_source)
        .protect(protected_inputs(a, source));
    sink.check_inputs(source.files())?;
    if sink.stale_temps_removed() > 0 {
        eprintln!(
            "edge-depth: removed {} temporary file(s) a killed run left in {}",
            sink.stale_temps_removed(),
            output.display()
        );
    }
    Ok(sink)
}

pub fn run(a: RunArgs) -> Result<ExitCode> {
    if a.live.wants_live() {
        return run_live(a);
    }
    let Some(output) = a.output.clone() else {
        bail!("--output DIR is required (or watch the run with --serve, --display or --snapshot-every)")
    };
    let session =
        rt::session::Session::load(&a.model, &a.kernels.session_options(a.threads, a.size))?;
    let mut source = rt::source::open_source(&a.input)?;
    let mut sink = depth_sink(&a, &output, source.as_ref())?;
    let stop = signals::Stop::install()?;
    let pb = progress_bar(source.len_hint(), false);
    let stdout = std::io::stdout();
    let mut json_err: Option<std::io::Error> = None;
    let mut summary =
        rt::pipeline::run_until(&session, source.as_mut(), &mut sink, &stop.flag, |event| {
            match event {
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
                    pb.suspend(|| {
                        eprintln!(
                            "edge-depth: warning: skipped {}",
                            rt::limits::clip_line(&e.to_string())
                        )
                    });
                }
            }
        })?;
    pb.finish_and_clear();
    summary.stopped = stop.name().map(str::to_owned);
    if summary.skipped > summary.skipped_reasons.len() {
        eprintln!(
            "edge-depth: warning: {} more skipped frame(s) not listed (summary.json keeps the first {})",
            summary.skipped - summary.skipped_reasons.len(),
            summary.skipped_reasons.len()
        );
    }
    let summary_path = output.join("summary.json");
    rt::atomic::write_atomic(&summary_path, serde_json::to_string_pretty(&summary)?.as_bytes())?;
    if let Some(e) = json_err {
        bail!("writing JSON records to stdout: {e}");
    }
    let l = &summary.latency;
    eprintln!(
        "{} frames ({} skipped) from {} -> {}; latency p50 {:.1} ms, p95 {:.1} ms, p99 {:.1} ms ({} thread{}){}",
        summary.frames,
        summary.skipped,
        summary.source,
        output.display(),
        l.p50_ms,
        l.p95_ms,
        l.p99_ms,
        summary.threads,
        if summary.threads == 1 { "" } else { "s" },
        summary.stopped.as_deref().map(|s| format!("; stopped by {s}")).unwrap_or_default()
    );
    if let Some(code) = stop.exit_code() {
        return Ok(ExitCode::from(code));
    }
    if summary.frames == 0 && summary.skipped == 0 {
        bail!("{}: no frames", a.input);
    }
    Ok(if summary.skipped > 0 { ExitCode::from(1) } else { ExitCode::SUCCESS })
}

/// A file stream through the live loop (the camera's code path), without losing frames: the
/// capture thread waits for inference instead of dropping.
fn run_live(a: RunArgs) -> Result<ExitCode> {
    let model = rt::model::load_model(&a.model)?;
    let precision = rt::inspect::precision_of(&model.proto).to_owned();
    let session =
        rt::session::Session::from_model(model, &a.kernels.session_options(a.threads, a.size))?;
    let source = rt::source::open_source(&a.input)?;
    let mut sinks: Vec<Box<dyn rt::live::LiveSink>> = Vec::new();
    if let Some(out) = &a.output {
        sinks.push(Box::new(rt::live::PlainSink(depth_sink(&a, out, source.as_ref())?)));
    }
    if let Some(b) = a.live.budget_ms {
        if !(b > 0.0 && b.is_finite()) {
            bail!("--budget-ms must be a positive number");
        }
    }
    let run = LiveRun {
        session: &session,
        source,
        policy: rt::live::SlotPolicy::Wait,
        budget: a.live.budget_ms.map(|b| std::time::Duration::from_secs_f64(b / 1e3)),
        precision,
        sinks,
        json: a.json,
        summary_path: a.output.as_ref().map(|o| o.join("summary.json")),
    };
    super::live::run(&a.live, run)
}
