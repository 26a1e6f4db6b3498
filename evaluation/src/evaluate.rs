//! `edge-depth eval`: runs a (quantized) model and its fp32 reference over a dataset, as is and
//! under each texture shift, and scores both against ground truth and the model against the
//! reference (drift). Inference is the runtime's [`Session`]; decoding is the runtime's image
//! source, so a corrupt frame is skipped and counted as in `edge-depth run`.

use std::path::{Path, PathBuf};

use edge_depth_runtime::fused::AttentionPath;
use edge_depth_runtime::inspect::precision_of;
use edge_depth_runtime::model::load_model;
use edge_depth_runtime::session::{Session, SessionOptions};
use edge_depth_runtime::source::{FrameSource, ImageListSource};

use crate::dataset::{self, DatasetSpec};
use crate::metrics::{drift, evaluate_image, metric_delta, Metrics};
use crate::report::{Drift, Report, Row, SkippedFrame};
use crate::shift::set::Shifter;
use crate::shift::style::StyleChoice;
use crate::shift::ShiftKind;
use crate::{Error, Result};

#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub model: PathBuf,
    /// Score only ground truth below the maximum depth on uncropped sets too (`EvalOptions`).
    pub gt_below_max: bool,
    /// The fp32 model drift is measured against; without it there is no drift.
    pub reference: Option<PathBuf>,
    pub dataset: DatasetSpec,
    /// `None` = the images as they are.
    pub shifts: Vec<Option<ShiftKind>>,
    pub threads: usize,
    /// For models with a symbolic input size.
    pub size: Option<(usize, usize)>,
    pub style_model: Option<PathBuf>,
    pub style: StyleChoice,
    /// Evaluate only the first N samples.
    pub max_frames: Option<usize>,
    /// The model's fused attention arithmetic (the reference always runs its own default: f32).
    pub attention: edge_depth_runtime::fused::AttentionPath,
    /// With a reference: drift pictures (input | reference | model | difference) of the first N
    /// frames of each shift, as `<folder>/<shift>/<frame>.png`.
    pub pictures: Option<(PathBuf, usize)>,
}

/// Parses `none,watercolor,pencil,style`.
pub fn parse_shifts(s: &str) -> Result<Vec<Option<ShiftKind>>> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let shift = if part == "none" { None } else { Some(part.parse::<ShiftKind>()?) };
        if !out.contains(&shift) {
            out.push(shift);
        }
    }
    if out.is_empty() {
        return Err(Error::Invalid(format!(
            "--shift {s:?} names no shift (none, watercolor, pencil, style)"
        )));
    }
    Ok(out)
}

struct Model {
    session: Session,
    precision: String,
    path: PathBuf,
}

fn open_model(path: &Path, cfg: &EvalConfig, attention: AttentionPath) -> Result<Model> {
    let loaded = load_model(path)?;
    let precision = precision_of(&loaded.proto).to_string();
    let session = Session::from_model(
        loaded,
        &SessionOptions { threads: cfg.threads, size: cfg.size, attention, ..Default::default() },
    )?;
    Ok(Model { session, precision, path: path.to_path_buf() })
}

