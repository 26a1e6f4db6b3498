//! The options every live run shares (`--camera`, and `run --input` with live outputs), and the
//! presentation of a live run: warnings, periodic stats, the final summary, Ctrl-C.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};

use edge_depth_hud as hud;
use edge_depth_runtime as rt;
use rt::live::{LiveEvent, LiveOptions, LiveSink, SlotPolicy};

#[derive(Args, Debug, Clone, Default)]
pub struct LiveArgs {
    /// Per-frame deadline in milliseconds, capture to depth map (cameras default to 1000/fps).
    #[arg(long)]
    pub budget_ms: Option<f64>,
    /// Serve an MJPEG preview of the HUD over HTTP on this address, e.g. 127.0.0.1:8080.
    #[arg(long, value_name = "ADDR")]
    pub serve: Option<String>,
    /// Show the HUD on a Linux framebuffer, e.g. /dev/fb0.
    #[arg(long, value_name = "FB")]
    pub display: Option<PathBuf>,
    /// Save every N-th HUD frame as a PNG in --snapshot-dir.
    #[arg(long, value_name = "N")]
    pub snapshot_every: Option<u64>,
    #[arg(long, default_value = "snapshots")]
    pub snapshot_dir: PathBuf,
    /// HUD layout.
    #[arg(long, value_enum, default_value_t = HudLayout::Side)]
    pub layout: HudLayout,
    /// Seconds between stats lines.
    #[arg(long, default_value_t = 5.0)]
    pub stats_every: f64,
    /// Stop after this many frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
}

#[derive(ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum HudLayout {
    /// Camera and depth side by side.
    #[default]
    Side,
    /// Depth blended over the camera image.
    Overlay,
}

impl LiveArgs {
    /// Whether any option asks for the live loop rather than a plain file run.
    pub fn wants_live(&self) -> bool {
        self.budget_ms.is_some()
            || self.serve.is_some()
            || self.display.is_some()
            || self.snapshot_every.is_some()
            || self.max_frames.is_some()
    }
}

/// A flag that Ctrl-C (SIGINT) and SIGTERM set, so the loop ends cleanly with final stats.
fn stop_on_signals() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, stop.clone())
            .context("installing the Ctrl-C handler")?;
    }
    Ok(stop)
}

/// The HUD outputs the options ask for, wrapped into one sink (none when nothing is shown).
fn hud_sink(a: &LiveArgs, info: hud::HudInfo) -> Result<Option<hud::HudSink>> {
    let mut outputs: Vec<Box<dyn hud::HudOutput>> = Vec::new();
    if let Some(addr) = &a.serve {
        let server = hud::PreviewServer::bind(addr)?;
        eprintln!("edge-depth: preview on http://{}/", server.local_addr());
        outputs.push(Box::new(server));
    }
    if let Some(fb) = &a.display {
        let out = hud::FramebufferOutput::open(fb)?;
        let g = out.geometry();
        eprintln!(
            "edge-depth: display {} ({}x{}, {} bpp)",
            fb.display(),
            g.width,
            g.height,
            g.bits_per_pixel
        );
        outputs.push(Box::new(out));
    }
    if let Some(n) = a.snapshot_every {
        outputs.push(Box::new(hud::SnapshotOutput::new(&a.snapshot_dir, n)?));
    }
    if outputs.is_empty() {
        return Ok(None);
    }
    let layout = match a.layout {
        HudLayout::Side => hud::Layout::SideBySide,
        HudLayout::Overlay => hud::Layout::Overlay,
    };
    Ok(Some(hud::HudSink::new(hud::Hud::new(info, layout), outputs)))
}

fn summary_line(s: &rt::live::LiveStats) -> String {
    format!(
        "{} frames, {:.1} fps, latency p50 {:.1} ms p95 {:.1} ms (inference p50 {:.1} ms), {} dropped, {} deadline misses, {} bad, {} disconnects",
        s.frames, s.fps, s.latency.p50_ms, s.latency.p95_ms, s.inference.p50_ms, s.dropped, s.deadline_misses, s.bad_frames, s.disconnects
    )
}

