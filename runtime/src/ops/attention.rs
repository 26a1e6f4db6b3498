//! `EdgeDepthAttention`: `softmax(scale * A . B) . V` over the last axis as one op, on dense
//! batched operands or on transformer heads read in place from [n, t, W] projections.

use edge_depth_kernels::attention::{
    Attention, AttentionLayout, AttentionPrecision, AttentionShape,
};
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::NodeProto;

use super::common::eval_on_kernel;
use super::{bad_node, family, ATTENTION};
use crate::graph::proto::{
    attr, attr_f, attr_i, attr_s, float_attr, int_attr, ints_attr, string_attr,
};

pub(crate) fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(ATTENTION, build);
}

/// Interleaved heads: Q, K and V are columns offsets[i].. of their inputs, `heads` heads of
/// `head_dim` (`value_dim` for V) each; the output is [n, t, heads, value_dim].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Heads {
    pub heads: usize,
    pub head_dim: usize,
    pub value_dim: usize,
    pub offsets: [usize; 3],
}

/// Inputs a [.., n, dk], b [.., dk, m], v [.., m, dv] (or three [n, t, W] tensors with `heads`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AttentionAttrs {
    pub scale: f32,
    pub precision: AttentionPrecision,
    pub heads: Option<Heads>,
}

impl AttentionAttrs {
    pub fn to_node(self, name: &str, inputs: Vec<String>, output: String) -> NodeProto {
        let mut attrs = vec![float_attr("scale", self.scale)];
        match self.precision {
            AttentionPrecision::F32 => {}
            AttentionPrecision::Bf16 => attrs.push(string_attr("precision", b"bf16")),
            AttentionPrecision::BinnedKeys => attrs.push(string_attr("precision", b"binned_keys")),
        }
        if let Some(h) = self.heads {
            attrs.push(int_attr("heads", h.heads as i64));
            attrs.push(int_attr("head_dim", h.head_dim as i64));
            attrs.push(int_attr("value_dim", h.value_dim as i64));
            attrs.push(ints_attr("offsets", h.offsets.iter().map(|&o| o as i64).collect()));
        }
        super::node(ATTENTION, name, inputs, output, attrs)
    }

    pub fn from_node(n: &NodeProto) -> Result<Self, String> {
        let precision = match attr_s(n, "precision") {
            None | Some(b"f32") => AttentionPrecision::F32,
            Some(b"bf16") => AttentionPrecision::Bf16,
            Some(b"binned_keys") => AttentionPrecision::BinnedKeys,
            Some(other) => {
                return Err(format!(
                    "unknown attention precision {:?}",
                    String::from_utf8_lossy(other)
                ))
            }
        };
        let heads = match (
            attr_i(n, "heads"),
            attr_i(n, "head_dim"),
            attr_i(n, "value_dim"),
            attr(n, "offsets"),
        ) {
            (Some(h), Some(d), Some(dv), Some(o))
                if h > 0
                    && d > 0
                    && dv > 0
                    && o.ints.len() == 3
                    && o.ints.iter().all(|&x| x >= 0) =>
            {
                Some(Heads {
                    heads: h as usize,
                    head_dim: d as usize,
                    value_dim: dv as usize,
                    offsets: [o.ints[0] as usize, o.ints[1] as usize, o.ints[2] as usize],
                })
            }
            (None, None, None, None) => None,
            _ => return Err("incomplete interleaved-heads attributes".into()),
        };
        Ok(AttentionAttrs { scale: attr_f(n, "scale").unwrap_or(1.0), precision, heads })
    }
}

fn build(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = AttentionAttrs::from_node(node).map_err(|e| bad_node(node, e))?;
    let kernel = Attention::new(attrs.precision, family(node)?).map_err(|e| bad_node(node, e))?;
    Ok((
        tract_hir::ops::expandable::expand(AttentionSpec {
            scale: attrs.scale,
            kernel,
            heads: attrs.heads,
        }),
        vec![],
    ))
}

#[derive(Debug, Clone)]
struct AttentionSpec {
    scale: f32,
    kernel: Attention,
    /// Set when the inputs are [n, t, W] tensors holding the heads side by side.
    heads: Option<Heads>,
}

