//! Cross-layer range equalisation: give every input channel of a quantized convolution the same
//! range before its activation gets one scale per tensor.
//!
//! If a convolution's output reaches the next convolution's input through per-channel linear
//! maps only (here: `Resize`), scaling the first one's output channel `c` (weights and bias) by
//! `1 / s_c` and the second one's input-channel-`c` weights by `s_c` leaves the float network's
//! function unchanged. Choosing `s_c` proportional to channel `c`'s measured range gives every
//! channel of the quantized tensor the same range, so none of them sits on a few codes of a
//! per-tensor scale set by the widest. The idea is Nagel et al.'s ("Data-Free Quantization",
//! 2019, section 4.1), which equalises the weights; this network's drift comes from the
//! activations (int8 weights with float activations drift 0.0023-0.0038 abs_rel on the trained
//! tiny model, float weights with int8 activations as much as all int8), so here the measured
//! activation ranges are equalised. The weight error this moves into the second convolution
//! (its per-output-channel scale now meets uneven columns) measured negligible.
//!
//! Only chains without a ReLU are equalised: through a ReLU the rewrite is exact too (it is
//! positively homogeneous), but on the trained tiny model it measured no gain there
//! (BENCHMARKS.md, "Cross-layer equalisation").

use std::collections::HashMap;

use tract_onnx::pb::{ModelProto, NodeProto, TensorProto};

use crate::plan::Target;
use crate::qdq::f32_values;
use crate::{Error, Result};

/// The bound on one channel's scale (and its inverse): a dead or near-dead channel must not
/// blow up the weights of the convolution that reads it.
pub const MAX_SCALE: f32 = 16.0;

/// A producer convolution whose output channels feed `consumer`'s input channels one to one.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    pub producer: String,
    pub consumer: String,
    /// Ops between them (only `Resize` today), in data-flow order.
    pub through: Vec<String>,
    /// The consumer's input: the tensor whose per-channel ranges decide the scales.
    pub tensor: String,
    pub channels: usize,
}

/// What the manifest records per equalised pair.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Equalized {
    pub producer: String,
    pub consumer: String,
    pub through: Vec<String>,
    pub tensor: String,
    pub channels: usize,
    /// Widest over narrowest measured channel range (live channels) before equalisation.
    pub range_spread: f32,
    pub min_scale: f32,
    pub max_scale: f32,
}

fn groups(n: &NodeProto) -> i64 {
    n.attribute.iter().find(|a| a.name == "group").map(|a| a.i).unwrap_or(1)
}

/// `Resize` is linear in the values it reads, except in `tf_crop_and_resize` mode, which writes
/// a constant outside the crop.
fn is_linear_resize(n: &NodeProto) -> bool {
    n.op_type == "Resize"
        && !n.attribute.iter().any(|a| {
            a.name == "coordinate_transformation_mode" && a.s.as_slice() == b"tf_crop_and_resize"
        })
}

