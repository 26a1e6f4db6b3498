//! The integer ops: `EdgeDepthInt8Conv` and `EdgeDepthInt8MatMul` (a QDQ Conv or MatMul with
//! a constant int8 weight, on the int8 kernels, with the fusions later rules add: an output
//! Relu, an input Relu, an input resize, GELU, a residual, an input layer norm) and
//! `EdgeDepthQuantDequant` (a Q -> DQ pair left around float ops, computed exactly).

use std::sync::Arc;

use edge_depth_kernels::norm::LayerNorm;
use edge_depth_kernels::quantize::FakeQuant;
use edge_depth_kernels::{ActivationQuant, Conv2dGeometry, Isa, QConv2d, QConv2dW16, QLinear};
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::{AttributeProto, NodeProto};

use super::common::{eval_on_kernel, fixed_shape, OneInputKernel, OneInputOp};
use super::resize::ResizeAttrs;
use super::{bad_node, family, INT8_CONV, INT8_MATMUL, QUANT_DEQUANT};
use crate::graph::proto::{
    attr, attr_f, attr_i, attr_ints, f32_tensor, float_attr, i16_tensor, i8_tensor, int16_values,
    int_attr, ints_attr, tensor_attr, tensor_attr_f32,
};

pub(crate) fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(INT8_CONV, build_conv);
    onnx.op_register.insert(INT8_MATMUL, build_matmul);
    onnx.op_register.insert(QUANT_DEQUANT, build_quant_dequant);
}

/// An activation's quantization as the file states it: one scale and zero point, codes of 8
/// bits (signed or not) or signed 16 bits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ActivationAttrs {
    pub scale: f32,
    pub zero_point: i32,
    pub unsigned: bool,
    pub bits: u8,
}

impl ActivationAttrs {
    fn push(&self, attrs: &mut Vec<AttributeProto>) {
        attrs.push(float_attr("x_scale", self.scale));
        attrs.push(int_attr("x_zero_point", self.zero_point as i64));
        attrs.push(int_attr("x_unsigned", self.unsigned as i64));
        if self.bits != 8 {
            attrs.push(int_attr("x_bits", self.bits as i64));
        }
    }

    fn read(n: &NodeProto) -> Result<Self, String> {
        let scale = attr_f(n, "x_scale").ok_or("no x_scale")?;
        let zero_point = attr_i(n, "x_zero_point").ok_or("no x_zero_point")?;
        let unsigned = attr_i(n, "x_unsigned").ok_or("no x_unsigned")? != 0;
        let bits = attr_i(n, "x_bits").unwrap_or(8);
        let range = match (bits, unsigned) {
            (8, true) => 0..=255,
            (8, false) => -128..=127,
            (16, false) => -32768..=32767,
            _ => return Err(format!("{bits}-bit activations (unsigned: {unsigned}) unsupported")),
        };
        if !range.contains(&zero_point) {
            return Err(format!("zero point {zero_point} out of range"));
        }
        Ok(ActivationAttrs { scale, zero_point: zero_point as i32, unsigned, bits: bits as u8 })
    }

    /// The kernels' quantizer (checked: a positive finite scale).
    pub fn quant(&self) -> Result<ActivationQuant, String> {
        let q = if self.bits == 16 {
            ActivationQuant::int16(self.scale, self.zero_point as i16)
        } else if self.unsigned {
            ActivationQuant::uint8(self.scale, self.zero_point as u8)
        } else {
            ActivationQuant::int8(self.scale, self.zero_point as i8)
        };
        q.check().map_err(|e| e.to_string())?;
        Ok(q)
    }
}

/// A weight's codes: int8, or int16 (convolutions only: two int8 planes, see `QConv2dW16`).
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum WeightCodes {
    Int8(Vec<i8>),
    Int16(Vec<i16>),
}

impl WeightCodes {
    pub fn len(&self) -> usize {
        match self {
            WeightCodes::Int8(v) => v.len(),
            WeightCodes::Int16(v) => v.len(),
        }
    }

    pub fn is_wide(&self) -> bool {
        matches!(self, WeightCodes::Int16(_))
    }

    /// Int8 codes all within +-32 (`calibrate --weight-bits 6`): AVX2's byte step.
    pub fn is_six_bit(&self) -> bool {
        matches!(self, WeightCodes::Int8(c) if edge_depth_kernels::conv::fits_byte_step(c))
    }
}

