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
        let codes: Vec<i32> = input.iter().map(|&x| self.act.quantize(x) as i32 - z).collect();
        for o in 0..g.out_channels {
            for y in 0..ho {
                for x in 0..wo {
                    let mut acc = 0i32;
                    for c in 0..g.in_channels {
                        for ky in 0..kh {
                            let iy = (y * g.stride[0] + ky * g.dilation[0]) as isize
                                - g.pads[0] as isize;
                            if iy < 0 || iy >= g.height as isize {
                                continue;
                            }
                            for kx in 0..kw {
                                let ix = (x * g.stride[1] + kx * g.dilation[1]) as isize
                                    - g.pads[1] as isize;
                                if ix < 0 || ix >= g.width as isize {
                                    continue;
                                }
                                let w = self.weights[((o * g.in_channels + c) * kh + ky) * kw + kx]
                                    as i32;
                                acc +=
                                    w * codes[(c * g.height + iy as usize) * g.width + ix as usize];
                            }
                        }
                    }
                    let v = (acc as f32).mul_add(self.scales[o], self.bias[o]);
                    output[(o * ho + y) * wo + x] = if self.relu { v.max(0.0) } else { v };
                }
            }
        }
    }
}
