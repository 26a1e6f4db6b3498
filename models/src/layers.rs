//! Layer emitters shared by the blocks: each reads its weights by checkpoint key (`prefix.weight`)
//! and writes plain ONNX nodes named after the same dotted path, so a node, its weight and the
//! code that emits it can be found from one another.

use crate::graph::{Attr, Graph, Value};
use crate::weights::{Init, Weights};

pub struct Builder {
    pub g: Graph,
    pub w: Weights,
}

/// Output length of a convolution along one axis.
fn conv_out(i: usize, k: usize, s: usize, pad_begin: usize, pad_end: usize) -> usize {
    (i + pad_begin + pad_end - k) / s + 1
}

/// TensorFlow-style "same" padding (timm's `pad_same`): total padding split with the extra pixel
/// at the end. Returns (begin, end).
pub fn same_pad(i: usize, k: usize, s: usize) -> (usize, usize) {
    let out = i.div_ceil(s);
    let total = ((out - 1) * s + k).saturating_sub(i);
    (total / 2, total - total / 2)
}

/// Padding of a convolution: symmetric like PyTorch's `padding=p`, or asymmetric per axis.
#[derive(Debug, Clone, Copy)]
pub struct Pads {
    pub top: usize,
    pub left: usize,
    pub bottom: usize,
    pub right: usize,
}

impl Pads {
    pub fn sym(p: usize) -> Self {
        Pads { top: p, left: p, bottom: p, right: p }
    }
    /// "same" padding for a k x k kernel with stride s on an h x w input.
    pub fn same(h: usize, w: usize, k: usize, s: usize) -> Self {
        let (top, bottom) = same_pad(h, k, s);
        let (left, right) = same_pad(w, k, s);
        Pads { top, left, bottom, right }
    }
}

/// A convolution's weight and optional bias, after any folding.
pub struct ConvWeights {
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
}

impl Builder {
    pub fn join(prefix: &str, leaf: &str) -> String {
        if prefix.is_empty() {
            leaf.to_string()
        } else {
            format!("{prefix}.{leaf}")
        }
    }

    /// Reads a PyTorch Conv2d's weight [out, in, k, k] and, if `bias`, its bias.
    pub fn conv_weights(
        &mut self,
        prefix: &str,
        cin: usize,
        cout: usize,
        k: usize,
        bias: bool,
    ) -> ConvWeights {
        let fan_in = cin * k * k;
        let weight =
            self.w.take(&Self::join(prefix, "weight"), &[cout, cin, k, k], Init::fan_in(fan_in));
        let bias =
            bias.then(|| self.w.take(&Self::join(prefix, "bias"), &[cout], Init::fan_in(fan_in)));
        ConvWeights { weight, bias }
    }

    /// Emits a Conv node from already-read weights. `name` is the node's dotted path.
    #[allow(clippy::too_many_arguments)] // nn.Conv2d's own arguments, in its order
    pub fn conv_node(
        &mut self,
        name: &str,
        x: &Value,
        cw: ConvWeights,
        cout: usize,
        k: usize,
        stride: usize,
        pads: Pads,
    ) -> Value {
        let [n, cin, h, w] = x.shape[..] else { panic!("conv input {} is not 4-D", x.name) };
        let oh = conv_out(h, k, stride, pads.top, pads.bottom);
        let ow = conv_out(w, k, stride, pads.left, pads.right);
        let wv = self.g.weight(&Self::join(name, "weight"), &[cout, cin, k, k], cw.weight);
        let bv = cw.bias.map(|b| self.g.weight(&Self::join(name, "bias"), &[cout], b));
        let mut inputs = vec![x.name.as_str(), wv.name.as_str()];
        if let Some(b) = &bv {
            inputs.push(b.name.as_str());
        }
        self.g.add_macs(n * cout * oh * ow * cin * k * k);
        let inputs: Vec<String> = inputs.into_iter().map(String::from).collect();
        let refs: Vec<&str> = inputs.iter().map(|s| s.as_str()).collect();
        self.g.node(
            "Conv",
            name,
            &refs,
            vec![
                ("kernel_shape", Attr::Ints(vec![k as i64, k as i64])),
                ("strides", Attr::Ints(vec![stride as i64, stride as i64])),
                (
                    "pads",
                    Attr::Ints(vec![
                        pads.top as i64,
                        pads.left as i64,
                        pads.bottom as i64,
                        pads.right as i64,
                    ]),
                ),
            ],
            vec![n, cout, oh, ow],
        )
    }