/// Every producer/consumer pair the rewrite applies to exactly: the consumer a quantized,
/// ungrouped `Conv`; the producer a `Conv` with constant weights (and bias); each tensor between
/// them read by the next op only and not a graph output; no initializer shared with another node.
pub fn find_pairs(model: &ModelProto, targets: &[Target]) -> Vec<Pair> {
    let Some(g) = model.graph.as_ref() else { return vec![] };
    let producer: HashMap<&str, &NodeProto> =
        g.node.iter().flat_map(|n| n.output.iter().map(move |o| (o.as_str(), n))).collect();
    let mut readers: HashMap<&str, usize> = HashMap::new();
    for n in &g.node {
        for i in &n.input {
            *readers.entry(i.as_str()).or_default() += 1;
        }
    }
    let outputs: Vec<&str> = g.output.iter().map(|o| o.name.as_str()).collect();
    let dims: HashMap<&str, &[i64]> =
        g.initializer.iter().map(|t| (t.name.as_str(), t.dims.as_slice())).collect();
    let private = |t: &str| dims.contains_key(t) && readers.get(t) == Some(&1);
    let single_use = |t: &str| readers.get(t) == Some(&1) && !outputs.contains(&t);

    let mut pairs = vec![];
    for t in targets.iter().filter(|t| t.op == "Conv") {
        let Some(consumer) = g.node.iter().find(|n| n.name == t.node) else { continue };
        let Some(w2) = consumer.input.get(1).filter(|w| private(w)) else { continue };
        if groups(consumer) != 1 || dims[w2.as_str()].len() != 4 {
            continue;
        }
        let channels = dims[w2.as_str()][1] as usize;
        let mut tensor = t.activation.as_str();
        let mut through = vec![];
        let found = loop {
            if !single_use(tensor) {
                break None;
            }
            let Some(&n) = producer.get(tensor) else { break None };
            if is_linear_resize(n) && n.input.first().is_some_and(|i| i.as_str() != tensor) {
                through.push(n.op_type.clone());
                tensor = n.input[0].as_str();
                continue;
            }
            break (n.op_type == "Conv").then_some(n);
        };
        let Some(p) = found else { continue };
        let weight_ok = p.input.get(1).is_some_and(|w| {
            private(w) && dims[w.as_str()].len() == 4 && dims[w.as_str()][0] as usize == channels
        });
        let bias_ok = p.input.get(2).is_none_or(|b| b.is_empty() || private(b));
        if !weight_ok || !bias_ok || p.name.is_empty() || p.name == consumer.name {
            continue;
        }
        through.reverse();
        pairs.push(Pair {
            producer: p.name.clone(),
            consumer: consumer.name.clone(),
            through,
            tensor: t.activation.clone(),
            channels,
        });
    }
    pairs
}

/// Per channel of one NCHW tensor (batch 1): the largest |x| seen.
#[derive(Debug, Clone)]
pub struct ChannelAbsMax {
    pub max: Vec<f32>,
}

impl ChannelAbsMax {
    pub fn new(channels: usize) -> Self {
        ChannelAbsMax { max: vec![0.0; channels] }
    }

    pub fn update(&mut self, name: &str, values: &[f32]) -> Result<()> {
        let c = self.max.len();
        if c == 0 || !values.len().is_multiple_of(c) {
            return Err(Error::Invalid(format!(
                "equalisation: {name} has {} values, not a multiple of its {c} channels",
                values.len()
            )));
        }
        for (m, plane) in self.max.iter_mut().zip(values.chunks_exact(values.len() / c)) {
            *m = plane.iter().fold(*m, |m, x| m.max(x.abs()));
        }
        Ok(())
    }
}

/// `s_c` = channel `c`'s range over the geometric mean of the live channels' ranges, within
/// [1 / MAX_SCALE, MAX_SCALE]; channels that never left zero keep 1. Dividing channel `c` by
/// `s_c` brings every live channel to the same range (the geometric mean keeps the weights'
/// overall magnitude where it was).
pub fn scales(absmax: &[f32]) -> Vec<f32> {
    let live: Vec<f32> =
        absmax.iter().copied().filter(|a| a.is_finite() && *a > f32::MIN_POSITIVE).collect();
    if live.is_empty() {
        return vec![1.0; absmax.len()];
    }
    let mean_log = live.iter().map(|a| (*a as f64).ln()).sum::<f64>() / live.len() as f64;
    let centre = mean_log.exp() as f32;
    absmax
        .iter()
        .map(|&a| {
            if a.is_finite() && a > f32::MIN_POSITIVE {
                (a / centre).clamp(1.0 / MAX_SCALE, MAX_SCALE)
            } else {
                1.0
            }
        })
        .collect()
}

fn set_f32(t: &mut TensorProto, values: &[f32]) {
    t.raw_data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    t.float_data.clear();
}

