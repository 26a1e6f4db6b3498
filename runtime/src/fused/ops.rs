//! tract ops for the fused subgraphs, on `edge-depth-kernels`.

use edge_depth_kernels::attention::{Attention, AttentionLayout, AttentionPrecision, AttentionShape};
use edge_depth_kernels::Isa;
use edge_depth_kernels::resize::{Bilinear, CoordinateMode};
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::NodeProto;

use edge_depth_kernels::norm::{Gct, GroupNorm, LayerNorm};
use edge_depth_kernels::pool::MaxPool2d;

use edge_depth_kernels::pointwise::Pointwise;

use super::lower::{ATTENTION, GCT, GROUP_NORM, LAYER_NORM, MAX_POOL, POINTWISE, RESIZE};
use crate::lowering::family;
use crate::quantized::ops::eval_on_kernel;

pub fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(ATTENTION, build_attention);
    onnx.op_register.insert(RESIZE, build_resize);
    onnx.op_register.insert(GROUP_NORM, build_group_norm);
    onnx.op_register.insert(LAYER_NORM, build_layer_norm);
    onnx.op_register.insert(GCT, build_gct);
    onnx.op_register.insert(MAX_POOL, build_max_pool);
    onnx.op_register.insert(POINTWISE, build_pointwise);
}

fn build_pointwise(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let relu = node.attribute.iter().any(|a| a.name == "relu" && a.i != 0);
    Ok((tract_hir::ops::expandable::expand(PointwiseSpec { relu, isa: family(node)? }), vec![]))
}

/// Input `i` of a node being wired, which must be a constant (the fused ops' weights): its shape
/// and values as f32.
fn constant_input(model: &TypedModel, prefix: &str, inputs: &[OutletId], i: usize) -> TractResult<(Vec<usize>, Vec<f32>)> {
    let fact = model.outlet_fact(inputs[i])?;
    let k = fact.konst.as_ref().with_context(|| format!("{prefix}: input {i} is not a constant"))?;
    let k = k.cast_to::<f32>()?;
    let view = k.try_as_plain_ram()?;
    Ok((k.shape().to_vec(), view.as_slice::<f32>()?.to_vec()))
}

fn float_attr(node: &NodeProto, name: &str) -> Option<f32> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.f)
}

fn build_group_norm(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let int = |name: &str| node.attribute.iter().find(|a| a.name == name).map(|a| a.i);
    let groups = int("groups").filter(|&g| g > 0).with_context(|| format!("{}: no positive groups attribute", node.name))? as usize;
    let spec = NormSpec { kind: NormKind::Group { groups, relu: int("relu") == Some(1) }, epsilon: float_attr(node, "epsilon").unwrap_or(1e-5), isa: family(node)? };
    Ok((tract_hir::ops::expandable::expand(spec), vec![]))
}

fn build_layer_norm(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let spec = NormSpec { kind: NormKind::Layer, epsilon: float_attr(node, "epsilon").unwrap_or(1e-5), isa: family(node)? };
    Ok((tract_hir::ops::expandable::expand(spec), vec![]))
}

fn build_gct(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let epsilon_mean = float_attr(node, "epsilon_mean").with_context(|| format!("{}: no epsilon_mean", node.name))?;
    let spec = NormSpec { kind: NormKind::Gct { epsilon_mean }, epsilon: float_attr(node, "epsilon").unwrap_or(1e-5), isa: family(node)? };
    Ok((tract_hir::ops::expandable::expand(spec), vec![]))
}

fn build_max_pool(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let ints = |name: &str| -> TractResult<Vec<usize>> {
        let a = node.attribute.iter().find(|a| a.name == name).with_context(|| format!("{}: no {name}", node.name))?;
        Ok(a.ints.iter().map(|&v| v as usize).collect())
    };
    let (k, s, p) = (ints("kernel_shape")?, ints("strides")?, ints("pads")?);
    ensure!(k.len() == 2 && s.len() == 2 && p.len() == 4, "{}: a 2-d pool needs 2 kernel dims, 2 strides and 4 pads", node.name);
    let spec = MaxPoolSpec { kernel: [k[0], k[1]], stride: [s[0], s[1]], pads: [p[0], p[1], p[2], p[3]], isa: family(node)? };
    Ok((tract_hir::ops::expandable::expand(spec), vec![]))
}

