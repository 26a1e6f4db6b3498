//! Latency budgets: a TOML file names deployment targets (model configuration, input size,
//! precision, threads, p95 budget, machine profile); [`run`] builds each model (int8 through the
//! calibration crate), measures p50/p95/p99 latency and peak memory with the runtime's bench, and
//! the drift against the fp32 model of the same size, and marks each target within or over budget.
//!
//! ```toml
//! machine = "ci-2core"      # default machine profile of the targets
//! iters = 20                # timed runs per target (after `warmup`)
//! warmup = 2
//! drift_frames = 4          # dataset frames the drift is measured on
//! weights = "../models/weights/tiny.safetensors"  # checkpoint, relative to this file
//! seed = 11                 # seeded weights when no `weights` is given
//!
//! [[target]]
//! name = "tiny-160x64-int8"
//! config = "tiny"           # hybrid, vit or tiny
//! size = "160x64"           # WxH, multiples of 32
//! precision = "int8"        # fp32 or int8
//! threads = 2
//! p95_ms = 120.0
//! ```

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use edge_depth_calibration as cal;
use edge_depth_models::{self as models, Config, Weights};
use edge_depth_runtime::atomic::write_atomic;
use edge_depth_runtime::bench::{bench, peak_rss_mb};
use edge_depth_runtime::session::{Session, SessionOptions};
use edge_depth_runtime::source::open_source;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::metrics::{drift, EvalOptions, Metrics};
use crate::plot;
use crate::{Error, Result};