/// A product's symmetric weight, its scales (one, or one per output channel) and bias.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct WeightAttrs {
    pub dims: Vec<usize>,
    pub codes: WeightCodes,
    pub scales: Vec<f32>,
    pub bias: Option<Vec<f32>>,
}

impl WeightAttrs {
    fn push(&self, attrs: &mut Vec<AttributeProto>) {
        let dims = self.dims.iter().map(|&d| d as i64).collect();
        attrs.push(tensor_attr(
            "weight",
            match &self.codes {
                WeightCodes::Int8(v) => i8_tensor(dims, v),
                WeightCodes::Int16(v) => i16_tensor(dims, v),
            },
        ));
        attrs.push(tensor_attr(
            "weight_scale",
            f32_tensor(vec![self.scales.len() as i64], &self.scales),
        ));
        if let Some(b) = &self.bias {
            attrs.push(tensor_attr("bias", f32_tensor(vec![b.len() as i64], b)));
        }
    }

    fn read(n: &NodeProto) -> Result<Self, String> {
        let t = attr(n, "weight").and_then(|a| a.t.as_ref()).ok_or("no weight tensor")?;
        let dims: Vec<usize> = t
            .dims
            .iter()
            .map(|&d| usize::try_from(d).map_err(|_| format!("weight dim {d}")))
            .collect::<Result<_, _>>()?;
        let codes = match int16_values(t) {
            Some(v) => WeightCodes::Int16(v.into_iter().map(|c| c as i16).collect()),
            None => WeightCodes::Int8(t.raw_data.iter().map(|&b| b as i8).collect()),
        };
        if dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d)) != Some(codes.len()) {
            return Err("weight size does not match its dims".into());
        }
        let scales = tensor_attr_f32(n, "weight_scale").ok_or("no weight_scale tensor")?;
        let bias = match attr(n, "bias") {
            Some(_) => Some(tensor_attr_f32(n, "bias").ok_or("bias is not an f32 tensor")?),
            None => None,
        };
        Ok(WeightAttrs { dims, codes, scales, bias })
    }
}

/// `Conv(DQ(Q(x)), DQ(W)) (+ bias)`, input x (f32 NCHW), output f32.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Int8ConvAttrs {
    pub act: ActivationAttrs,
    pub weight: WeightAttrs,
    pub strides: [usize; 2],
    pub dilations: [usize; 2],
    pub pads: [usize; 4],
    /// max(0, y) in the epilogue (a Relu that followed).
    pub relu: bool,
    /// A Relu before the convolution, in its quantization.
    pub input_relu: bool,
    /// A bilinear resize of the input, made row by row while the input is blocked.
    pub input_resize: Option<ResizeAttrs>,
}

const RESIZE_PREFIX: &str = "resize_";

impl Int8ConvAttrs {
    pub fn to_node(&self, name: &str, input: String, output: String) -> NodeProto {
        let mut attrs = Vec::new();
        self.weight.push(&mut attrs);
        self.act.push(&mut attrs);
        let v = |x: &[usize]| x.iter().map(|&d| d as i64).collect();
        attrs.extend([
            ints_attr("strides", v(&self.strides)),
            ints_attr("dilations", v(&self.dilations)),
            ints_attr("pads", v(&self.pads)),
        ]);
        for (flag, on) in [("relu", self.relu), ("input_relu", self.input_relu)] {
            if on {
                attrs.push(int_attr(flag, 1));
            }
        }
        if let Some(r) = &self.input_resize {
            attrs.extend(r.to_attributes(RESIZE_PREFIX));
        }
        super::node(INT8_CONV, name, vec![input], output, attrs)
    }