fn initializer<'a>(model: &'a mut ModelProto, name: &str) -> Result<&'a mut TensorProto> {
    model
        .graph
        .as_mut()
        .and_then(|g| g.initializer.iter_mut().find(|t| t.name == name))
        .ok_or_else(|| Error::Invalid(format!("equalisation: initializer {name} not found")))
}

/// Rewrites the pair's weights (and the producer's bias) in place: producer output channel `c`
/// divided by `s_c`, consumer input channel `c` multiplied by it.
pub fn apply(model: &mut ModelProto, pair: &Pair, scales: &[f32]) -> Result<()> {
    if scales.len() != pair.channels {
        return Err(Error::Invalid(format!(
            "equalisation of {}: {} scales for {} channels",
            pair.consumer,
            scales.len(),
            pair.channels
        )));
    }
    let node = |name: &str| -> Result<NodeProto> {
        model
            .graph
            .as_ref()
            .and_then(|g| g.node.iter().find(|n| n.name == name).cloned())
            .ok_or_else(|| Error::Invalid(format!("equalisation: node {name} not found")))
    };
    let (p, c) = (node(&pair.producer)?, node(&pair.consumer)?);

    let w1 = initializer(model, &p.input[1])?;
    let mut v = f32_values(w1)?;
    let row = v.len() / pair.channels;
    for (r, s) in v.chunks_exact_mut(row).zip(scales) {
        r.iter_mut().for_each(|x| *x /= s);
    }
    set_f32(w1, &v);
    if let Some(b) = p.input.get(2).filter(|b| !b.is_empty()) {
        let b1 = initializer(model, b)?;
        let mut v = f32_values(b1)?;
        if v.len() != pair.channels {
            return Err(Error::Invalid(format!(
                "equalisation: bias {b} has {} values for {} channels",
                v.len(),
                pair.channels
            )));
        }
        v.iter_mut().zip(scales).for_each(|(x, s)| *x /= s);
        set_f32(b1, &v);
    }

    let w2 = initializer(model, &c.input[1])?;
    let mut v = f32_values(w2)?;
    let taps = (w2.dims[2] * w2.dims[3]) as usize;
    for (i, column) in v.chunks_exact_mut(taps).enumerate() {
        let s = scales[i % pair.channels];
        column.iter_mut().for_each(|x| *x *= s);
    }
    set_f32(w2, &v);
    Ok(())
}

/// The manifest's record of one equalised pair.
pub fn record(pair: &Pair, absmax: &[f32], scales: &[f32]) -> Equalized {
    let live: Vec<f32> = absmax.iter().copied().filter(|a| *a > f32::MIN_POSITIVE).collect();
    let spread =
        match (live.iter().cloned().reduce(f32::max), live.iter().cloned().reduce(f32::min)) {
            (Some(hi), Some(lo)) => hi / lo,
            _ => 1.0,
        };
    Equalized {
        producer: pair.producer.clone(),
        consumer: pair.consumer.clone(),
        through: pair.through.clone(),
        tensor: pair.tensor.clone(),
        channels: pair.channels,
        range_spread: spread,
        min_scale: scales.iter().cloned().fold(f32::INFINITY, f32::min),
        max_scale: scales.iter().cloned().fold(0.0, f32::max),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_bring_live_channels_to_one_range_and_leave_dead_ones() {
        let s = scales(&[1.0, 4.0, 0.0, 2.0]);
        assert_eq!(s[2], 1.0);
        let r: Vec<f32> =
            [1.0f32, 4.0, 2.0].iter().zip([s[0], s[1], s[3]]).map(|(a, s)| a / s).collect();
        assert!(r.iter().all(|x| (x - r[0]).abs() < 1e-6), "{r:?}");
        assert!((s[0] * s[1] * s[3] - 1.0).abs() < 1e-5, "geometric mean 1: {s:?}");
        let wide = scales(&[1.0, 1e6]);
        assert_eq!(wide, vec![1.0 / MAX_SCALE, MAX_SCALE]);
        assert_eq!(scales(&[0.0, 0.0]), vec![1.0, 1.0]);
    }
}
