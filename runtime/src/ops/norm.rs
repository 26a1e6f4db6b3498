//! The normalisations: `EdgeDepthGroupNorm` (GroupNorm as exported, + affine, optional
//! residual and Relu), `EdgeDepthLayerNorm` (over the last axis) and `EdgeDepthGct` (the gated
//! channel transformation of MonoFormer's fusion blocks). Scale and shift are constant inputs,
//! read once when the op is wired.

use edge_depth_kernels::norm::{Gct, GroupNorm, LayerNorm};
use edge_depth_kernels::Isa;
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::NodeProto;

use super::common::{constant_input, eval_on_kernel, fixed_shape};
use super::{bad_node, family, GCT, GROUP_NORM, LAYER_NORM};
use crate::graph::proto::{attr_f, attr_i, float_attr, int_attr};

pub(crate) fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(GROUP_NORM, build_group_norm);
    onnx.op_register.insert(LAYER_NORM, build_layer_norm);
    onnx.op_register.insert(GCT, build_gct);
}

/// GroupNorm: inputs x, gamma, beta[, residual added before the Relu].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct GroupNormAttrs {
    pub groups: usize,
    pub epsilon: f32,
    pub relu: bool,
}

impl GroupNormAttrs {
    pub fn to_node(self, name: &str, inputs: Vec<String>, output: String) -> NodeProto {
        let attrs = vec![
            int_attr("groups", self.groups as i64),
            float_attr("epsilon", self.epsilon),
            int_attr("relu", self.relu as i64),
        ];
        super::node(GROUP_NORM, name, inputs, output, attrs)
    }

    pub fn from_node(n: &NodeProto) -> Result<Self, String> {
        let groups =
            attr_i(n, "groups").filter(|&g| g > 0).ok_or("no positive groups attribute")? as usize;
        Ok(GroupNormAttrs {
            groups,
            epsilon: attr_f(n, "epsilon").unwrap_or(1e-5),
            relu: attr_i(n, "relu") == Some(1),
        })
    }
}

/// LayerNorm over the last axis: inputs x, gamma[, beta].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LayerNormAttrs {
    pub epsilon: f32,
}

impl LayerNormAttrs {
    pub fn to_node(self, name: &str, inputs: Vec<String>, output: String) -> NodeProto {
        super::node(LAYER_NORM, name, inputs, output, vec![float_attr("epsilon", self.epsilon)])
    }

    pub fn from_node(n: &NodeProto) -> Self {
        LayerNormAttrs { epsilon: attr_f(n, "epsilon").unwrap_or(1e-5) }
    }
}

/// The gated channel transformation: inputs x, alpha, gamma, beta.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct GctAttrs {
    pub epsilon: f32,
    pub epsilon_mean: f32,
}

impl GctAttrs {
    pub fn to_node(self, name: &str, inputs: Vec<String>, output: String) -> NodeProto {
        super::node(
            GCT,
            name,
            inputs,
            output,
            vec![
                float_attr("epsilon", self.epsilon),
                float_attr("epsilon_mean", self.epsilon_mean),
            ],
        )
    }

    pub fn from_node(n: &NodeProto) -> Result<Self, String> {
        let epsilon_mean = attr_f(n, "epsilon_mean").ok_or("no epsilon_mean")?;
        Ok(GctAttrs { epsilon: attr_f(n, "epsilon").unwrap_or(1e-5), epsilon_mean })
    }
}

fn build_group_norm(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = GroupNormAttrs::from_node(node).map_err(|e| bad_node(node, e))?;
    Ok((
        tract_hir::ops::expandable::expand(NormSpec {
            kind: NormKind::Group(attrs),
            isa: family(node)?,
        }),
        vec![],
    ))
}

fn build_layer_norm(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    Ok((
        tract_hir::ops::expandable::expand(NormSpec {
            kind: NormKind::Layer(LayerNormAttrs::from_node(node)),
            isa: family(node)?,
        }),
        vec![],
    ))
}