    pub fn from_node(n: &NodeProto) -> Result<Self, String> {
        let weight = WeightAttrs::read(n)?;
        if weight.dims.len() != 4 {
            return Err(format!("weight {:?} is not 4-d", weight.dims));
        }
        let ints = |name: &str, len: usize| -> Result<Vec<usize>, String> {
            let v = attr_ints(n, name).ok_or(format!("no {name}"))?;
            if v.len() != len || v.iter().any(|&x| x < 0) {
                return Err(format!("{name} {v:?}: {len} non-negative values expected"));
            }
            Ok(v.into_iter().map(|x| x as usize).collect())
        };
        let (s, d, p) = (ints("strides", 2)?, ints("dilations", 2)?, ints("pads", 4)?);
        Ok(Int8ConvAttrs {
            act: ActivationAttrs::read(n)?,
            weight,
            strides: [s[0], s[1]],
            dilations: [d[0], d[1]],
            pads: [p[0], p[1], p[2], p[3]],
            relu: attr_i(n, "relu").is_some_and(|v| v != 0),
            input_relu: attr_i(n, "input_relu").is_some_and(|v| v != 0),
            input_resize: ResizeAttrs::from_attributes(n, RESIZE_PREFIX)?,
        })
    }

    /// `n` (an int8 conv node) reading `input` through a Relu folded into its quantization.
    pub fn fuse_input_relu(n: &NodeProto, input: String) -> NodeProto {
        let mut node = n.clone();
        node.input[0] = input;
        node.attribute.push(int_attr("input_relu", 1));
        node
    }

    pub fn has_input_relu(n: &NodeProto) -> bool {
        attr(n, "input_relu").is_some()
    }

    /// `n` making its input as the bilinear resize `resize` of `input`.
    pub fn fuse_input_resize(n: &NodeProto, input: String, resize: &ResizeAttrs) -> NodeProto {
        let mut node = n.clone();
        node.input[0] = input;
        node.attribute.extend(resize.to_attributes(RESIZE_PREFIX));
        node
    }

    /// A 1x1 convolution with unit geometry and no fused output activation: one that commutes
    /// with a bilinear resize.
    pub fn is_plain_pointwise(n: &NodeProto) -> bool {
        let weight_1x1 = attr(n, "weight")
            .and_then(|a| a.t.as_ref())
            .is_some_and(|t| t.dims.len() == 4 && t.dims[2] == 1 && t.dims[3] == 1);
        let all =
            |name: &str, v: i64| attr_ints(n, name).is_some_and(|x| x.iter().all(|&d| d == v));
        weight_1x1
            && attr(n, "relu").is_none()
            && all("strides", 1)
            && all("pads", 0)
            && all("dilations", 1)
            && attr(n, &format!("{RESIZE_PREFIX}mode")).is_none()
    }
}

/// A layer norm done by a product while it quantizes each row.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct InputNorm {
    pub epsilon: f32,
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
}

/// `MatMul(DQ(Q(x)), DQ(W)) (+ bias)` over the last axis of x; with `residual`, a second input
/// of the output's shape is added in the epilogue.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Int8MatMulAttrs {
    pub act: ActivationAttrs,
    pub weight: WeightAttrs,
    /// Exact GELU after the bias.
    pub gelu: bool,
    pub residual: bool,
    pub input_norm: Option<InputNorm>,
}

impl Int8MatMulAttrs {
    pub fn to_node(&self, name: &str, inputs: Vec<String>, output: String) -> NodeProto {
        let mut attrs = Vec::new();
        self.weight.push(&mut attrs);
        self.act.push(&mut attrs);
        for (flag, on) in [("gelu", self.gelu), ("residual", self.residual)] {
            if on {
                attrs.push(int_attr(flag, 1));
            }
        }
        if let Some(ln) = &self.input_norm {
            attrs.extend(input_norm_attributes(ln));
        }
        super::node(INT8_MATMUL, name, inputs, output, attrs)
    }

    pub fn from_node(n: &NodeProto) -> Result<Self, String> {
        let weight = WeightAttrs::read(n)?;
        if weight.dims.len() != 2 {
            return Err(format!("weight {:?} is not a matrix", weight.dims));
        }
        let input_norm = match attr_f(n, "ln_epsilon") {
            Some(epsilon) => Some(InputNorm {
                epsilon,
                gamma: tensor_attr_f32(n, "ln_gamma").ok_or("no ln_gamma tensor")?,
                beta: tensor_attr_f32(n, "ln_beta").ok_or("no ln_beta tensor")?,
            }),
            None => None,
        };
        let flag = |name: &str| attr_i(n, name).is_some_and(|v| v != 0);
        Ok(Int8MatMulAttrs {
            act: ActivationAttrs::read(n)?,
            weight,
            gelu: flag("gelu"),
            residual: flag("residual"),
            input_norm,
        })
    }

