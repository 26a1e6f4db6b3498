//! The evaluation report: `report.json` (machine-readable rows) and `report.md` (the same as
//! tables), both written atomically so a failed run never leaves a half report nor destroys the
//! previous one.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use edge_depth_runtime::atomic::write_atomic;
use serde::{Deserialize, Serialize};

use crate::metrics::{EvalOptions, Metrics};
use crate::{Error, Result};

/// Drift of a model's depth from the fp32 reference's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Drift {
    /// The seven metrics with the reference depth as truth (averaged over frames).
    #[serde(flatten)]
    pub vs_reference: Metrics,
    /// This row's ground-truth metrics minus the reference's (null without ground truth).
    pub gt_change: Option<Metrics>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedFrame {
    pub name: String,
    pub reason: String,
}

/// One dataset x shift x precision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub dataset: String,
    pub shift: String,
    pub precision: String,
    /// `reference` (the fp32 model drift is measured against) or `model`.
    pub role: String,
    pub model: String,
    /// Frames scored.
    pub frames: usize,
    /// Frames that could not be read and were left out.
    pub skipped: usize,
    pub gt: Option<Metrics>,
    /// Null for the reference row itself.
    pub drift: Option<Drift>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub dataset: String,
    pub data_root: PathBuf,
    pub model: PathBuf,
    /// How the model's plan computes (`Session::arithmetic`): int8 kernel family, attention precision.
    #[serde(default)]
    pub model_arithmetic: String,
    pub reference: Option<PathBuf>,
    pub protocol: EvalOptions,
    /// The parameters of every shift evaluated, by name.
    pub shifts: serde_json::Map<String, serde_json::Value>,
    pub rows: Vec<Row>,
    pub skipped_frames: Vec<SkippedFrame>,
}

pub const JSON: &str = "report.json";
pub const MARKDOWN: &str = "report.md";

/// One table line: the row's dataset, shift, precision and frame count, then `metrics`.
fn row_cells(r: &Row, metrics: &Option<Metrics>) -> String {
    format!("| {} | {} | {} | {} |{}", r.dataset, r.shift, r.precision, r.frames, cells(metrics))
}

fn cells(m: &Option<Metrics>) -> String {
    match m {
        Some(m) => m.to_array().iter().map(|v| format!(" {v:.4} |")).collect(),
        None => " - | - | - | - | - | - | - |".into(),
    }
}

const HEAD: &str = " abs_rel | sq_rel | rmse | rmse_log | a1 | a2 | a3 |";
const RULE: &str = "---|---|---|---|---|---|---|";

impl Report {
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "# Evaluation: {} ({})\n", self.dataset, self.data_root.display());
        let _ = write!(s, "Model `{}`", self.model.display());
        if !self.model_arithmetic.is_empty() {
            let _ = write!(s, " ({})", self.model_arithmetic);
        }
        if let Some(r) = &self.reference {
            let _ = write!(s, ", fp32 reference `{}`", r.display());
        }
        s.push('\n');
        let p = &self.protocol;
        let _ = writeln!(
            s,
            "\nProtocol: depth {}..{} m, Garg crop {}, median scaling {}{}.\n",
            p.min_depth,
            p.max_depth,
            p.garg_crop,
            p.median_scaling,
            if p.gt_below_max && !p.garg_crop {
                ", ground truth below the maximum only"
            } else {
                ""
            }
        );
        let _ = writeln!(s, "## Against ground truth\n\n| dataset | shift | precision | frames |{HEAD}\n|---|---|---|---|{RULE}");
        for r in &self.rows {
            let _ = writeln!(s, "{}", row_cells(r, &r.gt));
        }
        let _ = writeln!(s, "\n## Drift against the fp32 reference\n\n| dataset | shift | precision | frames |{HEAD}\n|---|---|---|---|{RULE}");
        for r in self.rows.iter().filter(|r| r.drift.is_some()) {
            let d = r.drift.map(|d| d.vs_reference);
            let _ = writeln!(s, "{}", row_cells(r, &d));
        }
        let _ = writeln!(s, "\n## Change of each ground-truth metric (model minus reference)\n\n| dataset | shift | precision |{HEAD}\n|---|---|---|{RULE}");
        for r in self.rows.iter().filter(|r| r.drift.is_some()) {
            let g = r.drift.and_then(|d| d.gt_change);
            let _ = writeln!(s, "| {} | {} | {} |{}", r.dataset, r.shift, r.precision, cells(&g));
        }
        if !self.skipped_frames.is_empty() {
            let _ = writeln!(s, "\n## Skipped frames\n");
            for f in &self.skipped_frames {
                let _ = writeln!(s, "- `{}`: {}", f.name, f.reason);
            }
        }
        s
    }

    /// Writes `report.json` and `report.md` into `dir` (created if needed), each atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
        let json =
            serde_json::to_vec_pretty(self).map_err(|e| Error::Invalid(format!("report: {e}")))?;
        write_atomic(&dir.join(JSON), &json)?;
        write_atomic(&dir.join(MARKDOWN), self.markdown().as_bytes())?;
        Ok(())
    }
}
