//! Mixed precision by measurement (`--max-drift`): each quantizable layer is quantized alone and
//! its drift against fp32 measured on held-out frames, and each layer is timed on this CPU in the
//! all-int8 plan, the fp32 plan (charged with the ops the int8 plan fused into it: an up-sample
//! or Relu before a convolution, an activation or residual after a product) and, for the
//! convolutions, with 16-bit weights (two int8 planes on the integer kernels: twice its
//! products, its fusions kept). Then, starting from everything int8, layers step up one at a
//! time until the whole model's drift is at most the target: of the next CANDIDATES layers by
//! drift alone, each step (a convolution to 16-bit weights or to float, any other layer to
//! float) is measured in the whole model and the one that saves the most drift per millisecond
//! is taken. Drifts do not add up, so that overshoots, and a last pass steps layers back down,
//! the costliest first (the float ones, a float convolution to int8 or else to 16-bit weights,
//! then the widened ones), while the bound holds. The scan runs the candidates on the same
//! integer path the session uses, and scores drift as `eval` does.
//!
//! `--layer-times MANIFEST` charges the steps with the per-layer times of another scan instead
//! (its manifest's `sensitivity.per_layer`): a scan run on the deployment board prices the
//! layers for that board while calibrating on a host, and a fixed set of times makes the scan's
//! choices repeatable on a loaded machine.
//!
//! With `--weight-bits 6` the layers start at 6-bit weights and a layer's first step is to
//! 8-bit weights (timed in an all-8-bit plan), then to 16-bit or float; the last pass tries the
//! 8-bit ones back at 6 bits, the costliest first.
//!
//! Measured on the trained tiny model at 320x96 (Zen 3, BENCHMARKS.md): taking the most
//! sensitive layer alone each step, its float plan timed alone, kept the head's `output_conv.2`
//! float (the most sensitive alone, yet in the whole model float saved it 0.0004 of 0.0086 for
//! 3.2 ms); ordering all layers by drift alone per millisecond was worse still (1.20x the default
//! int8 latency against 1.13x). The scan's choice is only as good as its held-out frames: with 6
//! it fit them and drifted more than the default on other frames; with 12 it drifted less on
//! every set.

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

/// Layers whose steps up each step of the first pass measures in the whole model.
const CANDIDATES: usize = 4;

/// One step of the scan's first passes: a layer up to float or 16-bit weights, and the whole
/// model's drift after it.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ScanStep {
    pub node: String,
    pub to: String,
    pub drift: f64,
}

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
    /// With `--weight-bits 6`: the layer's time with 8-bit weights (0 otherwise).
    #[serde(default)]
    pub eight_bit_ms: f64,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SensitivityReport {
    /// The bound asked for; JSON has no infinity, so `--max-drift inf` is written as null.
    #[serde(deserialize_with = "null_as_infinity")]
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
    /// With `--weight-bits 6`: the layers the scan gave 8-bit weights, in the order it lifted
    /// them.
    #[serde(default)]
    pub eight_bit_weights: Vec<String>,
    /// The first passes' steps, in order.
    #[serde(default)]
    pub steps: Vec<ScanStep>,
    /// Layers the first passes stepped up that went back to int8 with the bound still met
    /// (the costliest first).
    #[serde(default)]
    pub restored_int8: Vec<String>,
    /// Drift of the model as written.
    pub final_drift: f64,
    /// Where the per-layer times came from when not measured on this CPU (`--layer-times`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub times_from: Option<String>,
    /// False when even the last step stayed above the target (then every layer is float).
    pub met: bool,
}

/// The drift measure of the scan: `eval`'s (the reference depth as truth, median scaling, depths
/// clamped to [1e-3, 80] m), on the whole frame, as the latency budgets score photos. Unclamped,
/// a pixel the fp32 head puts at zero inverse depth (sky: 10^6 m) outweighs the whole frame.
/// The owner of tract node `node`: the longest name in `owners` it is, or extends by `.`.
fn owner_of<'a>(node: &str, owners: &'a HashMap<String, String>) -> Option<&'a str> {
    let mut name = node;
    loop {
        if let Some(t) = owners.get(name) {
            return Some(t.as_str());
        }
        name = &name[..name.rfind('.')?];
    }
}

/// What float costs over int8 for a layer, on this CPU (ms).
fn float_cost(l: &LayerDrift) -> f64 {
    l.float_ms - l.int8_ms
}

