//! `EdgeDepthPointwiseConv`: a float 1x1 convolution to a few channels (+ Relu), a depth head's
//! last layer: x [n, ci, h, w], constant weights [co, ci, 1, 1] and bias [co].

use edge_depth_kernels::pointwise::Pointwise;
use edge_depth_kernels::Isa;
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::NodeProto;

use super::common::{constant_input, fixed_shape, OneInputKernel, OneInputOp};
use super::{family, POINTWISE};
use crate::graph::proto::{attr_i, int_attr};

pub(crate) fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(POINTWISE, build);
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PointwiseAttrs {
    pub relu: bool,
}

impl PointwiseAttrs {
    /// Inputs x, weight[, bias].
    pub fn to_node(self, name: &str, inputs: Vec<String>, output: String) -> NodeProto {
        super::node(POINTWISE, name, inputs, output, vec![int_attr("relu", self.relu as i64)])
    }

    pub fn from_node(n: &NodeProto) -> Self {
        PointwiseAttrs { relu: attr_i(n, "relu").is_some_and(|r| r != 0) }
    }
}

fn build(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    Ok((
        tract_hir::ops::expandable::expand(PointwiseSpec {
            attrs: PointwiseAttrs::from_node(node),
            isa: family(node)?,
        }),
        vec![],
    ))
}

#[derive(Debug, Clone)]
struct PointwiseSpec {
    attrs: PointwiseAttrs,
    isa: Isa,
}

impl Expansion for PointwiseSpec {
    fn name(&self) -> StaticName {
        POINTWISE.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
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

    fn wire(
        &self,
        prefix: &str,
        model: &mut TypedModel,
        inputs: &[OutletId],
    ) -> TractResult<TVec<OutletId>> {
        let shape = fixed_shape(model, prefix, inputs[0], "pointwise conv")?;
        let (wshape, weights) = constant_input(model, prefix, inputs, 1)?;
        let bias = if inputs.len() == 3 {
            Some(constant_input(model, prefix, inputs, 2)?.1)
        } else {
            None
        };
        let [n, ci, h, w] = shape[..] else { bail!("{prefix}: input {shape:?} is not NCHW") };
        ensure!(
            wshape.len() == 4 && wshape[1] == ci,
            "{prefix}: weights {wshape:?} for {ci} input channels"
        );
        let kernel = Pointwise::new(ci, wshape[0], weights, bias, self.attrs.relu, self.isa)
            .map_err(|e| format_err!("{prefix}: {e}"))?;
        let out_shape = vec![n, wshape[0], h, w];
        model.wire_node(prefix, OneInputOp::new(kernel, out_shape), &inputs[..1])
    }
}

impl OneInputKernel for Pointwise {
    const OP: &'static str = POINTWISE;
    fn label(&self) -> String {
        let relu = if self.relu { "_relu" } else { "" };
        format!("pointwise_conv_f32_{}x{}{relu}", self.out_channels, self.in_channels)
    }
    fn run_into(
        &self,
        x: &[f32],
        out_shape: &[usize],
        y: &mut [f32],
        threads: usize,
    ) -> edge_depth_kernels::Result<()> {
        self.run(x, out_shape[0], out_shape[2] * out_shape[3], y, threads)
    }
}