    /// `nn.Conv2d(cin, cout, k, stride, padding)` read from `prefix`.
    #[allow(clippy::too_many_arguments)] // nn.Conv2d's own arguments, in its order
    pub fn conv(
        &mut self,
        prefix: &str,
        x: &Value,
        cout: usize,
        k: usize,
        stride: usize,
        pads: Pads,
        bias: bool,
    ) -> Value {
        let cw = self.conv_weights(prefix, x.shape[1], cout, k, bias);
        self.conv_node(prefix, x, cw, cout, k, stride, pads)
    }

    /// timm's StdConv2dSame (eps 1e-8): the weight is standardised per output channel, a constant
    /// transform that we fold here instead of exporting the training-mode BatchNorm it uses.
    pub fn std_conv_same(
        &mut self,
        prefix: &str,
        x: &Value,
        cout: usize,
        k: usize,
        stride: usize,
    ) -> Value {
        let cin = x.shape[1];
        let mut cw = self.conv_weights(prefix, cin, cout, k, false);
        let per = cin * k * k;
        for oc in cw.weight.chunks_mut(per) {
            let mean = oc.iter().map(|&v| v as f64).sum::<f64>() / per as f64;
            let var = oc.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / per as f64;
            let inv = 1.0 / (var + 1e-8).sqrt();
            for v in oc.iter_mut() {
                *v = ((*v as f64 - mean) * inv) as f32;
            }
        }
        let pads = Pads::same(x.shape[2], x.shape[3], k, stride);
        self.conv_node(prefix, x, cw, cout, k, stride, pads)
    }

    /// `Conv2d(bias=False)` followed by an inference-mode `BatchNorm2d` (eps 1e-5), folded into
    /// one convolution with bias.
    pub fn conv_bn(
        &mut self,
        conv_prefix: &str,
        bn_prefix: &str,
        x: &Value,
        cout: usize,
        k: usize,
        pads: Pads,
    ) -> Value {
        let mut cw = self.conv_weights(conv_prefix, x.shape[1], cout, k, false);
        let gamma = self.w.take(&Self::join(bn_prefix, "weight"), &[cout], Init::Const(1.0));
        let beta = self.w.take(&Self::join(bn_prefix, "bias"), &[cout], Init::Const(0.0));
        let mean = self.w.take(&Self::join(bn_prefix, "running_mean"), &[cout], Init::Const(0.0));
        let var = self.w.take(&Self::join(bn_prefix, "running_var"), &[cout], Init::Const(1.0));
        let per = cw.weight.len() / cout;
        let mut bias = vec![0.0; cout];
        for oc in 0..cout {
            let s = gamma[oc] / (var[oc] + 1e-5).sqrt();
            for v in &mut cw.weight[oc * per..(oc + 1) * per] {
                *v *= s;
            }
            bias[oc] = beta[oc] - mean[oc] * s;
        }
        cw.bias = Some(bias);
        self.conv_node(conv_prefix, x, cw, cout, k, 1, pads)
    }

    /// `nn.ConvTranspose2d(c, c, k, stride=k)`: weight [in, out, k, k].
    pub fn conv_transpose(&mut self, prefix: &str, x: &Value, cout: usize, k: usize) -> Value {
        let [n, cin, h, w] = x.shape[..] else { panic!("deconv input {} is not 4-D", x.name) };
        // PyTorch computes fan_in of a transposed conv from weight.size(1) * k * k.
        let fan_in = cout * k * k;
        let wt =
            self.w.take(&Self::join(prefix, "weight"), &[cin, cout, k, k], Init::fan_in(fan_in));
        let b = self.w.take(&Self::join(prefix, "bias"), &[cout], Init::fan_in(fan_in));
        let wv = self.g.weight(&Self::join(prefix, "weight"), &[cin, cout, k, k], wt);
        let bv = self.g.weight(&Self::join(prefix, "bias"), &[cout], b);
        self.g.add_macs(n * cin * h * w * cout * k * k);
        self.g.node(
            "ConvTranspose",
            prefix,
            &[&x.name, &wv.name, &bv.name],
            vec![
                ("kernel_shape", Attr::Ints(vec![k as i64, k as i64])),
                ("strides", Attr::Ints(vec![k as i64, k as i64])),
            ],
            vec![n, cout, h * k, w * k],
        )
    }

