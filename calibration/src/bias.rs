//! Bias correction: the mean error a quantized convolution adds to each output channel, measured
//! on the calibration frames and taken out of its bias (Nagel et al., "Data-Free Quantization",
//! 2019, section 4.2, with the activation means measured instead of inferred from batch norms).
//!
//! With `W_q` the dequantized int8 weight and `Q(x)` the quantize-dequantize of the input, the
//! layer computes `W_q Q(x) = W x + (W_q - W) x + W_q (Q(x) - x)`. Per output channel `o`, the
//! expected error is `sum_c (sum_k (W_q - W)[o, c, k]) E[x_c] + (sum_k W_q[o, c, k]) E[Q(x_c) - x_c]`
//! over the input channels `c` and kernel taps `k` (padding ignored). The second term is the
//! clipping bias of a range that cuts the tail (mse, percentile), which rounding alone does not
//! have. Only grouped-free convolutions are corrected: matrix products have no bias input of
//! their own in these graphs.

use std::collections::BTreeMap;

use tract_onnx::pb::{ModelProto, NodeProto};

use crate::plan::Target;
use crate::qdq::{f32_values, quantize_weight, RoundedWeights};
use crate::range::ActivationQuantizer;
use crate::{Error, Result};

/// Per input channel: sum of x and of Q(x) - x, and the values per channel seen.
#[derive(Debug, Clone)]
pub struct ChannelMeans {
    channels: usize,
    sum: Vec<f64>,
    error: Vec<f64>,
    count: u64,
}

impl ChannelMeans {
    pub fn new(channels: usize) -> Self {
        ChannelMeans { channels, sum: vec![0.0; channels], error: vec![0.0; channels], count: 0 }
    }

    /// Folds one NCHW tensor (batch 1) in; a length that is not a multiple of the channel count
    /// is an error (the tap is not the layout the weight says).
    pub fn update(&mut self, name: &str, values: &[f32], q: &ActivationQuantizer) -> Result<()> {
        let c = self.channels;
        if c == 0 || !values.len().is_multiple_of(c) {
            return Err(Error::Invalid(format!(
                "bias correction: {name} has {} values, not a multiple of its {c} channels",
                values.len()
            )));
        }
        let inner = values.len() / c;
        for (ch, plane) in values.chunks_exact(inner).enumerate() {
            let (mut s, mut e) = (0.0f64, 0.0f64);
            for &x in plane {
                s += x as f64;
                e += (fake_quantize(x, q) - x) as f64;
            }
            self.sum[ch] += s;
            self.error[ch] += e;
        }
        self.count += inner as u64;
        Ok(())
    }
}

/// ONNX QuantizeLinear then DequantizeLinear of one value.
pub fn fake_quantize(x: f32, q: &ActivationQuantizer) -> f32 {
    let (lo, hi) = q.code_range();
    let code = ((x / q.scale).round_ties_even() + q.zero_point as f32).clamp(lo, hi);
    (code - q.zero_point as f32) * q.scale
}

fn conv_groups(n: &NodeProto) -> i64 {
    n.attribute.iter().find(|a| a.name == "group").map(|a| a.i).unwrap_or(1)
}

/// The Conv targets bias correction applies to, with their input channel count.
pub fn conv_targets<'a>(model: &ModelProto, targets: &'a [Target]) -> Vec<(&'a Target, usize)> {
    let Some(g) = model.graph.as_ref() else { return vec![] };
    targets
        .iter()
        .filter(|t| t.op == "Conv")
        .filter_map(|t| {
            let n = g.node.iter().find(|n| n.name == t.node)?;
            let w = g.initializer.iter().find(|i| i.name == t.weight)?;
            (conv_groups(n) == 1 && w.dims.len() == 4).then_some((t, w.dims[1] as usize))
        })
        .collect()
}