pub struct LiveRun<'a> {
    pub session: &'a rt::session::Session,
    pub source: Box<dyn rt::source::FrameSource + Send>,
    pub policy: SlotPolicy,
    pub budget: Option<Duration>,
    pub precision: String,
    /// Sinks besides the HUD (the depth PNG folder of `run`).
    pub sinks: Vec<Box<dyn LiveSink + 'a>>,
    pub json: bool,
    /// Where to write the summary JSON.
    pub summary_path: Option<PathBuf>,
}

pub fn run(a: &LiveArgs, mut r: LiveRun<'_>) -> Result<ExitCode> {
    let model = r.session.model_name.clone();
    if let Some(hud) =
        hud_sink(a, hud::HudInfo { model: model.clone(), precision: r.precision.clone() })?
    {
        r.sinks.push(Box::new(hud));
    }
    if !(a.stats_every > 0.0 && a.stats_every.is_finite()) {
        bail!("--stats-every must be a positive number of seconds");
    }
    let opts = LiveOptions {
        policy: r.policy,
        budget: r.budget,
        stats_every: Duration::from_secs_f64(a.stats_every),
        max_frames: a.max_frames,
        ..LiveOptions::default()
    };
    let stop = stop_on_signals()?;
    let stdout = std::io::stdout();
    let mut json_err: Option<std::io::Error> = None;
    let mut skipped_told = 0usize;
    let summary =
        rt::live::run_live(r.session, r.source, &mut r.sinks, &opts, &stop, |event| match event {
            LiveEvent::Frame(record, status) => {
                if r.json {
                    let mut v = serde_json::to_value(record).unwrap_or_default();
                    v["capture_latency_ms"] = status.latency_ms.into();
                    v["deadline_missed"] = status.missed.into();
                    if let Err(e) = writeln!(stdout.lock(), "{v}") {
                        json_err.get_or_insert(e);
                    }
                }
            }
            LiveEvent::Skipped(m) => {
                // Garbage streams skip thousands of frames: the first ones are told, all are counted.
                skipped_told += 1;
                if skipped_told <= rt::limits::MAX_SKIPPED_REASONS {
                    eprintln!("edge-depth: warning: skipped {}", rt::limits::clip_line(m));
                } else if skipped_told == rt::limits::MAX_SKIPPED_REASONS + 1 {
                    eprintln!(
                        "edge-depth: warning: further skipped frames are counted, not listed"
                    );
                }
            }
            LiveEvent::DeviceLost(m) => eprintln!("edge-depth: warning: {m}; reconnecting"),
            LiveEvent::Reconnected { source, after } => {
                eprintln!("edge-depth: {source} is back after {:.1} s", after.as_secs_f64())
            }
            LiveEvent::Stats(s) => eprintln!("edge-depth: {}", summary_line(s)),
        })
        .with_context(|| format!("live run of {model}"))?;
    if let Some(e) = json_err {
        bail!("writing JSON records to stdout: {e}");
    }
    if let Some(path) = &r.summary_path {
        rt::atomic::write_atomic(path, serde_json::to_string_pretty(&summary)?.as_bytes())?;
    }
    eprintln!(
        "edge-depth: {} from {}{}: {}",
        if summary.interrupted { "stopped" } else { "done" },
        summary.source,
        summary.budget_ms.map(|b| format!(" (budget {b:.1} ms)")).unwrap_or_default(),
        summary_line(&summary.stats)
    );
    if summary.stats.frames == 0 && !summary.interrupted {
        bail!("{}: no frames", summary.source);
    }
    Ok(if summary.stats.bad_frames > 0 { ExitCode::from(1) } else { ExitCode::SUCCESS })
}
