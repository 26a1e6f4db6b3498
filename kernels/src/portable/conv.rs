//! The scalar reference convolution: the same integer arithmetic straight from the
//! definition; the oracle of the tests and the kernel on CPUs without a vector family.

use crate::conv::QConv2d;

impl QConv2d {
    /// Scalar reference: the same integer arithmetic, straight from the definition.
    pub fn run_reference(&self, input: &[f32], output: &mut [f32]) {
        let resized;
        let input = match &self.input_resize {
            Some(r) => {
                resized = r.reference(input);
                &resized[..]
            }
            None => input,
        };
        let g = &self.geo;
        let (ho, wo) = self.out_hw;
        let [kh, kw] = g.kernel;
        let z = self.act.zero_point;
        let codes: Vec<i32> = input.iter().map(|&x| self.act.code(x) - z).collect();
        // Per output channel, a plane of i32 sums: each (input channel, tap) adds its weight
        // times a run of input codes to each output row, the output columns whose tap lands
        // inside the input (integer sums: the order does not change them). Unit-stride runs
        // are plain loops the compiler vectorises.
        let span =
            |k: usize, out: usize, stride: usize, dilation: usize, pad: usize, len: usize| {
                // Outputs o with 0 <= o * stride + k * dilation - pad < len.
                let offset = (k * dilation) as isize - pad as isize;
                let first = if offset >= 0 { 0 } else { (-offset as usize).div_ceil(stride) };
                let last = if (len as isize) <= offset {
                    0
                } else {
                    ((len as isize - offset - 1) as usize / stride + 1).min(out)
                };
                (first, last.max(first), offset)
            };
        let mut acc = vec![0i32; ho * wo];
        for o in 0..g.out_channels {
            acc.fill(0);
            for c in 0..g.in_channels {
                let plane = &codes[c * g.height * g.width..(c + 1) * g.height * g.width];
                for ky in 0..kh {
                    let (y0, y1, dy) =
                        span(ky, ho, g.stride[0], g.dilation[0], g.pads[0], g.height);
                    for kx in 0..kw {
                        let (x0, x1, dx) =
                            span(kx, wo, g.stride[1], g.dilation[1], g.pads[1], g.width);
                        let w = self.weights[((o * g.in_channels + c) * kh + ky) * kw + kx] as i32;
                        if w == 0 || x0 == x1 {
                            continue;
                        }
                        for y in y0..y1 {
                            let iy = (y * g.stride[0]) as isize + dy;
                            let row = &plane[iy as usize * g.width..(iy as usize + 1) * g.width];
                            let out = &mut acc[y * wo + x0..y * wo + x1];
                            let ix0 = (x0 * g.stride[1]) as isize + dx;
                            if g.stride[1] == 1 {
                                let run = &row[ix0 as usize..ix0 as usize + out.len()];
                                for (a, &v) in out.iter_mut().zip(run) {
                                    *a += w * v;
                                }
                            } else {
                                for (j, a) in out.iter_mut().enumerate() {
                                    *a += w * row[ix0 as usize + j * g.stride[1]];
                                }
                            }
                        }
                    }
                }
            }
            let dst = &mut output[o * ho * wo..(o + 1) * ho * wo];
            for (d, &a) in dst.iter_mut().zip(&acc) {
                let v = (a as f32).mul_add(self.scales[o], self.bias[o]);
                *d = if self.relu { v.max(0.0) } else { v };
            }
        }
    }
}
