//! The scalar reference matrix product, straight from the definition.

use crate::linear::QLinear;

impl QLinear {
    /// Scalar reference straight from the definition.
    pub fn run_reference(&self, x: &[f32], m: usize, out: &mut [f32]) {
        let normalized;
        let x = match &self.input_norm {
            Some(norm) => {
                let mut y = vec![0f32; x.len()];
                norm.normalize_rows(x, &mut y);
                normalized = y;
                &normalized[..]
            }
            None => x,
        };
        let z = self.act.zero_point;
        for r in 0..m {
            let codes: Vec<i32> = x[r * self.k..(r + 1) * self.k]
                .iter()
                .map(|&v| self.act.quantize(v) as i32 - z)
                .collect();
            for c in 0..self.n {
                let acc: i32 = codes
                    .iter()
                    .enumerate()
                    .map(|(kk, &q)| q * self.weights[kk * self.n + c] as i32)
                    .sum();
                let y = (acc as f32).mul_add(self.scales[c], self.bias[c]);
                out[r * self.n + c] = if self.gelu { crate::gelu::gelu(y) } else { y };
            }
        }
    }
}
