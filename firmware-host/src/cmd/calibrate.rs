//! `edge-depth calibrate`: int8 post-training calibration.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::Args;

use edge_depth_runtime as rt;

use crate::progress_bar;

#[derive(Args)]
pub struct CalibrateArgs {
    /// The float (fp32) model.
    #[arg(long)]
    pub model: PathBuf,
    /// Calibration images: a folder, a glob or a file.
    #[arg(long)]
    pub images: String,
    /// minmax, percentile, entropy or mse. mse is the default: on the trained tiny model entropy
    /// (KL) clipped badly (drift AbsRel 0.38 against 0.012, BENCHMARKS.md).
    #[arg(long, default_value = "mse")]
    pub method: String,
    /// Activation codes: auto (uint8 with a zero point for mostly non-negative tensors, such as
    /// ReLU and GELU outputs; int8 symmetric for the others) or symmetric (int8 everywhere).
    #[arg(long, default_value = "auto")]
    pub activations: String,
    /// Let each quantized convolution's bias absorb its mean quantization error on the
    /// calibration frames (one more pass; measured no consistent gain on the trained model).
    #[arg(long)]
    pub bias_correction: bool,
    /// Leave the channel ranges as they are: by default each convolution fed by another through
    /// resizes only gets its input channels' ranges equalised first (a rewrite of both weights
    /// that keeps the float function; one more pass over the frames).
    #[arg(long)]
    pub no_equalize: bool,
    /// Keep every activation 8-bit. By default the convolutions at the network's two ends (the
    /// one reading the image, the output tail) take 16-bit activations: most of int8's drift,
    /// at no cost on AVX2's kernel (on other CPUs those layers run as float convolutions).
    #[arg(long)]
    pub no_wide_ends: bool,
    /// Percentile of |x| for --method percentile.
    #[arg(long, default_value_t = 99.99)]
    pub percentile: f64,
    /// Use at most this many frames.
    #[arg(long, default_value_t = 64)]
    pub frames: usize,
    /// Fail with fewer usable frames than this.
    #[arg(long, default_value_t = 4)]
    pub min_frames: usize,
    /// Keep nodes whose name contains this in float (repeatable).
    #[arg(long)]
    pub exclude: Vec<String>,
    /// Quantize the final head convolution too.
    #[arg(long)]
    pub quantize_head: bool,
    /// Give convolutions whose name contains this 16-bit weights (repeatable): two int8 planes
    /// on the integer kernels, about twice the layer's products, much less weight error.
    #[arg(long)]
    pub wide_weights: Vec<String>,
    /// 8, or 6: weights within +-32 instead of +-127 (still int8 codes in a standard QDQ file).
    /// AVX2 CPUs without VNNI (Zen 1-3, Haswell to Comet Lake) multiply such weights with
    /// `vpmaddubsw` exactly, 1.3-1.6x faster per layer; a quarter of the weight resolution, so
    /// more drift (measure it with `eval`). Opt-in; the manifest records it.
    #[arg(long, default_value_t = 8)]
    pub weight_bits: u8,
    /// How weight codes are chosen: gptq (the default: each layer's weights rounded by its
    /// output error on the calibration frames, the error of each rounding spread over the
    /// weights not yet rounded; no run-time cost) or nearest (each weight to its nearest code).
    #[arg(long, default_value = "gptq")]
    pub weight_rounding: String,
    /// With --weight-bits 6 and gptq rounding: a layer whose 6-bit output error on the
    /// calibration frames is above this fraction of its output energy keeps 8-bit weights
    /// (`inf`: every layer 6-bit, as with nearest rounding).
    #[arg(long, default_value_t = edge_depth_calibration::SIX_BIT_MAX_ERROR)]
    pub six_bit_max_error: f64,
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Keep the most drift-sensitive layers float until the drift against fp32 on held-out
    /// frames (the last quarter of the images) is at most this mean depth AbsRel, e.g. 0.01.
    #[arg(long)]
    pub max_drift: Option<f64>,
    /// With --max-drift: price the scan's steps with the per-layer times recorded in another
    /// calibration's manifest (say, one run with --max-drift on the deployment board) instead of
    /// timing the layers on this CPU.
    #[arg(long, value_name = "MANIFEST")]
    pub layer_times: Option<PathBuf>,
    /// The QDQ model; its manifest goes beside it as <out>.manifest.json.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn calibrate(a: CalibrateArgs) -> Result<ExitCode> {
    use edge_depth_calibration as cal;
    let opts = cal::CalibrationOptions {
        method: a.method.parse()?,
        activations: a.activations.parse()?,
        percentile: a.percentile,
        max_frames: a.frames,
        min_frames: a.min_frames,
        threads: a.threads,
        plan: cal::plan::PlanOptions {
            exclude: a.exclude.clone(),
            quantize_head: a.quantize_head,
            wide_weights: a.wide_weights.clone(),
            six_bit_weights: a.weight_bits == 6,
        },
        max_drift: a.max_drift,
        bias_correction: a.bias_correction,
        equalize: !a.no_equalize,
        wide_ends: !a.no_wide_ends,
        six_bit_max_error: a.six_bit_max_error,
        layer_times: match (&a.layer_times, a.max_drift) {
            (None, _) => None,
            (Some(p), Some(_)) => Some(cal::sensitivity::GivenTimes::from_manifest(p)?),
            (Some(_), None) => {
                bail!("--layer-times prices the --max-drift scan: give --max-drift too")
            }
        },
        weight_rounding: cal::WeightRounding::parse(&a.weight_rounding).ok_or_else(|| {
            anyhow::anyhow!("--weight-rounding {}: gptq or nearest", a.weight_rounding)
        })?,
    };
    if a.weight_bits != 8 && a.weight_bits != 6 {
        bail!("--weight-bits {}: 8 or 6", a.weight_bits);
    }
    if a.six_bit_max_error.is_nan() || a.six_bit_max_error < 0.0 {
        bail!("--six-bit-max-error {}: a fraction >= 0 (inf for none)", a.six_bit_max_error);
    }
    if !(0.0..=100.0).contains(&a.percentile) {
        bail!("--percentile {} is not within 0..100", a.percentile);
    }
    // Before the minutes of calibration: the output must not replace the model it reads, an
    // input image or a device node.
    let mut protected = rt::atomic::Protected::default().with("model", &a.model);
    protected.add("calibration images", std::path::Path::new(&a.images));
    let manifest_path = cal::manifest::Manifest::path_for(&a.out);
    for out in [&a.out, &manifest_path] {
        protected.check(out)?;
        rt::atomic::refuse_special(out)?;
    }
    let pb = progress_bar(None, false);
    let result = cal::calibrate(&a.model, &a.images, &a.out, &opts, &mut |pass, done, total| {
        let what = match pass {
            3 => "sensitivity scan: layer",
            0 => "range equalisation: frame",
            4 => "bias correction: frame",
            _ => "frame",
        };
        pb.set_message(format!("pass {pass}: {what} {done}/{total}"));
        pb.tick();
    });
    pb.finish_and_clear();
    let calibrated = result?;
    for s in &calibrated.skipped {
        eprintln!("edge-depth: warning: skipped {s}");
    }
    // Model first, manifest second: a manifest never describes a file that is not there.
    rt::atomic::write_atomic(&a.out, &calibrated.model_bytes)?;
    rt::atomic::write_atomic(
        &manifest_path,
        serde_json::to_string_pretty(&calibrated.manifest)?.as_bytes(),
    )?;
    let m = &calibrated.manifest;
    if let Some(r) = &m.sensitivity {
        if r.held_out_frames.len() < 12 {
            eprintln!(
                "edge-depth: warning: the sensitivity scan held out only {} frames (a quarter of the images): its choice of layers may fit them and not other frames; 48 or more images make it dependable",
                r.held_out_frames.len()
            );
        }
        eprintln!(
            "sensitivity scan on {} held-out frames: all int8 drifts {:.5}, {} layer(s) kept float, {} with 16-bit weights{} -> {:.5} ({} --max-drift {})",
            r.held_out_frames.len(),
            r.all_int8_drift,
            r.kept_float.len(),
            r.widened_weights.len(),
            match r.eight_bit_weights.len() {
                0 => String::new(),
                n => format!(", {n} back to 8-bit weights"),
            },
            r.final_drift,
            if r.met { "meets" } else { "misses" },
            r.max_drift
        );
        if let Some(source) = &r.times_from {
            eprintln!("sensitivity scan: layers priced by the times in {source}, not timed here");
        }
    }
    eprintln!(
        "wrote {} ({} method, {} frames, {} nodes int8, {} kept float, {} convolution pairs equalised) and {}",
        a.out.display(),
        m.method,
        m.calibration_frames.len(),
        m.quantized_nodes.len(),
        m.excluded_nodes.len(),
        m.equalized.len(),
        manifest_path.display()
    );
    // The families whose kernels run 6-bit weights on a faster exact step (AVX2 without VNNI,
    // NEON without dotprod): say so where the file was made for 8 bits on such a CPU.
    use edge_depth_kernels::isa::Isa;
    let best = Isa::best();
    if a.weight_bits == 8 && matches!(best, Isa::Avx2 | Isa::Neon) {
        eprintln!(
            "note: this CPU's int8 kernels ({}) run --weight-bits 6 files faster (AMD Zen 3: 1.3x on the hybrid, 1.08x on the tiny model; BENCHMARKS.md), and with the default rounding their drift from fp32 stayed within 0.01 abs_rel on every set measured",
            best.name()
        );
    }
    Ok(ExitCode::SUCCESS)
}