    /// `nn.Linear(in, out)` on the last axis: MatMul with the transposed weight, then Add bias.
    pub fn linear(&mut self, prefix: &str, x: &Value, out: usize) -> Value {
        let cin = x.last_dim();
        let w = self.w.take(&Self::join(prefix, "weight"), &[out, cin], Init::fan_in(cin));
        let b = self.w.take(&Self::join(prefix, "bias"), &[out], Init::fan_in(cin));
        // Stored [in, out] so the MatMul needs no transpose at run time.
        let mut wt = vec![0.0; cin * out];
        for o in 0..out {
            for i in 0..cin {
                wt[i * out + o] = w[o * cin + i];
            }
        }
        let wv = self.g.weight(&Self::join(prefix, "weight"), &[cin, out], wt);
        let bv = self.g.weight(&Self::join(prefix, "bias"), &[out], b);
        let rows: usize = x.shape[..x.shape.len() - 1].iter().product();
        self.g.add_macs(rows * cin * out);
        let mut shape = x.shape.clone();
        if let Some(last) = shape.last_mut() {
            *last = out;
        }
        let mm = self.g.node(
            "MatMul",
            &Self::join(prefix, "matmul"),
            &[&x.name, &wv.name],
            vec![],
            shape.clone(),
        );
        self.g.node("Add", prefix, &[&mm.name, &bv.name], vec![], shape)
    }

    /// `nn.LayerNorm(C)` over the last axis.
    pub fn layer_norm(&mut self, prefix: &str, x: &Value, eps: f32) -> Value {
        let c = x.last_dim();
        let s = self.w.take(&Self::join(prefix, "weight"), &[c], Init::Const(1.0));
        let b = self.w.take(&Self::join(prefix, "bias"), &[c], Init::Const(0.0));
        let sv = self.g.weight(&Self::join(prefix, "weight"), &[c], s);
        let bv = self.g.weight(&Self::join(prefix, "bias"), &[c], b);
        self.g.node(
            "LayerNormalization",
            prefix,
            &[&x.name, &sv.name, &bv.name],
            vec![("axis", Attr::Int(-1)), ("epsilon", Attr::Float(eps))],
            x.shape.clone(),
        )
    }

    /// timm's GroupNormAct (eps 1e-5): InstanceNormalization over [1, G, C/G*H*W] gives the group
    /// statistics; the per-channel affine follows, then ReLU when `relu`.
    pub fn group_norm(&mut self, prefix: &str, x: &Value, groups: usize, relu: bool) -> Value {
        let [n, c, h, w] = x.shape[..] else { panic!("group norm input {} is not 4-D", x.name) };
        let gamma = self.w.take(&Self::join(prefix, "weight"), &[c], Init::Const(1.0));
        let beta = self.w.take(&Self::join(prefix, "bias"), &[c], Init::Const(0.0));
        let shape_g =
            self.g.ints(&Self::join(prefix, "group_shape"), &[n as i64, groups as i64, -1]);
        let xg = self.g.node(
            "Reshape",
            &Self::join(prefix, "to_groups"),
            &[&x.name, &shape_g.name],
            vec![],
            vec![n, groups, c / groups * h * w],
        );
        // InstanceNormalization's own scale/bias stay at identity; the learned affine is per channel.
        let ones = self.g.weight(&Self::join(prefix, "unit_scale"), &[groups], vec![1.0; groups]);
        let zeros = self.g.weight(&Self::join(prefix, "unit_bias"), &[groups], vec![0.0; groups]);
        let normed = self.g.node(
            "InstanceNormalization",
            &Self::join(prefix, "normalize"),
            &[&xg.name, &ones.name, &zeros.name],
            vec![("epsilon", Attr::Float(1e-5))],
            xg.shape.clone(),
        );
        let shape_back =
            self.g.ints(&Self::join(prefix, "shape"), &[n as i64, c as i64, h as i64, w as i64]);
        let y = self.g.node(
            "Reshape",
            &Self::join(prefix, "from_groups"),
            &[&normed.name, &shape_back.name],
            vec![],
            x.shape.clone(),
        );
        let gv = self.g.weight(&Self::join(prefix, "weight"), &[c, 1, 1], gamma);
        let bv = self.g.weight(&Self::join(prefix, "bias"), &[c, 1, 1], beta);
        let y = self.g.node(
            "Mul",
            &Self::join(prefix, "scale"),
            &[&y.name, &gv.name],
            vec![],
            x.shape.clone(),
        );
        let y = self.g.node(
            "Add",
            &Self::join(prefix, "shift"),
            &[&y.name, &bv.name],
            vec![],
            x.shape.clone(),
        );
        if relu {
            self.relu(&Self::join(prefix, "act"), &y)
        } else {
            y
        }
    }

    pub fn relu(&mut self, name: &str, x: &Value) -> Value {
        self.g.node("Relu", name, &[&x.name], vec![], x.shape.clone())
    }

    pub fn add(&mut self, name: &str, a: &Value, b: &Value) -> Value {
        let shape = broadcast(&a.shape, &b.shape);
        self.g.node("Add", name, &[&a.name, &b.name], vec![], shape)
    }

