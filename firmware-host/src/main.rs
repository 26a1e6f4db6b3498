//! `edge-depth`: parses the command line, dispatches to the library crates, prints one clear
//! message on error and sets the exit code. No logic of its own beyond presentation.

use std::path::Path;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

/// `println!` for results on stdout, except that a reader gone away (`edge-depth cpu --families |
/// head -n 1`) ends the process quietly with success, as `head` intends, instead of the panic
/// `println!` gives on a broken pipe. Everything a command writes to files is written by then.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::write_stdout(&format!("{}\n", format_args!($($arg)*)))
    };
}

pub(crate) fn write_stdout(text: &str) {
    use std::io::Write;
    let mut stdout = std::io::stdout().lock();
    if let Err(e) = stdout.write_all(text.as_bytes()).and_then(|()| stdout.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("edge-depth: error: writing to stdout: {e}");
        std::process::exit(2);
    }
}

mod cmd;

#[derive(Parser)]
#[command(name = "edge-depth", version, about = "MonoFormer monocular depth on edge CPUs")]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Without a subcommand: the live camera pipeline (`edge-depth --camera /dev/video0 --model F.onnx`).
    #[command(flatten)]
    camera: cmd::camera::CameraArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Build MonoFormer graphs as ONNX files.
    Models {
        #[command(subcommand)]
        command: ModelsCommand,
    },
    /// Describe an ONNX model: inputs, outputs, parameters, GFLOPs, op histogram, precision.
    Info(cmd::info::InfoArgs),
    /// Run a model over images, a folder, a glob, a Y4M file, an MJPEG stream or `-` (Y4M on stdin).
    Run(cmd::run::RunArgs),
    /// Measure inference latency and peak memory on a fixed input.
    Bench(cmd::bench::BenchArgs),
    /// List V4L2 capture devices with their formats, sizes and frame rates.
    Cameras(cmd::camera::CamerasArgs),
    /// Post-training int8 calibration: write a QDQ model and its manifest.
    Calibrate(cmd::calibrate::CalibrateArgs),
    /// Depth metrics against ground truth and drift against the fp32 reference, per texture shift.
    Eval(cmd::eval::EvalArgs),
    /// Write a texture-shifted copy (watercolor, pencil sketch, style transfer) of images.
    Shift(cmd::shift::ShiftArgs),
    /// Render synthetic street-scene drives with exact depth, in KITTI raw layout.
    Render(cmd::render::RenderArgs),
    /// The CPU model and the kernel families edge-depth runs on it.
    Cpu(cmd::cpu::CpuArgs),
    /// Two runs of one model on one frame, within tolerances (statistics and depth PNG).
    Compare(cmd::compare::CompareArgs),
}

#[derive(Subcommand)]
enum ModelsCommand {
    /// Write MonoFormer (hybrid, vit or tiny) to an ONNX file.
    Build(cmd::build::BuildArgs),
    /// Print a configuration (preset, optionally resized) as JSON: what `models/train/` mirrors.
    Config(cmd::build::ConfigArgs),
}

/// WxH, e.g. 640x192.
pub(crate) fn parse_size(s: &str) -> std::result::Result<(usize, usize), String> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| format!("{s:?} is not WIDTHxHEIGHT"))?;
    let w: usize = w.trim().parse().map_err(|_| format!("bad width in {s:?}"))?;
    let h: usize = h.trim().parse().map_err(|_| format!("bad height in {s:?}"))?;
    if w == 0 || h == 0 {
        return Err(format!("{s:?}: size must be non-zero"));
    }
    if edge_depth_runtime::limits::tensor_elements(&[3, w, h]).is_none() {
        return Err(format!(
            "{s:?}: larger than the 8192x8192 pixels (3x8192x8192 input values) accepted"
        ));
    }
    Ok((w, h))
}

/// One malloc arena for the whole process (glibc), unless MALLOC_ARENA_MAX says otherwise.
/// glibc gives threads that allocate their own arenas, and what one frees the others do not
/// reuse: loading and running the int8 hybrid on 2 threads peaked at 805-810 MB RSS with the
/// default and 705-748 MB with one arena, the tiny int8 model at 54 and 44 MB, at the same
/// latency (BENCHMARKS.md). The threads allocate little once a model is loaded, so the one
/// arena's lock is not contended.
fn one_malloc_arena() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        // SAFETY: mallopt only tunes the allocator; no other thread exists yet.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 1);
        }
    }
}

fn main() -> ExitCode {
    one_malloc_arena();
    cmd::signals::report_file_size_limit();
    let cli = Cli::parse();
    let result = match cli.command {
        None if cli.camera.camera.is_none() => {
            // Bare `edge-depth`: show what it can do. Options without --camera are a mistake
            // worth naming (`edge-depth --model X` meant `run` or forgot the camera).
            if std::env::args_os().len() > 1 {
                eprintln!("edge-depth: error: live options need --camera DEV (or name a subcommand, e.g. `edge-depth run --model M --input IN --output DIR`)");
            } else {
                let _ = <Cli as clap::CommandFactory>::command().print_help();
            }
            return ExitCode::from(2);
        }
        None => cmd::camera::camera(cli.camera),
        Some(command) => dispatch(command),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!(
                "edge-depth: error: {}",
                edge_depth_runtime::limits::clip_line(&format!("{e:#}"))
            );
            ExitCode::from(2)
        }
    }
}

fn dispatch(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Cameras(a) => cmd::camera::cameras(a),
        Command::Models { command: ModelsCommand::Build(a) } => cmd::build::build(a),
        Command::Models { command: ModelsCommand::Config(a) } => cmd::build::config(a),
        Command::Info(a) => cmd::info::info(a),
        Command::Run(a) => cmd::run::run(a),
        Command::Bench(a) => cmd::bench::bench(a),
        Command::Calibrate(a) => cmd::calibrate::calibrate(a),
        Command::Eval(a) => cmd::eval::eval(a),
        Command::Shift(a) => cmd::shift::shift(a),
        Command::Render(a) => cmd::render::render(a),
        Command::Cpu(a) => cmd::cpu::cpu(a),
        Command::Compare(a) => cmd::compare::compare(a),
    }
}

pub(crate) fn progress_bar(len: Option<usize>, quiet: bool) -> ProgressBar {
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

pub(crate) fn display(p: &Path) -> String {
    p.display().to_string()
}
