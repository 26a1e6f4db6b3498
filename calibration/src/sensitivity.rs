//! Mixed precision by measurement (`--max-drift`): each quantizable layer is quantized alone and
//! its drift against fp32 measured on held-out frames, and each layer's time is measured on this
//! CPU in the all-int8 and the fp32 plan. Then, starting from everything int8, the most sensitive
//! layers step up one at a time until the whole model's drift is at most the target: a
//! convolution first to 16-bit weights (two int8 planes on the integer kernels: twice its
//! products, its fusions kept, where float costs tract's convolution plus whatever no longer
//! fuses around it), any other layer to float; if every layer has stepped and the bound still
//! fails, the widened convolutions go float, most sensitive first. Drifts do not add up, so that
//! overshoots, and a last pass steps layers back down, the costliest first (the float ones, a
//! float convolution to int8 or else to 16-bit weights, then the widened ones), while the bound
//! holds. The scan runs the candidates on the same integer path the session uses, and scores
//! drift as `eval` does.
//!
//! Ordering the first pass by drift per millisecond instead was measured worse (tiny 320x96,
//! Zen 3: 1.20x the default int8 latency against 1.13x): a layer timed alone misses what going
//! float costs around it (a layer norm, GELU or residual no longer fused into its product), and
//! the sub-0.1 ms layers it favours are timed within noise.

use std::collections::{BTreeMap, HashMap};

use edge_depth_metrics::{drift, EvalOptions};
use edge_depth_runtime::model::load_model_bytes;
use edge_depth_runtime::postprocess::DepthMap;
use edge_depth_runtime::session::{Session, SessionOptions};
use tract_onnx::pb::ModelProto;

use crate::plan::Target;
use crate::qdq::insert_qdq;
use crate::Result;

/// Profiled runs per plan; each node's median is its time.
const PROFILE_RUNS: usize = 5;

/// A layer whose float plan is not at least this much slower stays float in the second pass.
const MIN_COST_MS: f64 = 0.01;

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct LayerDrift {
    pub node: String,
    /// Drift AbsRel against fp32 (as `eval` scores it) with only this layer quantized.
    pub drift: f64,
    /// The layer's time in the all-int8 plan on this CPU (ms, median of the profiled runs).
    #[serde(default)]
    pub int8_ms: f64,
    /// The layer's time in the fp32 plan on this CPU.
    #[serde(default)]
    pub float_ms: f64,
    /// A convolution's time with 16-bit weights on this CPU (0 for other layers).
    #[serde(default)]
    pub wide_ms: f64,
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
    /// Convolutions the scan gave 16-bit weights, in the order it lifted them.
    #[serde(default)]
    pub widened_weights: Vec<String>,
    /// Layers the first passes stepped up that went back to int8 with the bound still met
    /// (the costliest first).
    #[serde(default)]
    pub restored_int8: Vec<String>,
    /// Drift of the model as written.
    pub final_drift: f64,
    /// False when even the last step stayed above the target (then every layer is float).
    pub met: bool,
}

/// The drift measure of the scan: `eval`'s (the reference depth as truth, median scaling, depths
/// clamped to [1e-3, 80] m), on the whole frame, as the latency budgets score photos. Unclamped,
/// a pixel the fp32 head puts at zero inverse depth (sky: 10^6 m) outweighs the whole frame.
/// What float costs over int8 for a layer, on this CPU (ms).
fn float_cost(l: &LayerDrift) -> f64 {
    l.float_ms - l.int8_ms
}

/// What 16-bit weights cost over int8, on this CPU (ms).
fn widened_cost(l: &LayerDrift) -> f64 {
    l.wide_ms - l.int8_ms
}

pub fn scan_options() -> EvalOptions {
    EvalOptions { garg_crop: false, ..EvalOptions::default() }
}

pub(crate) struct Scan<'a> {
    pub float_model: &'a ModelProto,
    pub quantizers: &'a BTreeMap<String, crate::range::ActivationQuantizer>,
    pub bias_corrections: &'a BTreeMap<String, Vec<f32>>,
    pub held_out: &'a [(String, Vec<f32>)],
    /// fp32 depth on the held-out frames.
    pub reference: Vec<DepthMap>,
    pub threads: usize,
}