/// Per shift: the reference's and the model's per-frame figures.
#[derive(Default)]
struct Tally {
    frames: usize,
    reference_gt: Vec<Metrics>,
    model_gt: Vec<Metrics>,
    drift: Vec<Metrics>,
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// Runs the evaluation; `progress(done, total)` after each frame. Fails (before any inference)
/// on a missing dataset file or model; a frame that cannot be decoded is skipped and listed.
pub fn evaluate(cfg: &EvalConfig, progress: &mut dyn FnMut(usize, usize)) -> Result<Report> {
    let mut data = dataset::open(&cfg.dataset)?;
    data.options.gt_below_max |= cfg.gt_below_max;
    if let Some(n) = cfg.max_frames {
        data.samples.truncate(n);
    }
    let model = open_model(&cfg.model, cfg, cfg.attention)?;
    // The model evaluated against itself when it is its own reference (drift must be zero),
    // unless its attention arithmetic differs from the reference's.
    let reference = match &cfg.reference {
        Some(r) if !same_file(r, &cfg.model) || cfg.attention != AttentionPath::Auto => {
            Some(open_model(r, cfg, AttentionPath::Auto)?)
        }
        _ => None,
    };
    if let Some(r) = &reference {
        if (r.session.width, r.session.height) != (model.session.width, model.session.height) {
            return Err(Error::Invalid(format!(
                "{} runs at {}x{} but the reference {} at {}x{}: drift needs the same input size",
                model.path.display(),
                model.session.width,
                model.session.height,
                r.path.display(),
                r.session.width,
                r.session.height
            )));
        }
    }
    let shifters: Vec<Option<Shifter>> = cfg
        .shifts
        .iter()
        .map(|k| {
            k.map(|k| Shifter::new(k, cfg.style_model.as_deref(), cfg.style, cfg.threads))
                .transpose()
        })
        .collect::<Result<_>>()?;
    let mut tallies: Vec<Tally> = shifters.iter().map(|_| Tally::default()).collect();
    let mut skipped = Vec::new();
    let total = data.samples.len();
    let mut source =
        ImageListSource::new(data.samples.iter().map(|s| s.image.clone()).collect(), data.name);
    for (i, sample) in data.samples.iter().enumerate() {
        let frame = match source.next_frame() {
            Some(Ok(f)) => f,
            Some(Err(e)) => {
                skipped.push(SkippedFrame { name: sample.name.clone(), reason: e.to_string() });
                progress(i + 1, total);
                continue;
            }
            None => break,
        };
        let gt = sample.ground_truth()?;
        for ((kind, shifter), tally) in cfg.shifts.iter().zip(&shifters).zip(tallies.iter_mut()) {
            let rgb = match shifter {
                Some(s) => s.apply_rgb(&frame.rgb, i)?,
                None => frame.rgb.clone(),
            };
            let model_map = model.session.infer(&rgb)?;
            let reference_map = match &reference {
                Some(r) => Some(r.session.infer(&rgb)?),
                None if cfg.reference.is_some() => Some(model_map.clone()),
                None => None,
            };
            if let Some(gt) = &gt {
                tally.model_gt.push(evaluate_image(gt, &model_map, &data.options)?.metrics);
                if let (Some(_), Some(map)) = (&reference, &reference_map) {
                    tally.reference_gt.push(evaluate_image(gt, map, &data.options)?.metrics);
                }
            }
            if let Some(map) = &reference_map {
                tally.drift.push(drift(map, &model_map, &data.options)?);
                if let Some((dir, _)) = cfg.pictures.as_ref().filter(|(_, n)| tally.frames < *n) {
                    let shift = kind.map_or("none", |k| k.name());
                    let file: String = sample
                        .name
                        .chars()
                        .map(|c| if c == '/' || c == '\\' { '_' } else { c })
                        .collect();
                    let path = dir.join(shift).join(format!("{file}.png"));
                    std::fs::create_dir_all(path.parent().unwrap_or(dir))
                        .map_err(|e| Error::Io { path: dir.clone(), source: e })?;
                    let picture = crate::pictures::drift_picture(&rgb, map, &model_map)?;
                    edge_depth_runtime::postprocess::save_rgb_png(&path, &picture)?;
                }
            }
            tally.frames += 1;
        }
        progress(i + 1, total);
    }
    if tallies.iter().all(|t| t.frames == 0) {
        return Err(Error::Invalid(format!(
            "no frame of the {} dataset could be evaluated ({} skipped; first: {})",
            data.name,
            skipped.len(),
            skipped
                .first()
                .map(|s| format!("{}: {}", s.name, s.reason))
                .unwrap_or_else(|| "none".into())
        )));
    }

    let mut rows = Vec::new();
    let mut shifts = serde_json::Map::new();
    for ((kind, shifter), t) in cfg.shifts.iter().zip(&shifters).zip(&tallies) {
        let shift = kind.map(|k| k.name()).unwrap_or("none").to_string();
        shifts.insert(
            shift.clone(),
            shifter.as_ref().map(Shifter::params).unwrap_or(serde_json::json!({"shift": "none"})),
        );
        let mean = |v: &[Metrics]| (data.has_gt && !v.is_empty()).then(|| Metrics::mean(v));
        let model_gt = mean(&t.model_gt);
        if let Some(r) = &reference {
            rows.push(Row {
                dataset: data.name.into(),
                shift: shift.clone(),
                precision: r.precision.clone(),
                role: "reference".into(),
                model: r.path.display().to_string(),
                frames: t.frames,
                skipped: skipped.len(),
                gt: mean(&t.reference_gt),
                drift: None,
            });
        }
        let reference_gt = if reference.is_some() { mean(&t.reference_gt) } else { model_gt };
        let drift = cfg.reference.as_ref().map(|_| Drift {
            vs_reference: Metrics::mean(&t.drift),
            gt_change: model_gt.zip(reference_gt).map(|(m, r)| metric_delta(&r, &m)),
        });
        rows.push(Row {
            dataset: data.name.into(),
            shift,
            precision: model.precision.clone(),
            role: "model".into(),
            model: model.path.display().to_string(),
            frames: t.frames,
            skipped: skipped.len(),
            gt: model_gt,
            drift,
        });
    }
    let data_root = match &cfg.dataset {
        DatasetSpec::Kitti { root, .. }
        | DatasetSpec::Folder { root }
        | DatasetSpec::Middlebury { root } => root.clone(),
    };
    Ok(Report {
        dataset: data.name.into(),
        data_root,
        model: cfg.model.clone(),
        model_arithmetic: model.session.arithmetic(),
        reference: cfg.reference.clone(),
        protocol: data.options,
        shifts,
        rows,
        skipped_frames: skipped,
    })
}