fn default_iters() -> usize {
    20
}
fn default_warmup() -> usize {
    2
}
fn default_drift_frames() -> usize {
    4
}
fn default_seed() -> u64 {
    11
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSpec {
    machine: Option<String>,
    #[serde(default = "default_iters")]
    iters: usize,
    #[serde(default = "default_warmup")]
    warmup: usize,
    #[serde(default = "default_drift_frames")]
    drift_frames: usize,
    #[serde(default = "default_seed")]
    seed: u64,
    weights: Option<PathBuf>,
    #[serde(default)]
    target: Vec<TargetSpec>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetSpec {
    name: String,
    config: String,
    size: String,
    precision: String,
    threads: usize,
    p95_ms: f64,
    machine: Option<String>,
}

/// One validated target.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Target {
    pub name: String,
    pub config: String,
    pub width: usize,
    pub height: usize,
    pub precision: String,
    pub threads: usize,
    pub p95_budget_ms: f64,
    pub machine: String,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Budgets {
    pub path: PathBuf,
    pub iters: usize,
    pub warmup: usize,
    pub drift_frames: usize,
    pub seed: u64,
    /// Checkpoint every target is built from (resolved against the budgets file's folder);
    /// seeded weights when none.
    pub weights: Option<PathBuf>,
    pub targets: Vec<Target>,
}

fn parse_size(s: &str) -> Option<(usize, usize)> {
    let (w, h) = s.split_once(['x', 'X'])?;
    Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
}

impl Budgets {
    pub fn read(path: &Path) -> Result<Budgets> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| crate::kitti::io_error(path, "budgets file", e))?;
        Budgets::parse(&text, path)
    }

    /// Parses and checks a budgets file; every error names `path` (and the target).
    pub fn parse(text: &str, path: &Path) -> Result<Budgets> {
        let bad = |reason: String| Error::Malformed { path: path.to_path_buf(), reason };
        let spec: FileSpec = toml::from_str(text)
            .map_err(|e| bad(format!("not a valid budgets file: {}", e.to_string().trim_end())))?;
        if spec.target.is_empty() {
            return Err(bad("no [[target]] table".into()));
        }
        if spec.iters == 0 {
            return Err(bad("iters must be at least 1".into()));
        }
        let mut targets = Vec::new();
        for t in spec.target {
            let bad_t = |why: String| bad(format!("target `{}`: {why}", t.name));
            let (width, height) = parse_size(&t.size)
                .ok_or_else(|| bad_t(format!("size {:?} is not WIDTHxHEIGHT", t.size)))?;
            let config = Config::preset(&t.config)
                .map_err(|e| bad_t(e.to_string()))?
                .with_size(width, height);
            config.validate().map_err(|e| bad_t(e.to_string()))?;
            if !["fp32", "int8"].contains(&t.precision.as_str()) {
                return Err(bad_t(format!("precision {:?} is neither fp32 nor int8", t.precision)));
            }
            if t.threads == 0 {
                return Err(bad_t("threads must be at least 1".into()));
            }
            if !(t.p95_ms.is_finite() && t.p95_ms > 0.0) {
                return Err(bad_t(format!("p95_ms {} is not a positive budget", t.p95_ms)));
            }
            let machine = t
                .machine
                .clone()
                .or(spec.machine.clone())
                .ok_or_else(|| bad_t("no machine profile (set `machine`)".into()))?;
            if targets.iter().any(|o: &Target| o.name == t.name) {
                return Err(bad_t("the name is used twice".into()));
            }
            targets.push(Target {
                name: t.name,
                config: t.config,
                width,
                height,
                precision: t.precision,
                threads: t.threads,
                p95_budget_ms: t.p95_ms,
                machine,
            });
        }
        let weights = spec.weights.map(|w| path.parent().unwrap_or(Path::new("")).join(w));
        if let Some(w) = &weights {
            if !w.is_file() {
                return Err(bad(format!("weights {} is not a file", w.display())));
            }
        }
        Ok(Budgets {
            weights,
            path: path.to_path_buf(),
            iters: spec.iters,
            warmup: spec.warmup,
            drift_frames: spec.drift_frames,
            seed: spec.seed,
            targets,
        })
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct BudgetRow {
    #[serde(flatten)]
    pub target: Target,
    pub model: PathBuf,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    pub load_ms: f64,
    /// Peak resident memory while this target was loaded and timed (MiB).
    pub peak_rss_mb: f64,
    /// Against the fp32 model of the same configuration and size (zero for fp32 itself).
    pub drift: Metrics,
    pub drift_frames: usize,
    pub within_budget: bool,
    /// The kernel family this target's ops ran on.
    pub kernels: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct BudgetReport {
    pub budgets: PathBuf,
    /// The CPU every figure of this report comes from.
    pub cpu: String,
    pub dataset: String,
    pub iters: usize,
    pub warmup: usize,
    pub rows: Vec<BudgetRow>,
}

pub const PLOT: &str = "drift_vs_latency.png";

impl BudgetReport {
    pub fn misses(&self) -> usize {
        self.rows.iter().filter(|r| !r.within_budget).count()
    }

    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "# Latency budgets: {}\n", self.budgets.display());
        let _ = writeln!(
            s,
            "Measured on {}. Drift frames from `{}`; {} timed runs after {} warm-up per target.\n",
            self.cpu, self.dataset, self.iters, self.warmup
        );
        let _ = writeln!(
            s,
            "| target | machine | config | size | precision | kernels | threads | p50 ms | p95 ms | p99 ms | budget p95 ms | status | peak RSS MB | drift abs_rel | drift a1 |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
        );
        for r in &self.rows {
            let t = &r.target;
            let _ = writeln!(
                s,
                "| {} | {} | {} | {}x{} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {:.0} | {:.5} | {:.4} |",
                t.name,
                t.machine,
                t.config,
                t.width,
                t.height,
                t.precision,
                r.kernels,
                t.threads,
                r.p50_ms,
                r.p95_ms,
                r.p99_ms,
                t.p95_budget_ms,
                if r.within_budget { "within" } else { "OVER" },
                r.peak_rss_mb,
                r.drift.abs_rel,
                r.drift.a1
            );
        }
        let _ = writeln!(
            s,
            "\n`{PLOT}`: x = p95 latency (ms), y = drift abs_rel against fp32; blue = fp32, orange = int8; marker shape = input size (circle, square, diamond, triangle in the order sizes first appear above); dashed red = budgets."
        );
        s
    }

    /// Writes report.json, report.md and the plot into `dir`, each atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
        let json =
            serde_json::to_vec_pretty(self).map_err(|e| Error::Invalid(format!("report: {e}")))?;
        write_atomic(&dir.join(crate::report::JSON), &json)?;
        write_atomic(&dir.join(crate::report::MARKDOWN), self.markdown().as_bytes())?;
        let mut sizes: Vec<(usize, usize)> = Vec::new();
        let points: Vec<plot::Point> = self
            .rows
            .iter()
            .map(|r| {
                let size = (r.target.width, r.target.height);
                if !sizes.contains(&size) {
                    sizes.push(size);
                }
                plot::Point {
                    p95_ms: r.p95_ms,
                    drift: r.drift.abs_rel,
                    precision: r.target.precision.clone(),
                    size_index: sizes.iter().position(|s| *s == size).unwrap_or(0),
                    label: r.target.name.clone(),
                    size: format!("{}x{}", size.0, size.1),
                }
            })
            .collect();
        let mut budgets: Vec<f64> = self.rows.iter().map(|r| r.target.p95_budget_ms).collect();
        budgets.dedup();
        let img = plot::drift_vs_latency(&points, &budgets);
        let mut png = std::io::Cursor::new(Vec::new());
        img.write_to(&mut png, image::ImageFormat::Png)
            .map_err(|e| Error::Invalid(format!("encoding the plot: {e}")))?;
        write_atomic(&dir.join(PLOT), png.get_ref())?;
        Ok(())
    }
}