/// Per target node, the amount to subtract from each output channel's bias.
pub fn corrections(
    model: &ModelProto,
    targets: &[(&Target, usize)],
    means: &BTreeMap<String, ChannelMeans>,
    rounded: &RoundedWeights,
) -> Result<BTreeMap<String, Vec<f32>>> {
    let g = model.graph.as_ref().ok_or_else(|| Error::Invalid("model has no graph".into()))?;
    let mut out = BTreeMap::new();
    for (t, _) in targets {
        let Some(m) = means.get(&t.activation) else { continue };
        let Some(w) = g.initializer.iter().find(|i| i.name == t.weight) else { continue };
        let values = f32_values(w)?;
        let (codes, scales) = match rounded.get(&(t.weight.clone(), 8)) {
            Some((q, s)) => (q.clone(), s.clone()),
            None => quantize_weight(&values, &w.dims, 0),
        };
        let (o, c) = (w.dims[0] as usize, w.dims[1] as usize);
        if c != m.channels || m.count == 0 {
            continue;
        }
        let taps = values.len() / (o * c);
        let n = m.count as f64;
        let corr: Vec<f32> = (0..o)
            .map(|oc| {
                let mut e = 0.0f64;
                for ic in 0..c {
                    let base = (oc * c + ic) * taps;
                    let (mut dw, mut wq) = (0.0f64, 0.0f64);
                    for k in base..base + taps {
                        let q = codes[k] as f64 * scales[oc] as f64;
                        dw += q - values[k] as f64;
                        wq += q;
                    }
                    e += dw * m.sum[ic] / n + wq * m.error[ic] / n;
                }
                e as f32
            })
            .collect();
        out.insert(t.node.clone(), corr);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::pb::{tensor_proto::DataType, GraphProto, TensorProto};

    fn conv_model(w: &[f32], dims: Vec<i64>) -> ModelProto {
        let weight = TensorProto {
            name: "w".into(),
            dims,
            data_type: DataType::Float as i32,
            raw_data: w.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ..Default::default()
        };
        let conv = NodeProto {
            name: "conv".into(),
            op_type: "Conv".into(),
            input: vec!["x".into(), "w".into()],
            output: vec!["y".into()],
            ..Default::default()
        };
        ModelProto {
            graph: Some(GraphProto {
                node: vec![conv],
                initializer: vec![weight],
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn a_pointwise_convs_correction_is_its_mean_output_error() {
        // 1x1 conv, 2 -> 2 channels: the correction formula is exact there (no padding).
        let w = [0.3f32, -0.71, 1.0, 0.004];
        let model = conv_model(&w, vec![2, 2, 1, 1]);
        let target = Target {
            node: "conv".into(),
            op: "Conv".into(),
            activation: "x".into(),
            weight: "w".into(),
            weight_axis: 0,
            weight_bits: 8,
        };
        let targets = [target];
        let convs = conv_targets(&model, &targets);
        assert_eq!(convs.len(), 1);
        assert_eq!(convs[0].1, 2);
        // Channel 0 clipped at 1.0 (values up to 1.6), channel 1 inside the range.
        let q = ActivationQuantizer::unsigned(0.0, 1.0);
        let pixels = 50;
        let x: Vec<f32> =
            (0..2 * pixels)
                .map(|i| {
                    if i < pixels {
                        1.6 * i as f32 / pixels as f32
                    } else {
                        0.37 + 0.001 * i as f32
                    }
                })
                .collect();
        let mut m = ChannelMeans::new(2);
        m.update("x", &x, &q).unwrap();
        let means = BTreeMap::from([("x".to_string(), m)]);
        let corr =
            corrections(&model, &convs, &means, &RoundedWeights::new()).unwrap()["conv"].clone();

        let (codes, scales) = quantize_weight(&w, &[2, 2, 1, 1], 0);
        for (o, &got) in corr.iter().enumerate() {
            let mut err = 0.0f64;
            for p in 0..pixels {
                for c in 0..2 {
                    let xv = x[c * pixels + p];
                    let wq = codes[o * 2 + c] as f32 * scales[o];
                    err += (wq * fake_quantize(xv, &q) - w[o * 2 + c] * xv) as f64;
                }
            }
            let want = err / pixels as f64;
            assert!((got as f64 - want).abs() < 1e-5, "channel {o}: {got} vs {want}");
        }
        // Channel 0 is clipped (Q(x) - x < 0 on its tail), so output 0, which weighs it by +0.3,
        // comes out low: its correction is negative (the bias goes up).
        assert!(corr[0] < 0.0, "{corr:?}");
        // A tap of the wrong size is an error naming the tensor.
        let mut m = ChannelMeans::new(3);
        assert!(m.update("x", &x, &q).unwrap_err().to_string().contains("x has 100 values"));
    }

    #[test]
    fn fake_quantize_is_onnx_qdq() {
        let q = ActivationQuantizer::unsigned(-0.5, 2.0);
        assert_eq!(fake_quantize(0.0, &q), 0.0);
        assert_eq!(fake_quantize(100.0, &q), (255 - q.zero_point) as f32 * q.scale);
        assert_eq!(fake_quantize(-100.0, &q), -(q.zero_point as f32) * q.scale);
        let s = ActivationQuantizer::symmetric(1.27);
        assert!((fake_quantize(0.5049, &s) - 0.5).abs() < 1e-6);
        assert!((fake_quantize(-9.0, &s) + 1.28).abs() < 1e-6, "int8 reaches -128");
    }
}