/// What 16-bit weights cost over int8, on this CPU (ms).
fn widened_cost(l: &LayerDrift) -> f64 {
    l.wide_ms - l.int8_ms
}

/// What 8-bit weights cost over 6-bit ones, on this CPU (ms).
fn eight_bit_cost(l: &LayerDrift) -> f64 {
    l.eight_bit_ms - l.int8_ms
}

/// A number that JSON wrote as null for an infinity (serde_json writes non-finite floats so).
fn null_as_infinity<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    let v: Option<f64> = serde::Deserialize::deserialize(d)?;
    Ok(v.unwrap_or(f64::INFINITY))
}

/// One layer's times, as a scan measured them (ms; see [`LayerDrift`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerTimes {
    pub int8_ms: f64,
    pub float_ms: f64,
    pub wide_ms: f64,
    pub eight_bit_ms: f64,
}

/// Per-layer times given to the scan instead of measured (`--layer-times`).
#[derive(Debug, Clone)]
pub struct GivenTimes {
    /// Where they came from (a manifest's path), for the report and errors.
    pub source: String,
    pub layers: HashMap<String, LayerTimes>,
}

impl GivenTimes {
    /// The times of the scan recorded in the calibration manifest at `path`.
    pub fn from_manifest(path: &std::path::Path) -> Result<Self> {
        let manifest = crate::manifest::Manifest::read(path)?;
        let Some(report) = manifest.sensitivity else {
            return Err(crate::Error::ManifestMismatch {
                manifest: path.into(),
                reason: "no per-layer times: it was calibrated without --max-drift".into(),
            });
        };
        let mut layers = HashMap::new();
        for l in &report.per_layer {
            let t = LayerTimes {
                int8_ms: l.int8_ms,
                float_ms: l.float_ms,
                wide_ms: l.wide_ms,
                eight_bit_ms: l.eight_bit_ms,
            };
            if ![t.int8_ms, t.float_ms, t.wide_ms, t.eight_bit_ms]
                .iter()
                .all(|v| v.is_finite() && *v >= 0.0)
            {
                return Err(crate::Error::ManifestMismatch {
                    manifest: path.into(),
                    reason: format!("layer {:?}: times must be finite and >= 0: {t:?}", l.node),
                });
            }
            layers.insert(l.node.clone(), t);
        }
        Ok(GivenTimes { source: path.display().to_string(), layers })
    }

    /// The times of `t`, or an error naming the source when it has none that fit.
    fn of(&self, t: &Target) -> Result<LayerTimes> {
        let missing = |what: &str| {
            crate::Error::Invalid(format!(
                "layer times from {}: {what} for layer {:?} (a manifest of another model or \
                 --weight-bits?)",
                self.source, t.node
            ))
        };
        let times = *self.layers.get(&t.node).ok_or_else(|| missing("no times"))?;
        if t.weight_bits == 6 && times.eight_bit_ms <= 0.0 {
            return Err(missing("no 8-bit weight time"));
        }
        if t.can_widen() && times.wide_ms <= 0.0 {
            return Err(missing("no 16-bit weight time"));
        }
        Ok(times)
    }
}

pub fn scan_options() -> EvalOptions {
    EvalOptions { garg_crop: false, ..EvalOptions::default() }
}

pub(crate) struct Scan<'a> {
    pub float_model: &'a ModelProto,
    pub quantizers: &'a BTreeMap<String, crate::range::ActivationQuantizer>,
    pub bias_corrections: &'a BTreeMap<String, Vec<f32>>,
    pub rounded: &'a crate::qdq::RoundedWeights,
    pub held_out: &'a [(String, Vec<f32>)],
    /// fp32 depth on the held-out frames.
    pub reference: Vec<DepthMap>,
    pub threads: usize,
    /// Per-layer times to charge instead of timing the layers here.
    pub given_times: Option<&'a GivenTimes>,
}