fn build_gct(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = GctAttrs::from_node(node).map_err(|e| bad_node(node, e))?;
    Ok((
        tract_hir::ops::expandable::expand(NormSpec {
            kind: NormKind::Gct(attrs),
            isa: family(node)?,
        }),
        vec![],
    ))
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum NormKind {
    Group(GroupNormAttrs),
    Layer(LayerNormAttrs),
    Gct(GctAttrs),
}

#[derive(Debug, Clone)]
struct NormSpec {
    kind: NormKind,
    isa: Isa,
}

impl Expansion for NormSpec {
    fn name(&self) -> StaticName {
        match self.kind {
            NormKind::Group(_) => GROUP_NORM.into(),
            NormKind::Layer(_) => LAYER_NORM.into(),
            NormKind::Gct(_) => GCT.into(),
        }
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        // x, scale[, shift[, residual (group norm)]]; gct: x, alpha, gamma, beta.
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

    fn wire(
        &self,
        prefix: &str,
        model: &mut TypedModel,
        inputs: &[OutletId],
    ) -> TractResult<TVec<OutletId>> {
        let shape = fixed_shape(model, prefix, inputs[0], "normalisation")?;
        let e = |e: edge_depth_kernels::KernelError| format_err!("{prefix}: {e}");
        if let NormKind::Gct(a) = self.kind {
            ensure!(inputs.len() == 4, "{prefix}: gct takes x, alpha, gamma and beta");
            let [n, c, ref spatial @ ..] = shape[..] else {
                bail!("{prefix}: gct input {shape:?} has no channel axis")
            };
            let param = |i: usize| constant_input(model, prefix, inputs, i).map(|(_, v)| v);
            let k = Gct::new(
                n,
                c,
                spatial.iter().product(),
                a.epsilon,
                a.epsilon_mean,
                param(1)?,
                param(2)?,
                param(3)?,
                self.isa,
            )
            .map_err(e)?;
            return model.wire_node(
                prefix,
                FusedNorm {
                    kernel: NormKernel::Gct(std::sync::Arc::new(k)),
                    shape,
                    residual: false,
                },
                &inputs[..1],
            );
        }
        let gamma = constant_input(model, prefix, inputs, 1)?.1;
        let beta = if inputs.len() >= 3 {
            constant_input(model, prefix, inputs, 2)?.1
        } else {
            vec![0.0; gamma.len()]
        };
        let mut wired: Vec<OutletId> = vec![inputs[0]];
        if inputs.len() == 4 {
            ensure!(
                matches!(self.kind, NormKind::Group(_)),
                "{prefix}: only group norm takes a residual"
            );
            let r = model.outlet_fact(inputs[3])?.shape.as_concrete().map(|s| s.to_vec());
            ensure!(
                r.as_deref() == Some(&shape[..]),
                "{prefix}: residual {r:?} does not match the input {shape:?}"
            );
            wired.push(inputs[3]);
        }
        let kernel = match self.kind {
            NormKind::Group(a) => {
                let [n, c, ref spatial @ ..] = shape[..] else {
                    bail!("{prefix}: group norm input {shape:?} has no channel axis")
                };
                NormKernel::Group(std::sync::Arc::new(
                    GroupNorm::new(
                        n,
                        c,
                        spatial.iter().product(),
                        a.groups,
                        a.epsilon,
                        gamma,
                        beta,
                        a.relu,
                        self.isa,
                    )
                    .map_err(e)?,
                ))
            }
            NormKind::Layer(a) => {
                let cols =
                    *shape.last().with_context(|| format!("{prefix}: layer norm of a scalar"))?;
                NormKernel::Layer(std::sync::Arc::new(
                    LayerNorm::new(cols, a.epsilon, gamma, beta, self.isa).map_err(e)?,
                ))
            }
            NormKind::Gct(_) => bail!("{prefix}: gct is wired above"),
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
        ensure!(
            !inputs.is_empty() && inputs.len() <= 2,
            "{} takes one or two inputs, got {}",
            self.name(),
            inputs.len()
        );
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