impl Heads {
    fn shape_and_layout(
        &self,
        q: &[usize],
        k: &[usize],
        v: &[usize],
    ) -> Option<(AttentionShape, AttentionLayout, Vec<usize>)> {
        let ([n, tq, wq], [nk, tk, wk], [nv, tv, wv]) = (q, k, v) else { return None };
        let (h, d, dv) = (self.heads, self.head_dim, self.value_dim);
        let [oq, ok, ov] = self.offsets;
        if n != nk
            || n != nv
            || tk != tv
            || oq + h * d > *wq
            || ok + h * d > *wk
            || ov + h * dv > *wv
        {
            return None;
        }
        let shape = AttentionShape { batch: n * h, n: *tq, dk: d, m: *tk, dv };
        let layout =
            AttentionLayout::interleaved_heads(&shape, h, *tq, *tk, [*wq, *wk, *wv], self.offsets);
        Some((shape, layout, vec![*n, *tq, h, dv]))
    }
}

/// (batch dims, n, dk, m, dv) when the three shapes form a plain batched attention.
fn attention_shape(a: &[usize], b: &[usize], v: &[usize]) -> Option<AttentionShape> {
    let r = a.len();
    if r < 2 || b.len() != r || v.len() != r || a[..r - 2] != b[..r - 2] || a[..r - 2] != v[..r - 2]
    {
        return None;
    }
    let (n, dk, m, dv) = (a[r - 2], a[r - 1], b[r - 1], v[r - 1]);
    (b[r - 2] == dk && v[r - 2] == m).then(|| AttentionShape {
        batch: a[..r - 2].iter().product(),
        n,
        dk,
        m,
        dv,
    })
}

impl Expansion for AttentionSpec {
    fn name(&self) -> StaticName {
        ATTENTION.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        check_input_arity(inputs, 3)?;
        check_output_arity(outputs, 1)?;
        for i in inputs {
            s.equals(&i.datum_type, f32::datum_type())?;
        }
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        if let Some(h) = self.heads {
            return s.given(&inputs[0].shape, move |s, q| {
                let out: Vec<TDim> =
                    vec![q[0].clone(), q[1].clone(), h.heads.to_dim(), h.value_dim.to_dim()];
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

    fn wire(
        &self,
        prefix: &str,
        model: &mut TypedModel,
        inputs: &[OutletId],
    ) -> TractResult<TVec<OutletId>> {
        let concrete = |m: &TypedModel, o: OutletId| {
            m.outlet_fact(o).ok().and_then(|f| f.shape.as_concrete().map(|s| s.to_vec()))
        };
        let (a, b, v) =
            (concrete(model, inputs[0]), concrete(model, inputs[1]), concrete(model, inputs[2]));
        let (Some(a), Some(b), Some(v)) = (a, b, v) else {
            bail!("{prefix}: fused attention needs fixed shapes")
        };
        let (shape, layout, out) = match self.heads {
            Some(h) => h
                .shape_and_layout(&a, &b, &v)
                .with_context(|| format!("{prefix}: shapes {a:?} {b:?} {v:?} do not hold {h:?}"))?,
            None => {
                let shape = attention_shape(&a, &b, &v).with_context(|| {
                    format!("{prefix}: shapes {a:?} {b:?} {v:?} are not a batched attention")
                })?;
                let mut out = a.clone();
                if let Some(last) = out.last_mut() {
                    *last = shape.dv;
                }
                (shape, AttentionLayout::dense(&shape), out)
            }
        };
        model.wire_node(
            prefix,
            FusedAttention {
                shape,
                layout,
                scale: self.scale,
                kernel: self.kernel,
                out_shape: out,
            },
            inputs,
        )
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
        let interleaved =
            if self.layout == AttentionLayout::dense(&self.shape) { "" } else { " heads in place" };
        Ok(vec![format!("{}{interleaved}", self.kernel.kernel_name(&self.shape))])
    }
    op_as_typed_op!();
}

impl EvalOp for FusedAttention {
    op_out_of_plan!();
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 3, "{ATTENTION} takes three inputs, got {}", inputs.len());
        eval_on_kernel(&inputs, &self.out_shape, |x, y, threads| {
            self.kernel.run_strided(
                self.shape,
                &self.layout,
                self.scale,
                x[0],
                x[1],
                x[2],
                y,
                threads,
            )
        })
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
