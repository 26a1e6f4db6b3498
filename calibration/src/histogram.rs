//! Per-tensor activation statistics: min/max over all frames (first pass) and a histogram of
//! |x| over [0, abs_max] (second pass), as TensorRT's and ONNX Runtime's calibrators do.

/// Bins of the |x| histogram (TensorRT uses 2048 for its entropy calibrator).
pub const BINS: usize = 2048;

#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct TensorStats {
    pub min: f32,
    pub max: f32,
    pub count: u64,
}

impl TensorStats {
    pub fn new() -> Self {
        TensorStats { min: f32::INFINITY, max: f32::NEG_INFINITY, count: 0 }
    }

    /// Folds `values` in; returns the first non-finite value found, if any.
    pub fn update(&mut self, values: &[f32]) -> Option<f32> {
        for &v in values {
            if !v.is_finite() {
                return Some(v);
            }
            self.min = self.min.min(v);
            self.max = self.max.max(v);
        }
        self.count += values.len() as u64;
        None
    }

    pub fn abs_max(&self) -> f32 {
        self.min.abs().max(self.max.abs())
    }
}

/// Histogram of |x| with `BINS` equal bins over [0, range].
#[derive(Debug, Clone)]
pub struct AbsHistogram {
    pub range: f32,
    pub counts: Vec<u64>,
    /// Values exactly 0.0 (counted in bin 0 too): a ReLU's output is half zeros, and zero is a
    /// code of every quantizer, so the entropy search leaves them out.
    pub zeros: u64,
}

impl AbsHistogram {
    pub fn new(range: f32) -> Self {
        AbsHistogram { range: range.max(f32::MIN_POSITIVE), counts: vec![0; BINS], zeros: 0 }
    }

    pub fn bin_width(&self) -> f32 {
        self.range / BINS as f32
    }

    pub fn update(&mut self, values: &[f32]) {
        let scale = BINS as f32 / self.range;
        for &v in values {
            let b = ((v.abs() * scale) as usize).min(BINS - 1);
            self.counts[b] += 1;
            self.zeros += (v == 0.0) as u64;
        }
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_and_histogram_count_every_value() {
        let mut s = TensorStats::new();
        assert_eq!(s.update(&[-3.0, 1.0, 2.5]), None);
        assert_eq!((s.min, s.max, s.abs_max(), s.count), (-3.0, 2.5, 3.0, 3));
        assert!(s.update(&[1.0, f32::NAN]).unwrap().is_nan());
        let mut h = AbsHistogram::new(3.0);
        h.update(&[-3.0, 0.0, 1.5, 2.999]);
        assert_eq!(h.total(), 4);
        assert_eq!((h.counts[0], h.zeros), (1, 1));
        assert_eq!(h.counts[BINS - 1], 2, "the range end falls in the last bin");
        assert_eq!(h.counts[BINS / 2], 1);
    }
}