    /// `n` (an int8 product node) with GELU in its epilogue, writing `output`.
    pub fn fuse_gelu(n: &NodeProto, output: String) -> NodeProto {
        let mut node = n.clone();
        node.attribute.push(int_attr("gelu", 1));
        node.output = vec![output];
        node
    }

    pub fn has_gelu(n: &NodeProto) -> bool {
        attr(n, "gelu").is_some()
    }

    /// `n` adding `residual` in its epilogue, writing `output`.
    pub fn fuse_residual(n: &NodeProto, residual: String, output: String) -> NodeProto {
        let mut node = n.clone();
        node.input = vec![node.input[0].clone(), residual];
        node.output = vec![output];
        node.attribute.push(int_attr("residual", 1));
        node
    }

    pub fn has_residual(n: &NodeProto) -> bool {
        attr(n, "residual").is_some()
    }

    /// `n` normalising its rows of `input` by `norm` before quantizing them.
    pub fn fuse_input_norm(n: &NodeProto, input: String, norm: &InputNorm) -> NodeProto {
        let mut node = n.clone();
        node.input[0] = input;
        node.attribute.extend(input_norm_attributes(norm));
        node
    }

    pub fn has_input_norm(n: &NodeProto) -> bool {
        attr(n, "ln_epsilon").is_some()
    }
}

fn input_norm_attributes(ln: &InputNorm) -> [AttributeProto; 3] {
    [
        float_attr("ln_epsilon", ln.epsilon),
        tensor_attr("ln_gamma", f32_tensor(vec![ln.gamma.len() as i64], &ln.gamma)),
        tensor_attr("ln_beta", f32_tensor(vec![ln.beta.len() as i64], &ln.beta)),
    ]
}

/// `DequantizeLinear(QuantizeLinear(x))` with one scale and zero point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct QuantDequantAttrs {
    pub act: ActivationAttrs,
}

impl QuantDequantAttrs {
    pub fn to_node(self, name: &str, input: String, output: String) -> NodeProto {
        let mut attrs = Vec::new();
        self.act.push(&mut attrs);
        super::node(QUANT_DEQUANT, name, vec![input], output, attrs)
    }

    pub fn from_node(n: &NodeProto) -> Result<Self, String> {
        Ok(QuantDequantAttrs { act: ActivationAttrs::read(n)? })
    }
}

// ---- tract ops ---------------------------------------------------------------------------

/// What both products carry once built.
#[derive(Debug, Clone)]
struct Common {
    weight: WeightAttrs,
    act: ActivationQuant,
    isa: Isa,
}

fn build_conv(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = Int8ConvAttrs::from_node(node).map_err(|e| bad_node(node, e))?;
    let common = Arc::new(Common {
        act: attrs.act.quant().map_err(|e| bad_node(node, e))?,
        weight: attrs.weight.clone(),
        isa: family(node)?,
    });
    Ok((tract_hir::ops::expandable::expand(ConvSpec { common, attrs: Arc::new(attrs) }), vec![]))
}

fn build_matmul(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = Int8MatMulAttrs::from_node(node).map_err(|e| bad_node(node, e))?;
    let isa = family(node)?;
    let input_norm = match &attrs.input_norm {
        Some(ln) => Some(Arc::new(
            LayerNorm::new(ln.gamma.len(), ln.epsilon, ln.gamma.clone(), ln.beta.clone(), isa)
                .map_err(|e| bad_node(node, e))?,
        )),
        None => None,
    };
    let common = Arc::new(Common {
        act: attrs.act.quant().map_err(|e| bad_node(node, e))?,
        weight: attrs.weight.clone(),
        isa,
    });
    Ok((
        tract_hir::ops::expandable::expand(MatMulSpec {
            common,
            gelu: attrs.gelu,
            residual: attrs.residual,
            input_norm,
        }),
        vec![],
    ))
}

fn build_quant_dequant(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = QuantDequantAttrs::from_node(node).map_err(|e| bad_node(node, e))?;
    let kernel = FakeQuant::new(attrs.act.quant().map_err(|e| bad_node(node, e))?, family(node)?)
        .map_err(|e| bad_node(node, e))?;
    Ok((tract_hir::ops::expandable::expand(QuantDequantSpec { kernel }), vec![]))
}

