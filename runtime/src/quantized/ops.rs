//! The two integer ops as tract sees them: ONNX builders for the lowered nodes, an inference
//! `Expansion` that fixes the kernel once the input shape is known, and a typed op that runs the
//! `edge-depth-kernels` code inside tract's plan (on the session's thread pool).

use std::sync::Arc;

use edge_depth_kernels::norm::LayerNorm;
use edge_depth_kernels::quantize::FakeQuant;
use edge_depth_kernels::{ActivationQuant, Conv2dGeometry, Isa, QConv2d, QLinear};
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::{AttributeProto, NodeProto};

use super::lower::{INT8_CONV, INT8_MATMUL, QUANT_DEQUANT};

/// Adds the integer ops to an ONNX framework instance. The kernel family travels in each node
/// (`crate::lowering::stamp_family`), not in a process-wide setting.
pub fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(INT8_CONV, build_conv);
    onnx.op_register.insert(INT8_MATMUL, build_matmul);
    onnx.op_register.insert(QUANT_DEQUANT, build_quant_dequant);
}

fn activation_quant(n: &NodeProto) -> TractResult<ActivationQuant> {
    let scale = attr(n, "x_scale")?.f;
    let zp = attr(n, "x_zero_point")?.i;
    let act = if attr(n, "x_unsigned")?.i != 0 {
        ensure!((0..=255).contains(&zp), "{}: uint8 zero point {zp}", n.name);
        ActivationQuant::uint8(scale, zp as u8)
    } else {
        ensure!((-128..=127).contains(&zp), "{}: int8 zero point {zp}", n.name);
        ActivationQuant::int8(scale, zp as i8)
    };
    act.check().map_err(|e| format_err!("{}: {e}", n.name))?;
    Ok(act)
}

fn build_quant_dequant(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let kernel = FakeQuant::new(activation_quant(node)?, crate::lowering::family(node)?).map_err(|e| format_err!("{}: {e}", node.name))?;
    Ok((tract_hir::ops::expandable::expand(QuantDequantSpec { kernel }), vec![]))
}

#[derive(Debug, Clone)]
struct QuantDequantSpec {
    kernel: FakeQuant,
}

impl Expansion for QuantDequantSpec {
    fn name(&self) -> StaticName {
        QUANT_DEQUANT.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(&'s self, s: &mut Solver<'r>, inputs: &'p [TensorProxy], outputs: &'p [TensorProxy]) -> InferenceResult {
        check_input_arity(inputs, 1)?;
        check_output_arity(outputs, 1)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].shape, &outputs[0].shape)
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let shape = model.outlet_fact(inputs[0])?.shape.as_concrete().map(|s| s.to_vec());
        let shape = shape.with_context(|| format!("{prefix}: quantize-dequantize needs a fixed shape"))?;
        model.wire_node(prefix, crate::fused::ops::OneInputOp::new(self.kernel, shape), inputs)
    }
}

impl crate::fused::ops::OneInputKernel for FakeQuant {
    const OP: &'static str = QUANT_DEQUANT;
    fn label(&self) -> String {
        format!("{}_quant_dequant_f32", self.isa.name())
    }
    fn run_into(&self, x: &[f32], _: &[usize], y: &mut [f32], threads: usize) -> edge_depth_kernels::Result<()> {
        self.run(x, y, threads)
    }
}

fn attr<'n>(n: &'n NodeProto, name: &str) -> TractResult<&'n AttributeProto> {
    n.attribute.iter().find(|a| a.name == name).with_context(|| format!("{}: no attribute {name}", n.name))
}

fn tensor_bytes<'n>(n: &'n NodeProto, name: &str) -> TractResult<(&'n [u8], Vec<usize>)> {
    let t = attr(n, name)?.t.as_ref().with_context(|| format!("{}: attribute {name} holds no tensor", n.name))?;
    Ok((&t.raw_data, t.dims.iter().map(|&d| d as usize).collect()))
}