/// `MaxPool` on NCHW with constant geometry.
#[derive(Debug, Clone)]
struct MaxPoolSpec {
    kernel: [usize; 2],
    stride: [usize; 2],
    pads: [usize; 4],
    isa: Isa,
}

impl MaxPoolSpec {
    fn kernel_for(&self, shape: &[usize]) -> TractResult<MaxPool2d> {
        let [n, c, h, w] = shape[..] else { bail!("max pool input {shape:?} is not NCHW") };
        MaxPool2d::new(n * c, (h, w), self.kernel, self.stride, self.pads, self.isa).map_err(|e| format_err!("{e}"))
    }
}

impl Expansion for MaxPoolSpec {
    fn name(&self) -> StaticName {
        MAX_POOL.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(&'s self, s: &mut Solver<'r>, inputs: &'p [TensorProxy], outputs: &'p [TensorProxy]) -> InferenceResult {
        check_input_arity(inputs, 1)?;
        check_output_arity(outputs, 1)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].rank, 4)?;
        s.given(&inputs[0].shape, move |s, shape| {
            let dims: Option<Vec<usize>> = shape.iter().map(|d| d.to_usize().ok()).collect();
            let Some(dims) = dims else { return Ok(()) };
            let (oh, ow) = self.kernel_for(&dims)?.output;
            s.equals(&outputs[0].shape, ShapeFactoid::from(vec![dims[0].to_dim(), dims[1].to_dim(), oh.to_dim(), ow.to_dim()]))
        })
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let shape = model.outlet_fact(inputs[0])?.shape.as_concrete().map(|s| s.to_vec()).with_context(|| format!("{prefix}: max pool needs a fixed shape"))?;
        let kernel = self.kernel_for(&shape).with_context(|| prefix.to_string())?;
        let out_shape = vec![shape[0], shape[1], kernel.output.0, kernel.output.1];
        model.wire_node(prefix, OneInputOp::new(kernel, out_shape), inputs)
    }
}

fn build_attention(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let scale = node.attribute.iter().find(|a| a.name == "scale").map(|a| a.f).unwrap_or(1.0);
    let precision = match node.attribute.iter().find(|a| a.name == "precision").map(|a| a.s.as_slice()) {
        None | Some(b"f32") => AttentionPrecision::F32,
        Some(b"bf16") => AttentionPrecision::Bf16,
        Some(other) => bail!("{}: unknown attention precision {:?}", node.name, String::from_utf8_lossy(other)),
    };
    let int = |name: &str| node.attribute.iter().find(|a| a.name == name).map(|a| a.i);
    let heads = match (int("heads"), int("head_dim"), int("value_dim"), node.attribute.iter().find(|a| a.name == "offsets")) {
        (Some(h), Some(d), Some(dv), Some(o)) if h > 0 && d > 0 && dv > 0 && o.ints.len() == 3 && o.ints.iter().all(|&x| x >= 0) => Some(Heads {
            heads: h as usize,
            head_dim: d as usize,
            value_dim: dv as usize,
            offsets: [o.ints[0] as usize, o.ints[1] as usize, o.ints[2] as usize],
        }),
        (None, None, None, None) => None,
        _ => bail!("{}: incomplete interleaved-heads attributes", node.name),
    };
    let kernel = Attention::new(precision, family(node)?).map_err(|e| format_err!("{}: {e}", node.name))?;
    Ok((tract_hir::ops::expandable::expand(AttentionSpec { scale, kernel, heads }), vec![]))
}

fn build_resize(_ctx: &ParsingContext, node: &NodeProto) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    Ok((tract_hir::ops::expandable::expand(ResizeSpec::from_attributes(node, "")?), vec![]))
}

#[derive(Debug, Clone)]
struct AttentionSpec {
    scale: f32,
    kernel: Attention,
    /// Set when the inputs are [n, t, W] tensors holding the heads side by side.
    heads: Option<Heads>,
}

