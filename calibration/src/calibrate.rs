//! The calibration run: tap -> two passes over the frames -> ranges -> QDQ model + manifest.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use edge_depth_runtime::model::{load_model_bytes, LoadedModel};
use edge_depth_runtime::session::{Session, SessionOptions};
use edge_depth_runtime::source::open_source;
use tract_onnx::pb::ValueInfoProto;

use crate::equalize;
use crate::histogram::{AbsHistogram, TensorStats};
use crate::manifest::{sha256_file, sha256_hex, FileHash, Manifest, TensorRange, FORMAT};
use crate::plan::{ensure_float_model, plan, PlanOptions};
use crate::qdq::insert_qdq;
use crate::range::{choose, ActivationQuantizer, ActivationScheme, Method};
use crate::{Error, Result};

#[derive(Debug, Clone)]
pub struct CalibrationOptions {
    pub method: Method,
    /// int8 everywhere, or uint8 for the mostly non-negative tensors.
    pub activations: ActivationScheme,
    /// For `Method::Percentile`.
    pub percentile: f64,
    /// Use at most this many frames.
    pub max_frames: usize,
    /// Fail when fewer usable frames than this.
    pub min_frames: usize,
    pub threads: usize,
    pub plan: PlanOptions,
    /// Take each quantized convolution's mean output error on the calibration frames out of its
    /// bias (see [`crate::bias`]): one more pass over the frames. Off by default: on the trained
    /// tiny model it moved drift by -0.0002..+0.0007 abs_rel (BENCHMARKS.md), no consistent gain.
    pub bias_correction: bool,
    /// Equalise the channel ranges of each convolution fed by another through resizes only
    /// (see [`crate::equalize`]): one more pass over the frames. On by default: -0.0003 to
    /// -0.0010 abs_rel drift on the trained tiny model's two render sets, no run-time cost.
    pub equalize: bool,
    /// 16-bit activations for the convolutions at the network's two ends (see [`crate::wide`]):
    /// free on AVX2's kernel. On by default.
    pub wide_ends: bool,
    /// Mixed precision by measurement: keep the most sensitive layers float until the drift
    /// against fp32 on held-out frames is at most this (mean depth AbsRel). See [`crate::sensitivity`].
    pub max_drift: Option<f64>,
    /// How 6- and 8-bit weight codes are chosen: by each layer's output error on the calibration
    /// frames (see [`crate::gptq`]; the default: on the trained tiny model 8-17% less drift with
    /// 8-bit weights, 25-35% less with 6-bit ones, BENCHMARKS.md), or to nearest.
    pub weight_rounding: WeightRounding,
    /// With 6-bit weights and GPTQ rounding: a layer whose 6-bit output error on the calibration
    /// frames is above this fraction of its output energy keeps 8-bit weights (on the trained
    /// tiny model 17 of 89 layers at 1e-4, most of them cheap; BENCHMARKS.md).
    pub six_bit_max_error: f64,
    /// With `max_drift`: charge the scan's steps with these per-layer times (another scan's, e.g.
    /// one run on the deployment board) instead of timing the layers on this CPU.
    pub layer_times: Option<crate::sensitivity::GivenTimes>,
}

/// The default of [`CalibrationOptions::six_bit_max_error`].
pub const SIX_BIT_MAX_ERROR: f64 = 1e-4;

/// How weight codes are chosen (`--weight-rounding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightRounding {
    /// Each weight to its nearest code.
    Nearest,
    /// By the layer's output error (GPTQ, [`crate::gptq`]).
    Gptq,
}

impl WeightRounding {
    pub fn name(self) -> &'static str {
        match self {
            WeightRounding::Nearest => "nearest",
            WeightRounding::Gptq => "gptq",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "nearest" => Some(WeightRounding::Nearest),
            "gptq" => Some(WeightRounding::Gptq),
            _ => None,
        }
    }
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        CalibrationOptions {
            method: Method::Mse,
            activations: ActivationScheme::Auto,
            percentile: 99.99,
            max_frames: 64,
            min_frames: 4,
            threads: 1,
            plan: PlanOptions::default(),
            max_drift: None,
            bias_correction: false,
            equalize: true,
            wide_ends: true,
            weight_rounding: WeightRounding::Gptq,
            six_bit_max_error: SIX_BIT_MAX_ERROR,
            layer_times: None,
        }
    }
}