/// Resets the kernel's peak-RSS mark (Linux `clear_refs` 5) so each target's peak is its own.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// The first `n` decodable frames of `images` (bad frames are skipped).
fn drift_frames(images: &str, n: usize) -> Result<Vec<RgbImage>> {
    let mut source = open_source(images)?;
    let mut out = Vec::new();
    while out.len() < n {
        match source.next_frame() {
            Some(Ok(f)) => out.push(f.rgb),
            Some(Err(_)) => continue,
            None => break,
        }
    }
    if out.is_empty() {
        return Err(Error::Invalid(format!("{images}: no decodable frame to measure drift on")));
    }
    Ok(out)
}

/// Runs every target. Models go to `dir/models/`; `images` (a folder, glob or file) gives the
/// drift frames and the int8 calibration frames. `progress(target name, done, total)`.
pub fn run(
    budgets: &Budgets,
    images: &str,
    dir: &Path,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<BudgetReport> {
    let model_dir = dir.join("models");
    std::fs::create_dir_all(&model_dir)
        .map_err(|e| Error::Io { path: model_dir.clone(), source: e })?;
    let frames = drift_frames(images, budgets.drift_frames.max(1))?;
    let mut built: HashMap<String, PathBuf> = HashMap::new();
    let mut rows = Vec::new();
    let total = budgets.targets.len();
    let options = EvalOptions { garg_crop: false, ..EvalOptions::default() };
    for (i, t) in budgets.targets.iter().enumerate() {
        progress(&t.name, i, total);
        let stem = format!("{}-{}x{}", t.config, t.width, t.height);
        let fp32 = model_dir.join(format!("{stem}.fp32.onnx"));
        if let std::collections::hash_map::Entry::Vacant(e) = built.entry(format!("{stem}.fp32")) {
            let config = Config::preset(&t.config)?.with_size(t.width, t.height);
            let m = match &budgets.weights {
                Some(w) => models::build(
                    &config,
                    Weights::from_safetensors(w)?,
                    &format!("safetensors:{}", w.display()),
                )?,
                None => models::build(
                    &config,
                    Weights::seeded(budgets.seed),
                    &format!("seed:{}", budgets.seed),
                )?,
            };
            write_atomic(&fp32, &models::encode(&m.model))?;
            e.insert(fp32.clone());
        }
        let model = if t.precision == "int8" {
            let key = format!("{stem}.int8");
            match built.get(&key) {
                Some(p) => p.clone(),
                None => {
                    let out = model_dir.join(format!("{key}.onnx"));
                    let opts = cal::CalibrationOptions { threads: t.threads, ..Default::default() };
                    let c = cal::calibrate(&fp32, images, &out, &opts, &mut |_, _, _| {})?;
                    write_atomic(&out, &c.model_bytes)?;
                    let manifest = serde_json::to_vec_pretty(&c.manifest)
                        .map_err(|e| Error::Invalid(e.to_string()))?;
                    write_atomic(&cal::manifest::Manifest::path_for(&out), &manifest)?;
                    built.insert(key, out.clone());
                    out
                }
            }
        } else {
            fp32.clone()
        };
        let session_opts = SessionOptions { threads: t.threads, ..Default::default() };
        reset_peak_rss();
        let session = Session::load(&model, &session_opts)?;
        let b = bench(&session, &t.precision, budgets.iters, budgets.warmup, |_| {})?;
        let peak = peak_rss_mb();
        let mut drifts = Vec::new();
        if t.precision == "fp32" {
            for f in &frames {
                let m = session.infer(f)?;
                drifts.push(drift(&m, &m, &options)?);
            }
        } else {
            let reference = Session::load(&fp32, &session_opts)?;
            for f in &frames {
                drifts.push(drift(&reference.infer(f)?, &session.infer(f)?, &options)?);
            }
        }
        rows.push(BudgetRow {
            target: t.clone(),
            model,
            p50_ms: b.median_ms,
            p95_ms: b.p95_ms,
            p99_ms: b.p99_ms,
            mean_ms: b.mean_ms,
            load_ms: b.load_ms,
            peak_rss_mb: peak,
            drift: Metrics::mean(&drifts),
            drift_frames: drifts.len(),
            within_budget: b.p95_ms <= t.p95_budget_ms,
            kernels: b.kernels.clone(),
        });
        progress(&t.name, i + 1, total);
    }
    Ok(BudgetReport {
        budgets: budgets.path.clone(),
        cpu: edge_depth_runtime::cpu_model(),
        dataset: images.to_string(),
        iters: budgets.iters,
        warmup: budgets.warmup,
        rows,
    })
}