/// Interleaved heads: Q, K and V are columns offsets[i].. of their inputs, H heads of
/// head_dim (value_dim for V) each; the output is [n, t, H, value_dim].
#[derive(Debug, Clone, Copy, PartialEq)]
struct Heads {
    heads: usize,
    head_dim: usize,
    value_dim: usize,
    offsets: [usize; 3],
}

impl Heads {
    fn shape_and_layout(&self, q: &[usize], k: &[usize], v: &[usize]) -> Option<(AttentionShape, AttentionLayout, Vec<usize>)> {
        let ([n, tq, wq], [nk, tk, wk], [nv, tv, wv]) = (q, k, v) else { return None };
        let (h, d, dv) = (self.heads, self.head_dim, self.value_dim);
        let [oq, ok, ov] = self.offsets;
        if n != nk || n != nv || tk != tv || oq + h * d > *wq || ok + h * d > *wk || ov + h * dv > *wv {
            return None;
        }
        let shape = AttentionShape { batch: n * h, n: *tq, dk: d, m: *tk, dv };
        let layout = AttentionLayout::interleaved_heads(&shape, h, *tq, *tk, [*wq, *wk, *wv], self.offsets);
        Some((shape, layout, vec![*n, *tq, h, dv]))
    }
}

/// (batch dims, n, dk, m, dv) when the three shapes form a plain batched attention.
fn attention_shape(a: &[usize], b: &[usize], v: &[usize]) -> Option<AttentionShape> {
    let r = a.len();
    if r < 2 || b.len() != r || v.len() != r || a[..r - 2] != b[..r - 2] || a[..r - 2] != v[..r - 2] {
        return None;
    }
    let (n, dk, m, dv) = (a[r - 2], a[r - 1], b[r - 1], v[r - 1]);
    (b[r - 2] == dk && v[r - 2] == m).then(|| AttentionShape { batch: a[..r - 2].iter().product(), n, dk, m, dv })
}

impl Expansion for AttentionSpec {
    fn name(&self) -> StaticName {
        ATTENTION.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(&'s self, s: &mut Solver<'r>, inputs: &'p [TensorProxy], outputs: &'p [TensorProxy]) -> InferenceResult {
        check_input_arity(inputs, 3)?;
        check_output_arity(outputs, 1)?;
        for i in inputs {
            s.equals(&i.datum_type, f32::datum_type())?;
        }
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        if let Some(h) = self.heads {
            return s.given(&inputs[0].shape, move |s, q| {
                let out: Vec<TDim> = vec![q[0].clone(), q[1].clone(), h.heads.to_dim(), h.value_dim.to_dim()];
                s.equals(&outputs[0].shape, ShapeFactoid::from(out))
            });
        }
        s.given_2(&inputs[0].shape, &inputs[2].shape, move |s, a, v| {
            let mut out: Vec<TDim> = a.to_vec();
            if let (Some(last), Some(dv)) = (out.last_mut(), v.last()) {
                *last = dv.clone();
            }
            s.equals(&outputs[0].shape, ShapeFactoid::from(out))
        })
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let concrete = |m: &TypedModel, o: OutletId| m.outlet_fact(o).ok().and_then(|f| f.shape.as_concrete().map(|s| s.to_vec()));
        let (a, b, v) = (concrete(model, inputs[0]), concrete(model, inputs[1]), concrete(model, inputs[2]));
        let (Some(a), Some(b), Some(v)) = (a, b, v) else { bail!("{prefix}: fused attention needs fixed shapes") };
        let (shape, layout, out) = match self.heads {
            Some(h) => h.shape_and_layout(&a, &b, &v).with_context(|| format!("{prefix}: shapes {a:?} {b:?} {v:?} do not hold {h:?}"))?,
            None => {
                let shape = attention_shape(&a, &b, &v).with_context(|| format!("{prefix}: shapes {a:?} {b:?} {v:?} are not a batched attention"))?;
                let mut out = a.clone();
                if let Some(last) = out.last_mut() {
                    *last = shape.dv;
                }
                (shape, AttentionLayout::dense(&shape), out)
            }
        };
        model.wire_node(prefix, FusedAttention { shape, layout, scale: self.scale, kernel: self.kernel, out_shape: out }, inputs)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct FusedAttention {
    shape: AttentionShape,
    layout: AttentionLayout,
    scale: f32,
    kernel: Attention,
    out_shape: Vec<usize>,
}
impl Eq for FusedAttention {}

impl Op for FusedAttention {
    fn name(&self) -> StaticName {
        ATTENTION.into()
    }
    fn info(&self) -> TractResult<Vec<String>> {
        let interleaved = if self.layout == AttentionLayout::dense(&self.shape) { "" } else { " heads in place" };
        Ok(vec![format!("{}{interleaved}", self.kernel.kernel_name(&self.shape))])
    }
    op_as_typed_op!();
}

impl EvalOp for FusedAttention {
    op_out_of_plan!();
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 3, "{ATTENTION} takes three inputs, got {}", inputs.len());
        eval_on_kernel(&inputs, &self.out_shape, |x, y, threads| self.kernel.run_strided(self.shape, &self.layout, self.scale, x[0], x[1], x[2], y, threads))
    }
}

impl TypedOp for FusedAttention {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&self.out_shape)))
    }
    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        Ok(tvec!((Cost::FMA(f32::datum_type()), (self.shape.macs() as usize).to_dim())))
    }
    as_op!();
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    Sizes(usize, usize),
    Scales(f32, f32),
}