    pub fn mul(&mut self, name: &str, a: &Value, b: &Value) -> Value {
        let shape = broadcast(&a.shape, &b.shape);
        self.g.node("Mul", name, &[&a.name, &b.name], vec![], shape)
    }

    pub fn unary(&mut self, op: &str, name: &str, x: &Value) -> Value {
        self.g.node(op, name, &[&x.name], vec![], x.shape.clone())
    }

    /// Exact (erf) GELU, as `nn.GELU()`: 0.5 x (1 + erf(x / sqrt 2)).
    pub fn gelu(&mut self, name: &str, x: &Value) -> Value {
        let sqrt2 = self.g.scalar(&format!("{name}.sqrt2"), std::f32::consts::SQRT_2);
        let one = self.g.scalar(&format!("{name}.one"), 1.0);
        let half = self.g.scalar(&format!("{name}.half"), 0.5);
        let d = self.g.node(
            "Div",
            &format!("{name}.div"),
            &[&x.name, &sqrt2.name],
            vec![],
            x.shape.clone(),
        );
        let e = self.unary("Erf", &format!("{name}.erf"), &d);
        let e1 = self.add(&format!("{name}.add"), &e, &one);
        let xm = self.mul(&format!("{name}.mul"), x, &e1);
        self.mul(name, &xm, &half)
    }

    pub fn reshape(&mut self, name: &str, x: &Value, shape: &[usize]) -> Value {
        assert_eq!(x.numel(), shape.iter().product::<usize>(), "reshape {} to {shape:?}", x.name);
        let s: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        let sv = self.g.ints(&format!("{name}.shape"), &s);
        self.g.node("Reshape", name, &[&x.name, &sv.name], vec![], shape.to_vec())
    }

    pub fn transpose(&mut self, name: &str, x: &Value, perm: &[usize]) -> Value {
        let shape = perm.iter().map(|&p| x.shape[p]).collect();
        self.g.node(
            "Transpose",
            name,
            &[&x.name],
            vec![("perm", Attr::Ints(perm.iter().map(|&p| p as i64).collect()))],
            shape,
        )
    }

    /// Batched matrix product of two activations (counted as multiply-adds).
    pub fn matmul(&mut self, name: &str, a: &Value, b: &Value) -> Value {
        let r = a.shape.len();
        assert_eq!(
            a.shape[r - 1],
            b.shape[b.shape.len() - 2],
            "matmul {name}: {:?} x {:?}",
            a.shape,
            b.shape
        );
        let mut shape = a.shape.clone();
        shape[r - 1] = b.last_dim();
        let batch: usize = a.shape[..r - 2].iter().product();
        self.g.add_macs(batch * a.shape[r - 2] * a.shape[r - 1] * shape[r - 1]);
        self.g.node("MatMul", name, &[&a.name, &b.name], vec![], shape)
    }

    pub fn softmax(&mut self, name: &str, x: &Value) -> Value {
        self.g.node("Softmax", name, &[&x.name], vec![("axis", Attr::Int(-1))], x.shape.clone())
    }

    /// Bilinear resize of an NCHW map to (oh, ow); `align_corners` as in PyTorch's interpolate.
    pub fn resize_bilinear(
        &mut self,
        name: &str,
        x: &Value,
        oh: usize,
        ow: usize,
        align_corners: bool,
    ) -> Value {
        let sizes = self.g.ints(
            &format!("{name}.sizes"),
            &[x.shape[0] as i64, x.shape[1] as i64, oh as i64, ow as i64],
        );
        let mode = if align_corners { "align_corners" } else { "half_pixel" };
        self.g.node(
            "Resize",
            name,
            &[&x.name, "", "", &sizes.name],
            vec![
                ("mode", Attr::Str("linear")),
                ("coordinate_transformation_mode", Attr::Str(mode)),
            ],
            vec![x.shape[0], x.shape[1], oh, ow],
        )
    }

    /// A learned scalar such as PAM's alpha (stored as shape [1]).
    pub fn scalar_param(&mut self, key: &str, init: f32) -> Value {
        let v = self.w.take(key, &[1], Init::Const(init));
        self.g.weight(key, &[1], v)
    }
}

/// NumPy broadcasting of two static shapes.
pub fn broadcast(a: &[usize], b: &[usize]) -> Vec<usize> {
    let r = a.len().max(b.len());
    (0..r)
        .map(|i| {
            let da = if i + a.len() >= r { a[i + a.len() - r] } else { 1 };
            let db = if i + b.len() >= r { b[i + b.len() - r] } else { 1 };
            assert!(da == db || da == 1 || db == 1, "cannot broadcast {a:?} with {b:?}");
            da.max(db)
        })
        .collect()
}