impl Scan<'_> {
    /// A session of the model with exactly `targets` quantized.
    fn candidate(&self, targets: &[Target]) -> Result<Session> {
        let mut m = self.float_model.clone();
        insert_qdq(&mut m, targets, self.quantizers, self.bias_corrections, self.rounded)?;
        let bytes = prost::Message::encode_to_vec(&m);
        let loaded = load_model_bytes(std::path::Path::new("<sensitivity candidate>"), &bytes)?;
        Ok(Session::new(&loaded, &SessionOptions { threads: self.threads, ..Default::default() })?)
    }

    /// Every tract node's time in `session` (ms, the median of the profiled runs).
    fn node_times(&self, session: &Session) -> Result<HashMap<String, f64>> {
        let Some((_, x)) = self.held_out.first() else { return Ok(HashMap::new()) };
        let mut samples: HashMap<String, Vec<f64>> = HashMap::new();
        for _ in 0..PROFILE_RUNS {
            let mut run: HashMap<String, f64> = HashMap::new();
            for t in session.profile(x.clone())? {
                *run.entry(t.node).or_default() += t.time.as_secs_f64() * 1e3;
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

    /// Each target's time in `session` (ms): tract's pieces of one ONNX node (`name.*`) count
    /// under the longest owner name they extend; `owners` maps ONNX node names to the target
    /// charged with them.
    fn layer_times(
        &self,
        session: &Session,
        owners: &HashMap<String, String>,
    ) -> Result<HashMap<String, f64>> {
        let mut times: HashMap<String, f64> = HashMap::new();
        for (node, ms) in self.node_times(session)? {
            if let Some(target) = owner_of(&node, owners) {
                *times.entry(target.to_string()).or_default() += ms;
            }
        }
        Ok(times)
    }

    /// The float plan's times, each target charged also with the ONNX nodes next to it that
    /// the int8 plan fused into it (an up-sample or Relu before a convolution, a Relu, GELU or
    /// residual Add after a product): what going float costs around the layer.
    fn float_times(
        &self,
        targets: &[Target],
        int8_nodes: &std::collections::HashSet<String>,
    ) -> Result<HashMap<String, f64>> {
        let mut owners: HashMap<String, String> =
            targets.iter().map(|t| (t.node.clone(), t.node.clone())).collect();
        if let Some(g) = self.float_model.graph.as_ref() {
            let target_of: HashMap<&str, &str> =
                targets.iter().map(|t| (t.node.as_str(), t.node.as_str())).collect();
            let mut readers: HashMap<&str, Vec<&str>> = HashMap::new();
            let mut producer: HashMap<&str, &str> = HashMap::new();
            for n in &g.node {
                for i in &n.input {
                    readers.entry(i.as_str()).or_default().push(n.name.as_str());
                }
                for o in &n.output {
                    producer.insert(o.as_str(), n.name.as_str());
                }
            }
            // The ONNX names the int8 plan still runs: its nodes and their `.` prefixes.
            let mut in_int8: std::collections::HashSet<&str> = std::collections::HashSet::new();
            for node in int8_nodes {
                let mut name = node.as_str();
                loop {
                    in_int8.insert(name);
                    match name.rfind('.') {
                        Some(i) => name = &name[..i],
                        None => break,
                    }
                }
            }
            for n in &g.node {
                if target_of.contains_key(n.name.as_str()) || in_int8.contains(n.name.as_str()) {
                    continue;
                }
                // Read by one target only, or reading a target's output.
                let read_by: Vec<&str> = n
                    .output
                    .iter()
                    .flat_map(|o| readers.get(o.as_str()).into_iter().flatten().copied())
                    .collect();
                let next = match read_by[..] {
                    [one] => target_of.get(one).copied(),
                    _ => None,
                };
                let previous = n
                    .input
                    .iter()
                    .find_map(|i| producer.get(i.as_str()).and_then(|p| target_of.get(p)));
                if let Some(t) = next.or(previous.copied()) {
                    owners.insert(n.name.clone(), t.to_string());
                }
            }
        }
        self.layer_times(&self.candidate(&[])?, &owners)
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

    /// Each of `layers` (in order) whose weights in `kept` are `from` bits, tried at `to(node)`
    /// bits and left there while the whole model's drift stays within `max_drift`; returns the
    /// nodes that moved.
    fn step_down(
        &self,
        kept: &mut Vec<Target>,
        drift: &mut f64,
        max_drift: f64,
        layers: &[&LayerDrift],
        from: u8,
        to: &dyn Fn(&str) -> u8,
    ) -> Result<Vec<String>> {
        let mut moved = vec![];
        for layer in layers {
            let Some(i) = kept.iter().position(|t| t.node == layer.node) else { continue };
            if kept[i].weight_bits != from {
                continue;
            }
            let mut trial = kept.clone();
            trial[i].weight_bits = to(&layer.node);
            let d = self.drift(&trial)?;
            if d <= max_drift {
                (*kept, *drift) = (trial, d);
                moved.push(layer.node.clone());
            }
        }
        Ok(moved)
    }

    /// Each target's times measured on this CPU: the all-int8 plan, the float plan (with what
    /// the int8 plan fused around the layer), 16-bit weights and, for 6-bit layers, 8-bit ones.
    fn measured_times(&self, targets: &[Target]) -> Result<HashMap<String, LayerTimes>> {
        let own: HashMap<String, String> =
            targets.iter().map(|t| (t.node.clone(), t.node.clone())).collect();
        let int8_nodes = self.node_times(&self.candidate(targets)?)?;
        let int8_times: HashMap<String, f64> = {
            let mut times: HashMap<String, f64> = HashMap::new();
            for (node, ms) in &int8_nodes {
                if let Some(t) = owner_of(node, &own) {
                    *times.entry(t.to_string()).or_default() += ms;
                }
            }
            times
        };
        let float_times = self.float_times(targets, &int8_nodes.keys().cloned().collect())?;
        let all_wide: Vec<Target> = targets
            .iter()
            .map(|t| Target {
                weight_bits: if t.can_widen() { 16 } else { t.weight_bits },
                ..t.clone()
            })
            .collect();
        let wide_times = self.layer_times(&self.candidate(&all_wide)?, &own)?;
        let six_bit = targets.iter().any(|t| t.weight_bits == 6);
        let eight_bit_times = if six_bit {
            let all_eight: Vec<Target> = targets
                .iter()
                .map(|t| Target { weight_bits: t.weight_bits.max(8), ..t.clone() })
                .collect();
            self.layer_times(&self.candidate(&all_eight)?, &own)?
        } else {
            HashMap::new()
        };
        Ok(targets
            .iter()
            .map(|t| {
                let get = |m: &HashMap<String, f64>| m.get(&t.node).copied().unwrap_or(0.0);
                let times = LayerTimes {
                    int8_ms: get(&int8_times),
                    float_ms: get(&float_times),
                    wide_ms: if t.can_widen() { get(&wide_times) } else { 0.0 },
                    eight_bit_ms: if t.weight_bits == 6 { get(&eight_bit_times) } else { 0.0 },
                };
                (t.node.clone(), times)
            })
            .collect())
    }

    /// Runs the scan; returns the targets to quantize and the report.
    pub fn run(
        &self,
        targets: &[Target],
        max_drift: f64,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<(Vec<Target>, SensitivityReport)> {
        let total_steps = targets.len() + 1;
        let times: HashMap<String, LayerTimes> = match self.given_times {
            Some(given) => targets
                .iter()
                .map(|t| {
                    let mut times = given.of(t)?;
                    // Only the steps this layer can take.
                    if !t.can_widen() {
                        times.wide_ms = 0.0;
                    }
                    if t.weight_bits != 6 {
                        times.eight_bit_ms = 0.0;
                    }
                    Ok((t.node.clone(), times))
                })
                .collect::<Result<_>>()?,
            None => self.measured_times(targets)?,
        };
        progress(1, total_steps);
        let mut per_layer = Vec::with_capacity(targets.len());
        for (i, t) in targets.iter().enumerate() {
            let drift = self.drift(std::slice::from_ref(t))?;
            let l = times[&t.node];
            per_layer.push(LayerDrift {
                node: t.node.clone(),
                drift,
                int8_ms: l.int8_ms,
                float_ms: l.float_ms,
                wide_ms: l.wide_ms,
                eight_bit_ms: l.eight_bit_ms,
            });
            progress(i + 2, total_steps);
        }
        per_layer.sort_by(|a, b| b.drift.total_cmp(&a.drift).then(a.node.cmp(&b.node)));
        let all_int8_drift = self.drift(targets)?;
        let mut kept: Vec<Target> = targets.to_vec();
        let (mut kept_float, mut widened, mut eight_bit) = (vec![], vec![], vec![]);
        let mut drift = all_int8_drift;
        let mut steps = vec![];
        // First pass, while above the bound: the next CANDIDATES layers not yet stepped (most
        // sensitive alone first), each step measured in the whole model (a convolution to 16-bit
        // weights or to float, any other layer to float); the one that saves the most drift per
        // millisecond is taken. When none saves any, the most sensitive goes float, so that
        // every step moves on.
        let mut stepped: std::collections::HashSet<&str> = std::collections::HashSet::new();
        while drift > max_drift {
            let candidates: Vec<(usize, &LayerDrift)> = per_layer
                .iter()
                .filter(|l| !stepped.contains(l.node.as_str()))
                .filter_map(|l| kept.iter().position(|t| t.node == l.node).map(|i| (i, l)))
                .take(CANDIDATES)
                .collect();
            let Some(&(first, first_layer)) = candidates.first() else { break };
            // Each option: the trial targets, the step's weight bits (0: float), its cost.
            let mut best: Option<(f64, Vec<Target>, f64, &LayerDrift, u8)> = None;
            for &(i, layer) in &candidates {
                let mut options = vec![];
                if kept[i].weight_bits == 6 {
                    let mut eight = kept.clone();
                    eight[i].weight_bits = 8;
                    options.push((eight, 8, eight_bit_cost(layer)));
                }
                if kept[i].can_widen() {
                    let mut widen = kept.clone();
                    widen[i].weight_bits = 16;
                    options.push((widen, 16, widened_cost(layer)));
                }
                let mut float = kept.clone();
                float.remove(i);
                options.push((float, 0, float_cost(layer)));
                for (trial, bits, ms) in options {
                    let d = self.drift(&trial)?;
                    let score = (drift - d) / ms.max(MIN_COST_MS);
                    if best.as_ref().is_none_or(|b| score > b.0) {
                        best = Some((score, trial, d, layer, bits));
                    }
                }
            }
            let (layer, bits) = match best {
                Some((score, trial, d, layer, bits)) if score > 0.0 => {
                    (kept, drift) = (trial, d);
                    (layer, bits)
                }
                _ => {
                    kept.remove(first);
                    drift = self.drift(&kept)?;
                    (first_layer, 0)
                }
            };
            // A layer lifted to 8 bits may step again (to 16-bit weights or float).
            if bits != 8 {
                stepped.insert(layer.node.as_str());
            }
            let to = match bits {
                8 => {
                    eight_bit.push(layer.node.clone());
                    "8-bit weights"
                }
                16 => {
                    eight_bit.retain(|n| n != &layer.node);
                    widened.push(layer.node.clone());
                    "int16 weights"
                }
                _ => {
                    eight_bit.retain(|n| n != &layer.node);
                    kept_float.push(layer.node.clone());
                    "float"
                }
            };
            steps.push(ScanStep { node: layer.node.clone(), to: to.into(), drift });
        }
        // Every layer stepped and still above: the widened convolutions to float, the most
        // sensitive first.
        for layer in &per_layer {
            if drift <= max_drift {
                break;
            }
            let Some(i) = kept.iter().position(|t| t.node == layer.node && t.weight_bits == 16)
            else {
                continue;
            };
            kept.remove(i);
            widened.retain(|n| n != &layer.node);
            kept_float.push(layer.node.clone());
            drift = self.drift(&kept)?;
            steps.push(ScanStep { node: layer.node.clone(), to: "float".into(), drift });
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
                if t.weight_bits == 6 {
                    steps.push(Target { weight_bits: 8, ..t.clone() });
                }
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
                        } else if step.weight_bits > t.weight_bits {
                            eight_bit.push(layer.node.clone());
                        } else {
                            restored.push(layer.node.clone());
                        }
                        drift = d;
                        break;
                    }
                }
            }
            // Back to the layer's own width (8, or 6 with --weight-bits 6).
            let own_bits =
                |node: &str| targets.iter().find(|t| t.node == node).map_or(8, |t| t.weight_bits);
            let narrowed =
                self.step_down(&mut kept, &mut drift, max_drift, &by_int8, 16, &own_bits)?;
            widened.retain(|n| !narrowed.contains(n));
            restored.extend(narrowed);
            // The layers lifted to 8-bit weights back to 6 bits, the costliest first.
            let mut by_eight: Vec<&LayerDrift> =
                per_layer.iter().filter(|l| eight_bit.contains(&l.node)).collect();
            by_eight.sort_by(|a, b| {
                eight_bit_cost(b).total_cmp(&eight_bit_cost(a)).then(a.node.cmp(&b.node))
            });
            let narrowed =
                self.step_down(&mut kept, &mut drift, max_drift, &by_eight, 8, &|_| 6)?;
            eight_bit.retain(|n| !narrowed.contains(n));
        }
        let report = SensitivityReport {
            max_drift,
            held_out_frames: self.held_out.iter().map(|(n, _)| n.clone()).collect(),
            per_layer,
            all_int8_drift,
            kept_float,
            widened_weights: widened,
            eight_bit_weights: eight_bit,
            steps,
            restored_int8: restored,
            final_drift: drift,
            met: drift <= max_drift,
            times_from: self.given_times.map(|g| g.source.clone()),
        };
        Ok((kept, report))
    }
}