/// A bilinear resize as the lowering wrote it: its own node, or folded into the int8
/// convolution it feeds (attributes `resize_mode`, `resize_sizes` / `resize_scales`).
#[derive(Debug, Clone)]
pub(crate) struct ResizeSpec {
    mode: CoordinateMode,
    target: Target,
    isa: Isa,
}

impl ResizeSpec {
    /// The resize described by `node`'s attributes whose names start with `prefix`.
    pub(crate) fn from_attributes(node: &NodeProto, prefix: &str) -> TractResult<Self> {
        let get = |n: &str| node.attribute.iter().find(|a| a.name == format!("{prefix}{n}"));
        let mode = match get("mode").map(|a| a.s.as_slice()) {
            Some(b"align_corners") => CoordinateMode::AlignCorners,
            _ => CoordinateMode::HalfPixel,
        };
        let target = match (get("sizes"), get("scales")) {
            (Some(s), _) if s.ints.len() == 4 => Target::Sizes(s.ints[2] as usize, s.ints[3] as usize),
            (None, Some(s)) if s.floats.len() == 4 => Target::Scales(s.floats[2], s.floats[3]),
            _ => bail!("{}: no 4-d {prefix}sizes or {prefix}scales", node.name),
        };
        Ok(ResizeSpec { mode, target, isa: family(node)? })
    }

    /// Output (height, width) for an input of h x w.
    pub(crate) fn output(&self, h: usize, w: usize) -> (usize, usize) {
        match self.target {
            Target::Sizes(oh, ow) => (oh, ow),
            Target::Scales(sh, sw) => ((h as f32 * sh).floor() as usize, (w as f32 * sw).floor() as usize),
        }
    }

    /// The kernel for `planes` planes of h x w.
    pub(crate) fn kernel(&self, planes: usize, h: usize, w: usize) -> TractResult<Bilinear> {
        Bilinear::new(planes, (h, w), self.output(h, w), self.mode, self.isa).map_err(|e| format_err!("{e}"))
    }
}

