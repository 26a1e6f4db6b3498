//! `edge-depth --camera /dev/video0 --model F.onnx`: the live camera pipeline, and
//! `edge-depth cameras`: what capture devices there are.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::Args;

use edge_depth_runtime as rt;
use rt::source::camera::{CameraConfig, PixelFormat};

use super::live::{LiveArgs, LiveRun};
use crate::parse_size;

#[derive(Args, Debug, Clone)]
pub struct CameraArgs {
    /// Capture from this V4L2 device and run live (e.g. /dev/video0).
    #[arg(long, value_name = "DEVICE")]
    pub camera: Option<String>,
    /// The ONNX model (with --camera).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Pixel format to capture: mjpeg, yuyv or nv12.
    #[arg(long, default_value = "mjpeg")]
    pub format: PixelFormat,
    /// Capture size.
    #[arg(long, value_parser = parse_size, default_value = "640x480")]
    pub size: (usize, usize),
    #[arg(long, default_value_t = 30)]
    pub fps: u32,
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Print one JSON record per frame on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub live: LiveArgs,
}

pub fn camera(a: CameraArgs) -> Result<ExitCode> {
    let Some(device) = a.camera.clone() else {
        bail!("nothing to do: give a subcommand, or --camera DEVICE --model FILE (see --help)")
    };
    let Some(model_path) = a.model.clone() else { bail!("--camera needs --model FILE.onnx") };
    let model = rt::model::load_model(&model_path)?;
    let precision = rt::inspect::precision_of(&model.proto).to_owned();
    let session = rt::session::Session::from_model(
        model,
        &rt::session::SessionOptions { threads: a.threads, ..Default::default() },
    )?;
    let config = CameraConfig {
        device,
        format: a.format,
        width: a.size.0 as u32,
        height: a.size.1 as u32,
        fps: a.fps,
    };
    let source = rt::source::camera::open_camera(&config)?;
    let budget_ms = a.live.budget_ms.unwrap_or(if a.fps > 0 { 1000.0 / a.fps as f64 } else { 0.0 });
    if !(budget_ms > 0.0 && budget_ms.is_finite()) {
        bail!("--budget-ms must be a positive number");
    }
    let run = LiveRun {
        session: &session,
        source,
        policy: rt::live::SlotPolicy::LatestWins,
        budget: Some(Duration::from_secs_f64(budget_ms / 1e3)),
        precision,
        sinks: Vec::new(),
        json: a.json,
        summary_path: None,
    };
    super::live::run(&a.live, run)
}

#[derive(Args)]
pub struct CamerasArgs {
    /// Print the list as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn cameras(a: CamerasArgs) -> Result<ExitCode> {
    if rt::source::camera::video_device_paths().is_empty() {
        eprintln!("edge-depth: no cameras: this machine has no /dev/video* devices (plug one in, or check that its driver is loaded)");
        return Ok(ExitCode::from(1));
    }
    let devices = rt::source::camera::list_devices()?;
    if a.json {
        out!("{}", serde_json::to_string_pretty(&devices)?);
        return Ok(ExitCode::SUCCESS);
    }
    for d in &devices {
        out!("{}: {} ({})", d.path, if d.card.is_empty() { "?" } else { &d.card }, d.driver);
        if d.formats.is_empty() {
            out!("  no capture formats (a metadata or output node)");
        }
        for f in &d.formats {
            let note = if f.supported { "" } else { " (not supported by edge-depth)" };
            out!("  {} {}{}", f.fourcc, f.description, note);
            for s in &f.sizes {
                out!("    {s}");
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