pub struct Calibrated {
    /// The QDQ model, encoded.
    pub model_bytes: Vec<u8>,
    pub manifest: Manifest,
    /// Calibration frames that failed to decode (skipped).
    pub skipped: Vec<String>,
}

/// Progress: (pass 1 or 2, frames done, frames in the pass).
pub type Progress<'a> = &'a mut dyn FnMut(usize, usize, usize);

/// Calibrates the float model at `model_path` on the images of `images` (a folder, glob or file).
/// `output_name` is recorded in the manifest as the quantized model's path.
pub fn calibrate(
    model_path: &Path,
    images: &str,
    output_name: &Path,
    opts: &CalibrationOptions,
    progress: Progress<'_>,
) -> Result<Calibrated> {
    if let (Some(given), None) = (&opts.layer_times, opts.max_drift) {
        return Err(Error::Invalid(format!(
            "layer times from {}: they price the --max-drift scan, and none was asked for",
            given.source
        )));
    }
    let source_bytes =
        std::fs::read(model_path).map_err(|e| Error::Io { path: model_path.into(), source: e })?;
    let model = load_model_bytes(model_path, &source_bytes)?;
    ensure_float_model(&model.proto, model_path)?;
    let the_plan = plan(&model.proto, &opts.plan)?;
    if the_plan.targets.is_empty() {
        let head_only = the_plan.excluded.iter().any(|e| e.reason == "final head convolution");
        let hint = if head_only {
            " (the final head convolution is kept float by default: add --quantize-head to quantize it)"
        } else {
            ""
        };
        return Err(Error::Invalid(format!(
            "{}: no Conv or MatMul with a constant weight to quantize{hint}",
            model_path.display()
        )));
    }

    // Tap: every quantized activation becomes an extra graph output, after the real one.
    let mut taps: Vec<String> = vec![];
    for t in &the_plan.targets {
        if !taps.contains(&t.activation) {
            taps.push(t.activation.clone());
        }
    }
    let outputs_before = model.proto.graph.as_ref().map(|g| g.output.len()).unwrap_or(1);
    let session_options = SessionOptions { threads: opts.threads, ..Default::default() };
    let mut model = model;
    // The scan's reference runs on the model as given, without taps: graph outputs in the middle
    // stop some of the rewrites (fusions), and the tapped plan's depth differs from what `eval`
    // and a loaded session compute in the last bits, which moves a small drift by ~1e-5 of
    // itself. Built and dropped before the tapped session, so the two are never held at once.
    let first = match opts.max_drift {
        Some(_) => Session::new(&model, &session_options)?,
        None => Session::new(&with_taps(&model, &taps), &session_options)?,
    };
    let preprocess = first.preprocess.clone();

    // Frames: decoded once, kept as preprocessed tensors for both passes.
    let mut source = open_source(images)?;
    let mut frames: Vec<(String, Vec<f32>)> = vec![];
    let mut skipped = vec![];
    // What the manifest records per frame: its file when the source lists files (a folder, a
    // glob over several folders), else its name in the stream.
    let mut frame_files: Vec<(String, Option<PathBuf>)> = vec![];
    while let Some(next) = source.next_frame() {
        if frames.len() >= opts.max_frames {
            break;
        }
        match next {
            Ok(f) => {
                frames.push((f.name.clone(), preprocess.to_nchw(&f.rgb)));
                frame_files.push((f.name, source.files().get(f.index).cloned()));
            }
            Err(e) => skipped.push(e.to_string()),
        }
    }
    // The sensitivity scan measures drift on frames the ranges never saw: the last quarter.
    let held_out = match opts.max_drift {
        Some(_) => {
            let k = (frames.len() / 4).max(1);
            frames.split_off(frames.len().saturating_sub(k))
        }
        None => vec![],
    };
    if frames.len() < opts.min_frames {
        let found = frames.len() + held_out.len();
        let needed = opts.min_frames + if held_out.is_empty() { 0 } else { held_out.len() };
        return Err(Error::TooFewFrames { source_name: images.into(), found, needed });
    }

    let tap_index = |i: usize| outputs_before + i;
    let n = frames.len();

    // The scan's reference: the fp32 model as given (before equalisation), as `eval` scores.
    let (mut reference, mut session) = match opts.max_drift {
        Some(_) => {
            let reference = held_out
                .iter()
                .map(|(_, x)| first.run_nchw(x.clone()))
                .collect::<std::result::Result<Vec<_>, _>>()?;
            drop(first);
            (reference, Session::new(&with_taps(&model, &taps), &session_options)?)
        }
        None => (vec![], first),
    };

    // Pass 0: per-channel ranges of the equalised pairs' tensors, then the rewrite; the other
    // passes measure the rewritten model.
    let mut equalized = vec![];
    let pairs =
        if opts.equalize { equalize::find_pairs(&model.proto, &the_plan.targets) } else { vec![] };
    if !pairs.is_empty() {
        let mut absmax: Vec<_> =
            pairs.iter().map(|p| equalize::ChannelAbsMax::new(p.channels)).collect();
        let tap_of = |p: &equalize::Pair| taps.iter().position(|t| *t == p.tensor);
        for (k, (_, x)) in frames.iter().enumerate() {
            let outs = session.run_all_outputs(x.clone())?;
            for (p, m) in pairs.iter().zip(absmax.iter_mut()) {
                let values = tap_of(p).and_then(|i| outs.get(tap_index(i))).ok_or_else(|| {
                    Error::Invalid(format!("tap {} missing from the outputs", p.tensor))
                })?;
                m.update(&p.tensor, values)?;
            }
            progress(0, k + 1, n);
        }
        for (p, m) in pairs.iter().zip(&absmax) {
            let s = equalize::scales(&m.max);
            equalize::apply(&mut model.proto, p, &s)?;
            equalized.push(equalize::record(p, &m.max, &s));
        }
        drop(session);
        session = Session::new(&with_taps(&model, &taps), &session_options)?;
    }

    // Pass 1: every tap's statistics, and with GPTQ the Gram matrices of the layers' inputs.
    let mut grams = match opts.weight_rounding {
        WeightRounding::Gptq => {
            Some(crate::gptq::Grams::new(&model.proto, &the_plan.targets, frames.len())?)
        }
        WeightRounding::Nearest => None,
    };
    let mut stats = vec![TensorStats::new(); taps.len()];
    for (k, (name, x)) in frames.iter().enumerate() {
        let outs = session.run_all_outputs_shaped(x.clone())?;
        if let Some(grams) = grams.as_mut() {
            let tensor =
                |t: &str| taps.iter().position(|n| n == t).and_then(|i| outs.get(tap_index(i)));
            grams.update(k, tensor, opts.threads)?;
        }
        for (i, s) in stats.iter_mut().enumerate() {
            let (_, values) = outs.get(tap_index(i)).ok_or_else(|| {
                Error::Invalid(format!("tap {} missing from the outputs", taps[i]))
            })?;
            if let Some(bad) = s.update(values) {
                return Err(Error::NonFinite {
                    tensor: taps[i].clone(),
                    what: bad.to_string(),
                    frame: name.clone(),
                });
            }
        }
        progress(1, k + 1, n);
    }
    let mut hists: Option<Vec<AbsHistogram>> = None;
    if opts.method.needs_histogram() {
        let mut hs: Vec<AbsHistogram> =
            stats.iter().map(|s| AbsHistogram::new(s.abs_max())).collect();
        for (k, (_, x)) in frames.iter().enumerate() {
            let outs = session.run_all_outputs(x.clone())?;
            for (i, h) in hs.iter_mut().enumerate() {
                if let Some(values) = outs.get(tap_index(i)) {
                    h.update(values);
                }
            }
            progress(2, k + 1, n);
        }
        hists = Some(hs);
    }

    let wide =
        if opts.wide_ends { crate::wide::choose(&model.proto, &the_plan.targets) } else { vec![] };
    // 6-bit weights only where they buy speed: a layer reading 16-bit activations runs the
    // words step whatever its weights, so it keeps 8-bit ones at no cost (and these are the
    // most drift-sensitive layers).
    let mut the_plan = the_plan;
    for t in the_plan.targets.iter_mut().filter(|t| t.weight_bits == 6) {
        if wide.iter().any(|(tensor, _)| tensor == &t.activation) {
            t.weight_bits = 8;
        }
    }
    let mut quantizers = BTreeMap::new();
    let mut tensors = vec![];
    for (i, name) in taps.iter().enumerate() {
        let s = &stats[i];
        let hist = hists.as_ref().map(|h| &h[i]);
        let q = if wide.iter().any(|(t, _)| t == name) {
            ActivationQuantizer::wide(s.abs_max())
        } else {
            choose(opts.method, opts.activations, s, hist, opts.percentile)
        };
        quantizers.insert(name.clone(), q);
        tensors.push(TensorRange {
            name: name.clone(),
            min: s.min,
            max: s.max,
            abs_max: s.abs_max(),
            threshold: q.high,
            dtype: q.dtype().into(),
            low: Some(q.low),
            scale: q.scale,
            zero_point: q.zero_point,
            note: q.note.map(String::from),
            count: s.count,
        });
    }

    // Weight codes by output error, for the bits each layer has and, for a 6-bit layer, 8-bit
    // codes too: it takes them when its 6-bit output error is above the bound (and the scan
    // may step it there).
    let mut rounding = vec![];
    let mut rounded = crate::qdq::RoundedWeights::new();
    let mut six_bit_by_error = vec![];
    if let Some(grams) = grams.take() {
        let bits = |t: &crate::plan::Target| match t.weight_bits {
            6 => vec![6, 8],
            b => vec![b],
        };
        (rounded, rounding) = grams.round(&model.proto, &the_plan.targets, bits, opts.threads)?;
        for t in the_plan.targets.iter_mut().filter(|t| t.weight_bits == 6) {
            let error = rounding
                .iter()
                .find(|l| l.node == t.node && l.weight_bits == 6)
                .map(|l| l.relative_output_error)
                .unwrap_or(0.0);
            if error > opts.six_bit_max_error {
                t.weight_bits = 8;
                six_bit_by_error.push(t.node.clone());
            }
        }
    }

    // Pass 3: per input channel, the mean of each corrected convolution's input and of its
    // quantization error, now that the quantizers are known.
    let mut bias_corrections = BTreeMap::new();
    if opts.bias_correction {
        let convs = crate::bias::conv_targets(&model.proto, &the_plan.targets);
        let mut means: BTreeMap<String, crate::bias::ChannelMeans> = BTreeMap::new();
        for (t, channels) in &convs {
            means
                .entry(t.activation.clone())
                .or_insert_with(|| crate::bias::ChannelMeans::new(*channels));
        }
        for (k, (_, x)) in frames.iter().enumerate() {
            let outs = session.run_all_outputs(x.clone())?;
            for (i, name) in taps.iter().enumerate() {
                let (Some(m), Some(values)) = (means.get_mut(name), outs.get(tap_index(i))) else {
                    continue;
                };
                m.update(name, values, &quantizers[name])?;
            }
            progress(4, k + 1, n);
        }
        bias_corrections = crate::bias::corrections(&model.proto, &convs, &means, &rounded)?;
    }

    let mut sensitivity = None;
    if let Some(max_drift) = opts.max_drift {
        let reference = std::mem::take(&mut reference);
        let scan = crate::sensitivity::Scan {
            float_model: &model.proto,
            quantizers: &quantizers,
            bias_corrections: &bias_corrections,
            rounded: &rounded,
            held_out: &held_out,
            reference,
            threads: opts.threads,
            given_times: opts.layer_times.as_ref(),
        };
        let (kept, report) =
            scan.run(&the_plan.targets, max_drift, &mut |done, total| progress(3, done, total))?;
        for node in &report.kept_float {
            let Some(layer) = report.per_layer.iter().find(|l| &l.node == node) else { continue };
            let op = the_plan
                .targets
                .iter()
                .find(|t| &t.node == node)
                .map(|t| t.op.clone())
                .unwrap_or_default();
            the_plan.excluded.push(crate::plan::Exclusion {
                node: node.clone(),
                op,
                reason: format!(
                    "sensitivity scan: alone it drifts {:.5} AbsRel, float costs {:+.3} ms here \
                     ({:.3} int8 -> {:.3} fp32); kept float to meet --max-drift {max_drift}",
                    layer.drift,
                    layer.float_ms - layer.int8_ms,
                    layer.int8_ms,
                    layer.float_ms
                ),
            });
        }
        the_plan.targets = kept;
        sensitivity = Some(report);
    }
    let mut quantized = model.proto.clone();
    insert_qdq(&mut quantized, &the_plan.targets, &quantizers, &bias_corrections, &rounded)?;
    let model_bytes = prost::Message::encode_to_vec(&quantized);

    // Frame hashes: files when the frames came from files, otherwise the names only.
    let calibration_frames = frame_files
        .iter()
        .map(|(name, file)| {
            let sha256 = file.as_deref().map(sha256_file).transpose()?.unwrap_or_default();
            Ok(FileHash {
                path: file
                    .as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|| name.clone()),
                sha256,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let manifest = Manifest {
        format: FORMAT.into(),
        producer: format!("edge-depth {}", env!("CARGO_PKG_VERSION")),
        method: opts.method.name().into(),
        percentile: (opts.method == Method::Percentile).then_some(opts.percentile),
        source_model: FileHash {
            path: model_path.display().to_string(),
            sha256: sha256_hex(&source_bytes),
        },
        quantized_model: FileHash {
            path: output_name.display().to_string(),
            sha256: sha256_hex(&model_bytes),
        },
        input_size: (session.width, session.height),
        calibration_frames,
        activation_scheme: {
            let eight = match opts.activations {
                ActivationScheme::Symmetric => "int8, symmetric (zero point 0), per tensor".into(),
                ActivationScheme::Auto => format!(
                    "per tensor: uint8 over [min, threshold] where -min <= {} x max ({} tensors), int8 symmetric otherwise ({})",
                    crate::range::SKEW,
                    tensors.iter().filter(|t| t.dtype == "uint8").count(),
                    tensors.iter().filter(|t| t.dtype == "int8").count()
                ),
            };
            match tensors.iter().filter(|t| t.dtype == "int16").count() {
                0 => eight,
                n => format!(
                    "{eight}; int16 symmetric over the whole range ({n} tensors: the inputs of the convolutions at the network's ends, `wide_activations`)"
                ),
            }
        },
        wide_activations: wide
            .into_iter()
            .map(|(tensor, nodes)| crate::manifest::WideActivation { tensor, nodes })
            .collect(),
        weight_scheme: {
            let count = |bits| the_plan.targets.iter().filter(|t| t.weight_bits == bits).count();
            let base = match count(6) {
                0 => "int8, symmetric, per output channel".to_string(),
                n => format!(
                    "int8 codes within +-{} (6 bits: --weight-bits 6, for AVX2's vpmaddubsw step), \
                     symmetric, per output channel, for {n} products (`six_bit_weight_nodes`); \
                     int8 over +-127 for the others{}",
                    crate::qdq::WEIGHT6_LEVELS,
                    match six_bit_by_error.len() {
                        0 => String::new(),
                        k => format!(
                            " ({k} of them, `eight_bit_by_error`, because their 6-bit output \
                             error on the calibration frames was above {} of their output energy)",
                            opts.six_bit_max_error
                        ),
                    }
                ),
            };
            match count(16) {
                0 => base,
                n => format!(
                    "{base}; int16 symmetric per output channel over +-{} for {n} convolutions \
                     (`wide_weight_nodes`: --wide-weights, or the --max-drift scan)",
                    crate::qdq::WEIGHT16_LEVELS
                ),
            }
        },
        weight_rounding: opts.weight_rounding.name().into(),
        rounded_weights: rounding,
        six_bit_weight_nodes: nodes_with_weight_bits(&the_plan.targets, 6),
        eight_bit_by_error: six_bit_by_error,
        wide_weight_nodes: nodes_with_weight_bits(&the_plan.targets, 16),
        bias_corrected_nodes: the_plan
            .targets
            .iter()
            .filter(|t| bias_corrections.contains_key(&t.node))
            .map(|t| t.node.clone())
            .collect(),
        equalized,
        quantized_nodes: the_plan.targets.iter().map(|t| t.node.clone()).collect(),
        excluded_nodes: the_plan.excluded,
        float_ops: the_plan.float_ops,
        tensors,
        sensitivity,
    };
    Ok(Calibrated { model_bytes, manifest, skipped })
}

/// `model` with each of `taps` an extra graph output, after the real ones.
fn with_taps(model: &LoadedModel, taps: &[String]) -> LoadedModel {
    let mut tapped = model.proto.clone();
    if let Some(g) = tapped.graph.as_mut() {
        for name in taps {
            if !g.output.iter().any(|o| &o.name == name) {
                g.output.push(ValueInfoProto { name: name.clone(), ..Default::default() });
            }
        }
    }
    LoadedModel { proto: tapped, ..model.clone() }
}

/// The quantized nodes whose weights have `bits` bits, in plan order.
fn nodes_with_weight_bits(targets: &[crate::plan::Target], bits: u8) -> Vec<String> {
    targets.iter().filter(|t| t.weight_bits == bits).map(|t| t.node.clone()).collect()
}