impl Expansion for ResizeSpec {
    fn name(&self) -> StaticName {
        RESIZE.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(&'s self, s: &mut Solver<'r>, inputs: &'p [TensorProxy], outputs: &'p [TensorProxy]) -> InferenceResult {
        check_input_arity(inputs, 1)?;
        check_output_arity(outputs, 1)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].rank, 4)?;
        s.given(&inputs[0].shape, move |s, shape| {
            let (Ok(h), Ok(w)) = (shape[2].to_usize(), shape[3].to_usize()) else { return Ok(()) };
            let (oh, ow) = self.output(h, w);
            s.equals(&outputs[0].shape, ShapeFactoid::from(vec![shape[0].clone(), shape[1].clone(), oh.to_dim(), ow.to_dim()]))
        })
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let shape = model.outlet_fact(inputs[0])?.shape.as_concrete().map(|s| s.to_vec()).with_context(|| format!("{prefix}: resize needs a fixed shape"))?;
        let (oh, ow) = self.output(shape[2], shape[3]);
        let kernel = self.kernel(shape[0] * shape[1], shape[2], shape[3]).with_context(|| prefix.to_string())?;
        model.wire_node(prefix, OneInputOp::new(kernel, vec![shape[0], shape[1], oh, ow]), inputs)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum NormKind {
    Group { groups: usize, relu: bool },
    Layer,
    /// Inputs x, alpha, gamma, beta.
    Gct { epsilon_mean: f32 },
}

/// Group norm (+ affine, + ReLU) on NCHW, or layer norm over the last axis; scale and shift are
/// constant inputs, read once when the op is wired.
#[derive(Debug, Clone)]
struct NormSpec {
    kind: NormKind,
    epsilon: f32,
    isa: Isa,
}

impl Expansion for NormSpec {
    fn name(&self) -> StaticName {
        match self.kind {
            NormKind::Group { .. } => GROUP_NORM.into(),
            NormKind::Layer => LAYER_NORM.into(),
            NormKind::Gct { .. } => GCT.into(),
        }
    }

    fn rules<'r, 'p: 'r, 's: 'r>(&'s self, s: &mut Solver<'r>, inputs: &'p [TensorProxy], outputs: &'p [TensorProxy]) -> InferenceResult {
        // x, scale[, shift[, residual (group norm)]].
        if inputs.len() < 2 || inputs.len() > 4 {
            bail!("{} takes 2 to 4 inputs, got {}", self.name(), inputs.len());
        }
        check_output_arity(outputs, 1)?;
        for i in inputs {
            s.equals(&i.datum_type, f32::datum_type())?;
        }
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].shape, &outputs[0].shape)
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let shape = model.outlet_fact(inputs[0])?.shape.as_concrete().map(|s| s.to_vec()).with_context(|| format!("{prefix}: normalisation needs a fixed shape"))?;
        if let NormKind::Gct { epsilon_mean } = self.kind {
            ensure!(inputs.len() == 4, "{prefix}: gct takes x, alpha, gamma and beta");
            let [n, c, ref spatial @ ..] = shape[..] else { bail!("{prefix}: gct input {shape:?} has no channel axis") };
            let param = |i: usize| constant_input(model, prefix, inputs, i).map(|(_, v)| v);
            let k = Gct::new(n, c, spatial.iter().product(), self.epsilon, epsilon_mean, param(1)?, param(2)?, param(3)?, self.isa).map_err(|e| format_err!("{prefix}: {e}"))?;
            return model.wire_node(prefix, FusedNorm { kernel: NormKernel::Gct(std::sync::Arc::new(k)), shape, residual: false }, &inputs[..1]);
        }
        let gamma = constant_input(model, prefix, inputs, 1)?.1;
        let beta = if inputs.len() >= 3 { constant_input(model, prefix, inputs, 2)?.1 } else { vec![0.0; gamma.len()] };
        let mut wired: Vec<OutletId> = vec![inputs[0]];
        if inputs.len() == 4 {
            ensure!(matches!(self.kind, NormKind::Group { .. }), "{prefix}: only group norm takes a residual");
            let r = model.outlet_fact(inputs[3])?.shape.as_concrete().map(|s| s.to_vec());
            ensure!(r.as_deref() == Some(&shape[..]), "{prefix}: residual {r:?} does not match the input {shape:?}");
            wired.push(inputs[3]);
        }
        let kernel = match self.kind {
            NormKind::Group { groups, relu } => {
                let [n, c, ref spatial @ ..] = shape[..] else { bail!("{prefix}: group norm input {shape:?} has no channel axis") };
                let k = GroupNorm::new(n, c, spatial.iter().product(), groups, self.epsilon, gamma, beta, relu, self.isa).map_err(|e| format_err!("{prefix}: {e}"))?;
                NormKernel::Group(std::sync::Arc::new(k))
            }
            NormKind::Layer => {
                let cols = *shape.last().with_context(|| format!("{prefix}: layer norm of a scalar"))?;
                let k = LayerNorm::new(cols, self.epsilon, gamma, beta, self.isa).map_err(|e| format_err!("{prefix}: {e}"))?;
                NormKernel::Layer(std::sync::Arc::new(k))
            }
            NormKind::Gct { .. } => bail!("{prefix}: gct is wired above"),
        };
        let residual = wired.len() == 2;
        model.wire_node(prefix, FusedNorm { kernel, shape, residual }, &wired)
    }
}