#[derive(Debug, Clone)]
struct ConvSpec {
    common: Arc<Common>,
    attrs: Arc<Int8ConvAttrs>,
}

impl ConvSpec {
    /// The (height, width) the convolution sees for an input of h x w.
    fn convolved_hw(&self, h: usize, w: usize) -> (usize, usize) {
        match &self.attrs.input_resize {
            Some(r) => r.output(h, w),
            None => (h, w),
        }
    }

    fn geometry(&self, c: usize, h: usize, w: usize) -> Conv2dGeometry {
        let d = &self.common.weight.dims;
        let a = &self.attrs;
        Conv2dGeometry {
            in_channels: c,
            out_channels: d[0],
            height: h,
            width: w,
            kernel: [d[2], d[3]],
            stride: a.strides,
            dilation: a.dilations,
            pads: a.pads,
        }
    }
}

impl Expansion for ConvSpec {
    fn name(&self) -> StaticName {
        INT8_CONV.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        check_input_arity(inputs, 1)?;
        check_output_arity(outputs, 1)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].rank, 4)?;
        s.equals(&outputs[0].rank, 4)?;
        s.given(&inputs[0].shape, move |s, shape| {
            let dims: Option<Vec<usize>> = shape.iter().map(|d| d.to_usize().ok()).collect();
            let Some(dims) = dims else { return Ok(()) };
            let (h, w) = self.convolved_hw(dims[2], dims[3]);
            let (ho, wo) = self.geometry(dims[1], h, w).output().map_err(|e| format_err!("{e}"))?;
            s.equals(
                &outputs[0].shape,
                ShapeFactoid::from(vec![
                    dims[0].to_dim(),
                    self.common.weight.dims[0].to_dim(),
                    ho.to_dim(),
                    wo.to_dim(),
                ]),
            )
        })
    }

    fn wire(
        &self,
        prefix: &str,
        model: &mut TypedModel,
        inputs: &[OutletId],
    ) -> TractResult<TVec<OutletId>> {
        let shape = fixed_shape(model, prefix, inputs[0], "the int8 convolution")?;
        ensure!(shape.len() == 4 && shape[0] == 1, "{prefix}: input {shape:?} is not 1xCxHxW");
        let c = &self.common;
        ensure!(
            shape[1] == c.weight.dims[1],
            "{prefix}: input has {} channels, the weight {}",
            shape[1],
            c.weight.dims[1]
        );
        let (h, w) = self.convolved_hw(shape[2], shape[3]);
        let geo = self.geometry(shape[1], h, w);
        let (scales, bias) = (&c.weight.scales, c.weight.bias.as_deref());
        let bilinear = match &self.attrs.input_resize {
            Some(resize) => Some(
                resize
                    .kernel(shape[1], shape[2], shape[3], c.isa)
                    .with_context(|| prefix.to_string())?,
            ),
            None => None,
        };
        let (relu, input_relu) = (self.attrs.relu, self.attrs.input_relu);
        let at = |e: edge_depth_kernels::KernelError| format_err!("{prefix}: {e}");
        let kernel = match &c.weight.codes {
            WeightCodes::Int8(w) => {
                let k = QConv2d::new(geo, c.act, w.clone(), scales, bias, c.isa)
                    .map_err(at)?
                    .with_relu(relu)
                    .with_input_relu(input_relu);
                ConvKernel::Int8(match bilinear {
                    Some(b) => k.with_input_resize(b).map_err(at)?,
                    None => k,
                })
            }
            WeightCodes::Int16(w) => {
                let k = QConv2dW16::new(geo, c.act, w, scales, bias, c.isa)
                    .map_err(at)?
                    .with_relu(relu)
                    .with_input_relu(input_relu);
                ConvKernel::Int16(match bilinear {
                    Some(b) => k.with_input_resize(b).map_err(at)?,
                    None => k,
                })
            }
        };
        model.wire_node(prefix, Int8Conv { kernel: Arc::new(kernel) }, inputs)
    }
}

#[derive(Debug, Clone)]
struct MatMulSpec {
    common: Arc<Common>,
    gelu: bool,
    residual: bool,
    input_norm: Option<Arc<LayerNorm>>,
}

