//! Mixed precision by measurement (`--max-drift`): each quantizable layer is quantized alone and
//! its drift against fp32 measured on held-out frames; then, starting from everything int8, the
//! most sensitive layers go back to float one at a time until the whole model's drift is at most
//! the target. The scan runs the quantized candidates on the same integer path the session uses.

use std::collections::BTreeMap;

use edge_depth_runtime::model::load_model_bytes;
use edge_depth_runtime::session::{Session, SessionOptions};
use tract_onnx::pb::ModelProto;

use crate::plan::Target;
use crate::qdq::insert_qdq;
use crate::Result;

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct LayerDrift {
    pub node: String,
    /// Mean depth AbsRel against fp32 with only this layer quantized.
    pub drift: f64,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SensitivityReport {
    pub max_drift: f64,
    /// Frames held out of the range statistics and used for the drift measurements.
    pub held_out_frames: Vec<String>,
    /// Every candidate layer, most sensitive first.
    pub per_layer: Vec<LayerDrift>,
    /// Drift with every candidate layer int8.
    pub all_int8_drift: f64,
    /// Layers the scan kept in float, in the order it removed them.
    pub kept_float: Vec<String>,
    /// Drift of the model as written.
    pub final_drift: f64,
    /// False when even the last step stayed above the target (then every layer is float).
    pub met: bool,
}

/// Mean AbsRel of depth (1 / inverse depth) of `other` against `reference`.
pub fn depth_abs_rel(reference: &[f32], other: &[f32]) -> f64 {
    let depth = |v: f32| 1.0 / (v.max(1e-6) as f64);
    let n = reference.len().max(1) as f64;
    reference.iter().zip(other).map(|(&r, &o)| (depth(r) - depth(o)).abs() / depth(r)).sum::<f64>()
        / n
}

pub(crate) struct Scan<'a> {
    pub float_model: &'a ModelProto,
    pub scales: &'a BTreeMap<String, f32>,
    pub held_out: &'a [(String, Vec<f32>)],
    /// fp32 outputs on the held-out frames.
    pub reference: Vec<Vec<f32>>,
    pub threads: usize,
}

impl Scan<'_> {
    /// Drift of the model with exactly `targets` quantized.
    fn drift(&self, targets: &[Target]) -> Result<f64> {
        if targets.is_empty() {
            return Ok(0.0);
        }
        let mut m = self.float_model.clone();
        insert_qdq(&mut m, targets, self.scales)?;
        let bytes = prost::Message::encode_to_vec(&m);
        let loaded = load_model_bytes(std::path::Path::new("<sensitivity candidate>"), &bytes)?;
        let session =
            Session::new(&loaded, &SessionOptions { threads: self.threads, ..Default::default() })?;
        let mut total = 0.0;
        for ((_, x), r) in self.held_out.iter().zip(&self.reference) {
            let out = session.run_nchw(x.clone())?.inverse;
            total += depth_abs_rel(r, &out);
        }
        Ok(total / self.held_out.len().max(1) as f64)
    }

    /// Runs the scan; returns the targets to quantize and the report.
    pub fn run(
        &self,
        targets: &[Target],
        max_drift: f64,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<(Vec<Target>, SensitivityReport)> {
        let total_steps = targets.len();
        let mut per_layer = Vec::with_capacity(targets.len());
        for (i, t) in targets.iter().enumerate() {
            per_layer.push(LayerDrift {
                node: t.node.clone(),
                drift: self.drift(std::slice::from_ref(t))?,
            });
            progress(i + 1, total_steps);
        }
        per_layer.sort_by(|a, b| b.drift.total_cmp(&a.drift).then(a.node.cmp(&b.node)));
        let all_int8_drift = self.drift(targets)?;
        let mut kept: Vec<Target> = targets.to_vec();
        let mut kept_float = vec![];
        let mut drift = all_int8_drift;
        for layer in &per_layer {
            if drift <= max_drift {
                break;
            }
            kept.retain(|t| t.node != layer.node);
            kept_float.push(layer.node.clone());
            drift = self.drift(&kept)?;
        }
        let report = SensitivityReport {
            max_drift,
            held_out_frames: self.held_out.iter().map(|(n, _)| n.clone()).collect(),
            per_layer,
            all_int8_drift,
            kept_float,
            final_drift: drift,
            met: drift <= max_drift,
        };
        Ok((kept, report))
    }
}