#[derive(Debug, Clone)]
enum NormKernel {
    Group(std::sync::Arc<GroupNorm>),
    Layer(std::sync::Arc<LayerNorm>),
    Gct(std::sync::Arc<Gct>),
}

#[derive(Debug, Clone)]
pub struct FusedNorm {
    kernel: NormKernel,
    shape: Vec<usize>,
    /// A second input is added before the ReLU.
    residual: bool,
}

impl PartialEq for FusedNorm {
    fn eq(&self, other: &Self) -> bool {
        match (&self.kernel, &other.kernel) {
            (NormKernel::Group(a), NormKernel::Group(b)) => std::sync::Arc::ptr_eq(a, b),
            (NormKernel::Layer(a), NormKernel::Layer(b)) => std::sync::Arc::ptr_eq(a, b),
            (NormKernel::Gct(a), NormKernel::Gct(b)) => std::sync::Arc::ptr_eq(a, b),
            _ => false,
        }
    }
}
impl Eq for FusedNorm {}

impl Op for FusedNorm {
    fn name(&self) -> StaticName {
        match self.kernel {
            NormKernel::Group(_) => GROUP_NORM.into(),
            NormKernel::Layer(_) => LAYER_NORM.into(),
            NormKernel::Gct(_) => GCT.into(),
        }
    }
    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![match &self.kernel {
            NormKernel::Group(k) if k.relu && self.residual => "group_norm_add_relu_f32".into(),
            NormKernel::Group(k) if k.relu => "group_norm_relu_f32".into(),
            NormKernel::Group(_) => "group_norm_f32".into(),
            NormKernel::Layer(_) => "layer_norm_f32".into(),
            NormKernel::Gct(_) => "gated_channel_transform_f32".into(),
        }])
    }
    op_as_typed_op!();
}

impl EvalOp for FusedNorm {
    op_out_of_plan!();
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(!inputs.is_empty() && inputs.len() <= 2, "{} takes one or two inputs, got {}", self.name(), inputs.len());
        eval_on_kernel(&inputs, &self.shape, |x, y, threads| match &self.kernel {
            NormKernel::Group(k) => k.run_with_residual(x[0], x.get(1).copied(), y, threads),
            NormKernel::Layer(k) => k.run(x[0], y, threads),
            NormKernel::Gct(k) => k.run(x[0], y, threads),
        })
    }
}

impl TypedOp for FusedNorm {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&self.shape)))
    }
    as_op!();
}

/// A float 1x1 convolution to a few channels: x [n, ci, h, w], constant weights [co, ci, 1, 1]
/// and bias [co].
#[derive(Debug, Clone)]
struct PointwiseSpec {
    relu: bool,
    isa: Isa,
}

impl Expansion for PointwiseSpec {
    fn name(&self) -> StaticName {
        POINTWISE.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(&'s self, s: &mut Solver<'r>, inputs: &'p [TensorProxy], outputs: &'p [TensorProxy]) -> InferenceResult {
        if inputs.len() < 2 || inputs.len() > 3 {
            bail!("{POINTWISE} takes 2 or 3 inputs, got {}", inputs.len());
        }
        check_output_arity(outputs, 1)?;
        for i in inputs {
            s.equals(&i.datum_type, f32::datum_type())?;
        }
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].rank, 4)?;
        s.given_2(&inputs[0].shape, &inputs[1].shape, move |s, x, w| {
            let out: Vec<TDim> = vec![x[0].clone(), w[0].clone(), x[2].clone(), x[3].clone()];
            s.equals(&outputs[0].shape, ShapeFactoid::from(out))
        })
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let shape = model.outlet_fact(inputs[0])?.shape.as_concrete().map(|s| s.to_vec()).with_context(|| format!("{prefix}: pointwise conv needs a fixed shape"))?;
        let (wshape, weights) = constant_input(model, prefix, inputs, 1)?;
        let bias = if inputs.len() == 3 { Some(constant_input(model, prefix, inputs, 2)?.1) } else { None };
        let [n, ci, h, w] = shape[..] else { bail!("{prefix}: input {shape:?} is not NCHW") };
        ensure!(wshape.len() == 4 && wshape[1] == ci, "{prefix}: weights {wshape:?} for {ci} input channels");
        let kernel = Pointwise::new(ci, wshape[0], weights, bias, self.relu, self.isa).map_err(|e| format_err!("{prefix}: {e}"))?;
        let out_shape = vec![n, wshape[0], h, w];
        model.wire_node(prefix, OneInputOp::new(kernel, out_shape), &inputs[..1])
    }
}