fn tensor_f32(n: &NodeProto, name: &str) -> TractResult<Vec<f32>> {
    let (raw, _) = tensor_bytes(n, name)?;
    Ok(raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// What both lowered ops carry.
#[derive(Debug, Clone)]
struct Common {
    weight: Vec<i8>,
    weight_dims: Vec<usize>,
    weight_scale: Vec<f32>,
    bias: Option<Vec<f32>>,
    act: ActivationQuant,
    isa: Isa,
}

fn common(n: &NodeProto) -> TractResult<Common> {
    let (raw, weight_dims) = tensor_bytes(n, "weight")?;
    let weight: Vec<i8> = raw.iter().map(|&b| b as i8).collect();
    ensure!(weight.len() == weight_dims.iter().product::<usize>(), "{}: weight size does not match its dims", n.name);
    let act = activation_quant(n)?;
    let bias = if n.attribute.iter().any(|a| a.name == "bias") { Some(tensor_f32(n, "bias")?) } else { None };
    Ok(Common { weight, weight_dims, weight_scale: tensor_f32(n, "weight_scale")?, bias, act, isa: crate::lowering::family(n)? })
}

fn build_conv(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let ints = |name| attr(node, name).map(|a| a.ints.iter().map(|&v| v as usize).collect::<Vec<_>>());
    let (strides, dilations, pads) = (ints("strides")?, ints("dilations")?, ints("pads")?);
    Ok((
        tract_hir::ops::expandable::expand(ConvSpec {
            common: Arc::new(common(node)?),
            strides: [strides[0], strides[1]],
            dilations: [dilations[0], dilations[1]],
            pads: [pads[0], pads[1], pads[2], pads[3]],
            relu: node.attribute.iter().any(|a| a.name == "relu" && a.i != 0),
            input_relu: node.attribute.iter().any(|a| a.name == "input_relu" && a.i != 0),
            input_resize: match node.attribute.iter().any(|a| a.name == "resize_mode") {
                true => Some(crate::fused::ops::ResizeSpec::from_attributes(node, "resize_")?),
                false => None,
            },
        }),
        vec![],
    ))
}

fn build_matmul(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let flag = |name: &str| node.attribute.iter().any(|a| a.name == name && a.i != 0);
    let input_norm = match node.attribute.iter().find(|a| a.name == "ln_epsilon") {
        Some(eps) => {
            let (gamma, beta) = (tensor_f32(node, "ln_gamma")?, tensor_f32(node, "ln_beta")?);
            Some(Arc::new(LayerNorm::new(gamma.len(), eps.f, gamma, beta, crate::lowering::family(node)?).map_err(|e| format_err!("{}: {e}", node.name))?))
        }
        None => None,
    };
    let spec = MatMulSpec { common: Arc::new(common(node)?), gelu: flag("gelu"), residual: flag("residual"), input_norm };
    Ok((tract_hir::ops::expandable::expand(spec), vec![]))
}

#[derive(Debug, Clone)]
struct ConvSpec {
    common: Arc<Common>,
    strides: [usize; 2],
    dilations: [usize; 2],
    pads: [usize; 4],
    relu: bool,
    /// A Relu on the input, in its quantization (fused by `crate::fused::lower`).
    input_relu: bool,
    /// A bilinear resize of the input, done inside the convolution (`crate::fused::lower`).
    input_resize: Option<crate::fused::ops::ResizeSpec>,
}

impl ConvSpec {
    /// The (height, width) the convolution sees for an input of h x w.
    fn convolved_hw(&self, h: usize, w: usize) -> (usize, usize) {
        match &self.input_resize {
            Some(r) => r.output(h, w),
            None => (h, w),
        }
    }

    fn geometry(&self, c: usize, h: usize, w: usize) -> Conv2dGeometry {
        let d = &self.common.weight_dims;
        Conv2dGeometry {
            in_channels: c,
            out_channels: d[0],
            height: h,
            width: w,
            kernel: [d[2], d[3]],
            stride: self.strides,
            dilation: self.dilations,
            pads: self.pads,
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
            s.equals(&outputs[0].shape, ShapeFactoid::from(vec![dims[0].to_dim(), self.common.weight_dims[0].to_dim(), ho.to_dim(), wo.to_dim()]))
        })
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let shape = model.outlet_fact(inputs[0])?.shape.as_concrete().map(|s| s.to_vec());
        let shape = shape.with_context(|| format!("{prefix}: the int8 convolution needs a fixed input shape"))?;
        ensure!(shape.len() == 4 && shape[0] == 1, "{prefix}: input {shape:?} is not 1xCxHxW");
        ensure!(shape[1] == self.common.weight_dims[1], "{prefix}: input has {} channels, the weight {}", shape[1], self.common.weight_dims[1]);
        let c = &self.common;
        let (h, w) = self.convolved_hw(shape[2], shape[3]);
        let mut kernel = QConv2d::new(self.geometry(shape[1], h, w), c.act, c.weight.clone(), &c.weight_scale, c.bias.as_deref(), c.isa)
            .map_err(|e| format_err!("{prefix}: {e}"))?
            .with_relu(self.relu)
            .with_input_relu(self.input_relu);
        if let Some(resize) = &self.input_resize {
            let bilinear = resize.kernel(shape[1], shape[2], shape[3]).with_context(|| prefix.to_string())?;
            kernel = kernel.with_input_resize(bilinear).map_err(|e| format_err!("{prefix}: {e}"))?;
        }
        model.wire_node(prefix, Int8Conv { kernel: Arc::new(kernel) }, inputs)
    }
}

#[derive(Debug, Clone)]
struct MatMulSpec {
    common: Arc<Common>,
    /// Exact GELU after the bias (fused by `crate::fused::lower`).
    gelu: bool,
    /// A second input added to the output (a residual Add fused by `crate::fused::lower`).
    residual: bool,
    /// A layer norm of the input rows, done while quantizing them (`crate::fused::lower`).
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
                *last = self.common.weight_dims[1].to_dim();
            }
            s.equals(&outputs[0].shape, ShapeFactoid::from(out))
        })
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let shape = model.outlet_fact(inputs[0])?.shape.as_concrete().map(|s| s.to_vec());
        let shape = shape.with_context(|| format!("{prefix}: the int8 matrix product needs a fixed input shape"))?;
        let c = &self.common;
        let (k, n) = (c.weight_dims[0], c.weight_dims[1]);
        ensure!(shape.last() == Some(&k), "{prefix}: input {shape:?} does not end in {k}");
        let kernel = QLinear::new(k, n, c.act, c.weight.clone(), &c.weight_scale, c.bias.as_deref(), c.isa)
            .map_err(|e| format_err!("{prefix}: {e}"))?
            .with_gelu(self.gelu);
        let kernel = match &self.input_norm {
            Some(norm) => kernel.with_input_layer_norm((**norm).clone()).map_err(|e| format_err!("{prefix}: {e}"))?,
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
        let product = model.wire_node(format!("{prefix}.product"), Int8MatMul { kernel, residual: false }, &inputs[..1])?;
        tract_hir::tract_core::ops::change_axes::wire_with_rank_broadcast(prefix, model, tract_hir::tract_core::ops::math::add(), &[product[0], inputs[1]])
    }
}