impl Scan<'_> {
    /// A session of the model with exactly `targets` quantized.
    fn candidate(&self, targets: &[Target]) -> Result<Session> {
        let mut m = self.float_model.clone();
        insert_qdq(&mut m, targets, self.quantizers, self.bias_corrections)?;
        let bytes = prost::Message::encode_to_vec(&m);
        let loaded = load_model_bytes(std::path::Path::new("<sensitivity candidate>"), &bytes)?;
        Ok(Session::new(&loaded, &SessionOptions { threads: self.threads, ..Default::default() })?)
    }

    /// Each target's time in `session` (ms): tract's pieces of one ONNX node (`name.*`) count
    /// under the longest target name they extend.
    fn layer_times(&self, session: &Session, targets: &[Target]) -> Result<HashMap<String, f64>> {
        let Some((_, x)) = self.held_out.first() else { return Ok(HashMap::new()) };
        let mut samples: HashMap<String, Vec<f64>> = HashMap::new();
        for _ in 0..PROFILE_RUNS {
            let mut run: HashMap<String, f64> = HashMap::new();
            for t in session.profile(x.clone())? {
                let owner = targets
                    .iter()
                    .map(|t| t.node.as_str())
                    .filter(|name| {
                        t.node == *name
                            || t.node.strip_prefix(name).is_some_and(|rest| rest.starts_with('.'))
                    })
                    .max_by_key(|name| name.len());
                if let Some(name) = owner {
                    *run.entry(name.to_string()).or_default() += t.time.as_secs_f64() * 1e3;
                }
            }
            for (name, ms) in run {
                samples.entry(name).or_default().push(ms);
            }
        }
        Ok(samples
            .into_iter()
            .map(|(name, mut v)| {
                v.sort_by(f64::total_cmp);
                (name, v[v.len() / 2])
            })
            .collect())
    }

    /// Drift of the model with exactly `targets` quantized.
    fn drift(&self, targets: &[Target]) -> Result<f64> {
        if targets.is_empty() {
            return Ok(0.0);
        }
        let session = self.candidate(targets)?;
        let mut total = 0.0;
        for ((_, x), r) in self.held_out.iter().zip(&self.reference) {
            let out = session.run_nchw(x.clone())?;
            total += drift(r, &out, &scan_options())
                .map_err(|e| crate::Error::Invalid(format!("sensitivity scan: {e}")))?
                .abs_rel;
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
        let total_steps = targets.len() + 1;
        let float_times = self.layer_times(&self.candidate(&[])?, targets)?;
        let int8_times = self.layer_times(&self.candidate(targets)?, targets)?;
        let all_wide: Vec<Target> = targets
            .iter()
            .map(|t| Target {
                weight_bits: if t.can_widen() { 16 } else { t.weight_bits },
                ..t.clone()
            })
            .collect();
        let wide_times = self.layer_times(&self.candidate(&all_wide)?, targets)?;
        progress(1, total_steps);
        let mut per_layer = Vec::with_capacity(targets.len());
        for (i, t) in targets.iter().enumerate() {
            let drift = self.drift(std::slice::from_ref(t))?;
            let int8_ms = int8_times.get(&t.node).copied().unwrap_or(0.0);
            let float_ms = float_times.get(&t.node).copied().unwrap_or(0.0);
            let wide_ms =
                if t.can_widen() { wide_times.get(&t.node).copied().unwrap_or(0.0) } else { 0.0 };
            per_layer.push(LayerDrift { node: t.node.clone(), drift, int8_ms, float_ms, wide_ms });
            progress(i + 2, total_steps);
        }
        per_layer.sort_by(|a, b| b.drift.total_cmp(&a.drift).then(a.node.cmp(&b.node)));
        let all_int8_drift = self.drift(targets)?;
        let mut kept: Vec<Target> = targets.to_vec();
        let (mut kept_float, mut widened) = (vec![], vec![]);
        let mut drift = all_int8_drift;
        // Round 0: a convolution to 16-bit weights, anything else to float. Round 1: the
        // widened convolutions to float.
        for round in 0..2 {
            for layer in &per_layer {
                if drift <= max_drift {
                    break;
                }
                let Some(i) = kept.iter().position(|t| t.node == layer.node) else { continue };
                let wide = kept[i].weight_bits == 16;
                if round == 0 && kept[i].can_widen() {
                    // Both steps measured; the one that saves more drift per millisecond.
                    let mut widen = kept.clone();
                    widen[i].weight_bits = 16;
                    let mut float = kept.clone();
                    float.remove(i);
                    let (d16, d32) = (self.drift(&widen)?, self.drift(&float)?);
                    let per_ms = |d: f64, ms: f64| (drift - d) / ms.max(MIN_COST_MS);
                    if per_ms(d16, widened_cost(layer)) > per_ms(d32, float_cost(layer)) {
                        (kept, drift) = (widen, d16);
                        widened.push(layer.node.clone());
                    } else {
                        (kept, drift) = (float, d32);
                        kept_float.push(layer.node.clone());
                    }
                    continue;
                } else if (round == 0) != wide {
                    kept.remove(i);
                    widened.retain(|n| n != &layer.node);
                    kept_float.push(layer.node.clone());
                } else {
                    continue;
                }
                drift = self.drift(&kept)?;
            }
        }
        // Drifts do not add up, so the first passes overshoot: each layer that stepped up is
        // tried a step down, the costliest first, and stays there while the bound holds: float
        // layers back to int8 (a convolution that fails there to 16-bit weights), then the
        // widened ones back to int8, the costliest first.
        let mut restored = vec![];
        if drift <= max_drift {
            let cost = float_cost;
            let mut by_cost: Vec<&LayerDrift> = per_layer
                .iter()
                .filter(|l| kept_float.contains(&l.node) && cost(l) > MIN_COST_MS)
                .collect();
            by_cost.sort_by(|a, b| cost(b).total_cmp(&cost(a)).then(a.node.cmp(&b.node)));
            let mut by_int8: Vec<&LayerDrift> =
                per_layer.iter().filter(|l| widened.contains(&l.node)).collect();
            by_int8.sort_by(|a, b| {
                widened_cost(b).total_cmp(&widened_cost(a)).then(a.node.cmp(&b.node))
            });
            for layer in by_cost {
                let Some(t) = targets.iter().find(|t| t.node == layer.node) else { continue };
                let mut steps = vec![t.clone()];
                if t.can_widen() {
                    steps.push(Target { weight_bits: 16, ..t.clone() });
                }
                for step in steps {
                    let mut trial = kept.clone();
                    trial.push(step.clone());
                    let d = self.drift(&trial)?;
                    if d <= max_drift {
                        kept = trial;
                        kept_float.retain(|n| n != &layer.node);
                        if step.weight_bits == 16 {
                            widened.push(layer.node.clone());
                        } else {
                            restored.push(layer.node.clone());
                        }
                        drift = d;
                        break;
                    }
                }
            }
            for layer in by_int8 {
                let Some(i) = kept.iter().position(|t| t.node == layer.node) else { continue };
                if kept[i].weight_bits != 16 {
                    continue;
                }
                let mut trial = kept.clone();
                trial[i].weight_bits = 8;
                let d = self.drift(&trial)?;
                if d <= max_drift {
                    kept = trial;
                    widened.retain(|n| n != &layer.node);
                    restored.push(layer.node.clone());
                    drift = d;
                }
            }
        }
        let report = SensitivityReport {
            max_drift,
            held_out_frames: self.held_out.iter().map(|(n, _)| n.clone()).collect(),
            per_layer,
            all_int8_drift,
            kept_float,
            widened_weights: widened,
            restored_int8: restored,
            final_drift: drift,
            met: drift <= max_drift,
        };
        Ok((kept, report))
    }
}