/// A kernel behind one of the fused single-input ops (resize, max pool, pointwise conv): the
/// op's name, the label `info` and profiles show, and the run on the input's f32 data into an
/// output of `out_shape`.
pub trait OneInputKernel: std::fmt::Debug + Send + Sync + 'static {
    const OP: &'static str;
    fn label(&self) -> String;
    fn run_into(&self, x: &[f32], out_shape: &[usize], y: &mut [f32], threads: usize) -> edge_depth_kernels::Result<()>;
}

impl OneInputKernel for Bilinear {
    const OP: &'static str = RESIZE;
    fn label(&self) -> String {
        "separable_bilinear_f32".into()
    }
    fn run_into(&self, x: &[f32], _: &[usize], y: &mut [f32], threads: usize) -> edge_depth_kernels::Result<()> {
        self.run(x, y, threads)
    }
}

impl OneInputKernel for MaxPool2d {
    const OP: &'static str = MAX_POOL;
    fn label(&self) -> String {
        let [kh, kw] = self.kernel;
        format!("max_pool_f32_{kh}x{kw}")
    }
    fn run_into(&self, x: &[f32], _: &[usize], y: &mut [f32], threads: usize) -> edge_depth_kernels::Result<()> {
        self.run(x, y, threads)
    }
}

impl OneInputKernel for Pointwise {
    const OP: &'static str = POINTWISE;
    fn label(&self) -> String {
        let relu = if self.relu { "_relu" } else { "" };
        format!("pointwise_conv_f32_{}x{}{relu}", self.out_channels, self.in_channels)
    }
    fn run_into(&self, x: &[f32], out_shape: &[usize], y: &mut [f32], threads: usize) -> edge_depth_kernels::Result<()> {
        self.run(x, out_shape[0], out_shape[2] * out_shape[3], y, threads)
    }
}

/// The typed op of a [`OneInputKernel`], with the output shape fixed when it was wired.
#[derive(Debug)]
pub struct OneInputOp<K> {
    kernel: std::sync::Arc<K>,
    out_shape: Vec<usize>,
}

impl<K: OneInputKernel> OneInputOp<K> {
    pub(crate) fn new(kernel: K, out_shape: Vec<usize>) -> Self {
        OneInputOp { kernel: std::sync::Arc::new(kernel), out_shape }
    }
}

impl<K> Clone for OneInputOp<K> {
    fn clone(&self) -> Self {
        OneInputOp { kernel: self.kernel.clone(), out_shape: self.out_shape.clone() }
    }
}

impl<K> PartialEq for OneInputOp<K> {
    fn eq(&self, other: &Self) -> bool {
        std::sync::Arc::ptr_eq(&self.kernel, &other.kernel)
    }
}
impl<K> Eq for OneInputOp<K> {}

impl<K: OneInputKernel> Op for OneInputOp<K> {
    fn name(&self) -> StaticName {
        K::OP.into()
    }
    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![self.kernel.label()])
    }
    op_as_typed_op!();
}

impl<K: OneInputKernel> EvalOp for OneInputOp<K> {
    op_out_of_plan!();
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} takes one input, got {}", K::OP, inputs.len());
        eval_on_kernel(&inputs, &self.out_shape, |x, y, threads| self.kernel.run_into(x[0], &self.out_shape, y, threads))
    }
}

impl<K: OneInputKernel> TypedOp for OneInputOp<K> {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&self.out_shape)))
    }
    as_op!();
}