/// Runs `f(threads)` inside the rayon pool of the executor the plan runs on.
pub(crate) fn on_tract_pool<R: Send>(f: impl FnOnce(usize) -> R + Send) -> R {
    use tract_linalg::multithread::{current_tract_executor, Executor};
    match current_tract_executor() {
        Executor::MultiThread(pool) => {
            let threads = pool.current_num_threads();
            pool.install(|| f(threads))
        }
        _ => f(1),
    }
}

/// Runs a kernel on the f32 data of `inputs` into a new f32 tensor of `out_shape`, inside the
/// plan's thread pool: what every op of ours does in `eval`.
pub(crate) fn eval_on_kernel(
    inputs: &[TValue],
    out_shape: &[usize],
    kernel: impl FnOnce(&[&[f32]], &mut [f32], usize) -> edge_depth_kernels::Result<()> + Send,
) -> TractResult<TVec<TValue>> {
    let mut out = unsafe { Tensor::uninitialized::<f32>(out_shape)? };
    {
        let views = inputs.iter().map(|t| t.try_as_plain_ram()).collect::<TractResult<Vec<_>>>()?;
        let xs = views.iter().map(|v| v.as_slice::<f32>()).collect::<TractResult<Vec<_>>>()?;
        let mut dst = out.try_as_plain_ram_mut()?;
        let y = dst.as_slice_mut::<f32>()?;
        on_tract_pool(|threads| kernel(&xs, y, threads)).map_err(|e| format_err!("{e}"))?;
    }
    Ok(tvec!(out.into_tvalue()))
}

/// The typed op: one quantized convolution on f32 in, f32 out.
#[derive(Debug, Clone)]
pub struct Int8Conv {
    pub kernel: Arc<QConv2d>,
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
        Ok(tvec!((Cost::FMA(i8::datum_type()), (self.kernel.geometry().macs() as usize).to_dim())))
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
        Ok(vec![if self.residual { format!("{}_residual", self.kernel.kernel_name()) } else { self.kernel.kernel_name() }])
    }

    op_as_typed_op!();
}

impl EvalOp for Int8MatMul {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let arity = 1 + self.residual as usize;
        ensure!(inputs.len() == arity, "{INT8_MATMUL} takes {arity} input(s), got {}", inputs.len());
        let k = self.kernel.k();
        let mut shape: TVec<usize> = inputs[0].shape().into();
        let Some((last, leading)) = shape.split_last_mut() else { bail!("{INT8_MATMUL}: scalar input") };
        ensure!(*last == k, "input {:?} does not end in {k}", inputs[0].shape());
        let rows: usize = leading.iter().product();
        *last = self.kernel.n();
        eval_on_kernel(&inputs, &shape, |x, y, threads| self.kernel.run_adding(x[0], rows, x.get(1).copied(), y, threads))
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