impl Expansion for MatMulSpec {
    fn name(&self) -> StaticName {
        INT8_MATMUL.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        check_input_arity(inputs, 1 + self.residual as usize)?;
        check_output_arity(outputs, 1)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].rank, &outputs[0].rank)?;
        s.given(&inputs[0].shape, move |s, shape| {
            let mut out: Vec<TDim> = shape.to_vec();
            if let Some(last) = out.last_mut() {
                *last = self.common.weight.dims[1].to_dim();
            }
            s.equals(&outputs[0].shape, ShapeFactoid::from(out))
        })
    }

    fn wire(
        &self,
        prefix: &str,
        model: &mut TypedModel,
        inputs: &[OutletId],
    ) -> TractResult<TVec<OutletId>> {
        let shape = fixed_shape(model, prefix, inputs[0], "the int8 matrix product")?;
        let c = &self.common;
        let (k, n) = (c.weight.dims[0], c.weight.dims[1]);
        ensure!(shape.last() == Some(&k), "{prefix}: input {shape:?} does not end in {k}");
        let WeightCodes::Int8(codes) = &c.weight.codes else {
            bail!("{prefix}: 16-bit weights run in convolutions only");
        };
        let kernel = QLinear::new(
            k,
            n,
            c.act,
            codes.clone(),
            &c.weight.scales,
            c.weight.bias.as_deref(),
            c.isa,
        )
        .map_err(|e| format_err!("{prefix}: {e}"))?
        .with_gelu(self.gelu);
        let kernel = match &self.input_norm {
            Some(norm) => kernel
                .with_input_layer_norm((**norm).clone())
                .map_err(|e| format_err!("{prefix}: {e}"))?,
            None => kernel,
        };
        let kernel = Arc::new(kernel);
        if !self.residual {
            return model.wire_node(prefix, Int8MatMul { kernel, residual: false }, inputs);
        }
        let mut out_shape = shape.clone();
        *out_shape.last_mut().context("scalar input")? = n;
        let residual_shape = model.outlet_fact(inputs[1])?.shape.as_concrete().map(|s| s.to_vec());
        if residual_shape.as_deref() == Some(&out_shape[..]) {
            return model.wire_node(prefix, Int8MatMul { kernel, residual: true }, inputs);
        }
        // A broadcasting Add: the product, then tract's Add.
        let product = model.wire_node(
            format!("{prefix}.product"),
            Int8MatMul { kernel, residual: false },
            &inputs[..1],
        )?;
        tract_hir::tract_core::ops::change_axes::wire_with_rank_broadcast(
            prefix,
            model,
            tract_hir::tract_core::ops::math::add(),
            &[product[0], inputs[1]],
        )
    }
}

#[derive(Debug, Clone)]
struct QuantDequantSpec {
    kernel: FakeQuant,
}

impl Expansion for QuantDequantSpec {
    fn name(&self) -> StaticName {
        QUANT_DEQUANT.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        check_input_arity(inputs, 1)?;
        check_output_arity(outputs, 1)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].shape, &outputs[0].shape)
    }

    fn wire(
        &self,
        prefix: &str,
        model: &mut TypedModel,
        inputs: &[OutletId],
    ) -> TractResult<TVec<OutletId>> {
        let shape = fixed_shape(model, prefix, inputs[0], "quantize-dequantize")?;
        model.wire_node(prefix, OneInputOp::new(self.kernel, shape), inputs)
    }
}

impl OneInputKernel for FakeQuant {
    const OP: &'static str = QUANT_DEQUANT;
    fn label(&self) -> String {
        format!("{}_quant_dequant_f32", self.isa.name())
    }
    fn run_into(
        &self,
        x: &[f32],
        _: &[usize],
        y: &mut [f32],
        threads: usize,
    ) -> edge_depth_kernels::Result<()> {
        self.run(x, y, threads)
    }
}

/// A convolution's kernel: int8 weights, or int16 weights as two int8 planes.
#[derive(Debug, Clone)]
pub enum ConvKernel {
    Int8(QConv2d),
    Int16(QConv2dW16),
}

impl ConvKernel {
    pub fn geometry(&self) -> &Conv2dGeometry {
        match self {
            ConvKernel::Int8(k) => k.geometry(),
            ConvKernel::Int16(k) => k.geometry(),
        }
    }

    pub fn output_hw(&self) -> (usize, usize) {
        match self {
            ConvKernel::Int8(k) => k.output_hw(),
            ConvKernel::Int16(k) => k.output_hw(),
        }
    }

    pub fn kernel_name(&self) -> String {
        match self {
            ConvKernel::Int8(k) => k.kernel_name(),
            ConvKernel::Int16(k) => k.kernel_name(),
        }
    }

    pub fn run(&self, x: &[f32], y: &mut [f32], threads: usize) -> edge_depth_kernels::Result<()> {
        match self {
            ConvKernel::Int8(k) => k.run(x, y, threads),
            ConvKernel::Int16(k) => k.run(x, y, threads),
        }
    }

    /// Multiply-adds of the int8 products (twice the layer's for 16-bit weights).
    fn macs(&self) -> u64 {
        let planes = if matches!(self, ConvKernel::Int16(_)) { 2 } else { 1 };
        planes * self.geometry().macs()
    }
}

/// The typed op: one quantized convolution on f32 in, f32 out.
#[derive(Debug, Clone)]
pub struct Int8Conv {
    pub kernel: Arc<ConvKernel>,
}

impl PartialEq for Int8Conv {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.kernel, &other.kernel)
    }
}
impl Eq for Int8Conv {}

impl Op for Int8Conv {
    fn name(&self) -> StaticName {
        INT8_CONV.into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![self.kernel.kernel_name()])
    }

    op_as_typed_op!();
}

impl EvalOp for Int8Conv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{INT8_CONV} takes one input, got {}", inputs.len());
        let (ho, wo) = self.kernel.output_hw();
        let shape = [1, self.kernel.geometry().out_channels, ho, wo];
        eval_on_kernel(&inputs, &shape, |x, y, threads| self.kernel.run(x[0], y, threads))
    }
}

impl TypedOp for Int8Conv {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let g = self.kernel.geometry();
        let (ho, wo) = self.kernel.output_hw();
        Ok(tvec!(f32::fact([1, g.out_channels, ho, wo])))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        Ok(tvec!((Cost::FMA(i8::datum_type()), (self.kernel.macs() as usize).to_dim())))
    }

    as_op!();
}

/// The typed op: one quantized matrix product (+ bias) on f32 in, f32 out.
#[derive(Debug, Clone)]
pub struct Int8MatMul {
    pub kernel: Arc<QLinear>,
    /// A second input, of the output's shape, is added to the output.
    pub residual: bool,
}

impl PartialEq for Int8MatMul {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.kernel, &other.kernel)
    }
}
impl Eq for Int8MatMul {}

impl Op for Int8MatMul {
    fn name(&self) -> StaticName {
        INT8_MATMUL.into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![if self.residual {
            format!("{}_residual", self.kernel.kernel_name())
        } else {
            self.kernel.kernel_name()
        }])
    }

    op_as_typed_op!();
}

impl EvalOp for Int8MatMul {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let arity = 1 + self.residual as usize;
        ensure!(
            inputs.len() == arity,
            "{INT8_MATMUL} takes {arity} input(s), got {}",
            inputs.len()
        );
        let k = self.kernel.k();
        let mut shape: TVec<usize> = inputs[0].shape().into();
        let Some((last, leading)) = shape.split_last_mut() else {
            bail!("{INT8_MATMUL}: scalar input")
        };
        ensure!(*last == k, "input {:?} does not end in {k}", inputs[0].shape());
        let rows: usize = leading.iter().product();
        *last = self.kernel.n();
        eval_on_kernel(&inputs, &shape, |x, y, threads| {
            self.kernel.run_adding(x[0], rows, x.get(1).copied(), y, threads)
        })
    }
}

impl TypedOp for Int8MatMul {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut shape = inputs[0].shape.to_tvec();
        *shape.last_mut().context("scalar input")? = self.kernel.n().to_dim();
        Ok(tvec!(f32::fact(shape)))
    }

    fn cost(&self, inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let rows: TDim = inputs[0].shape.iter().rev().skip(1).product();
        Ok(tvec!((Cost::FMA(i8::datum_type()), rows * (self.kernel.k() * self.kernel.n()))))
    }

    as_op!();
}
