//! `EdgeDepthFloatConv`: a float convolution with stride and dilation 1 (+ Relu) on our FMA
//! tiles: x [n, ci, h, w], constant weights [co, ci, kh, kw] and bias [co].

use edge_depth_kernels::{Conv2dGeometry, FloatConv, Isa};
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::NodeProto;

use super::common::{constant_input, fixed_shape, OneInputKernel, OneInputOp};
use super::{bad_node, family, FLOAT_CONV};
use crate::graph::proto::{attr_i, attr_ints, int_attr, ints_attr};

pub(crate) fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(FLOAT_CONV, build);
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct FloatConvAttrs {
    /// top, left, bottom, right.
    pub pads: [usize; 4],
    pub relu: bool,
    /// Products in f16 (`FloatConv::with_f16`).
    pub half: bool,
}

impl FloatConvAttrs {
    /// Inputs x, weight[, bias].
    pub fn to_node(self, name: &str, inputs: Vec<String>, output: String) -> NodeProto {
        let pads = self.pads.iter().map(|&p| p as i64).collect();
        let mut attrs = vec![ints_attr("pads", pads), int_attr("relu", self.relu as i64)];
        if self.half {
            attrs.push(int_attr("f16", 1));
        }
        super::node(FLOAT_CONV, name, inputs, output, attrs)
    }

    pub fn from_node(n: &NodeProto) -> Result<Self, String> {
        let p = attr_ints(n, "pads").ok_or("no pads")?;
        if p.len() != 4 || p.iter().any(|&v| v < 0) {
            return Err("a 2-d convolution needs 4 pads, none negative".into());
        }
        let u = |v: i64| v as usize;
        Ok(FloatConvAttrs {
            pads: [u(p[0]), u(p[1]), u(p[2]), u(p[3])],
            relu: attr_i(n, "relu").is_some_and(|r| r != 0),
            half: attr_i(n, "f16").is_some_and(|r| r != 0),
        })
    }
}

fn build(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = FloatConvAttrs::from_node(node).map_err(|e| bad_node(node, e))?;
    Ok((tract_hir::ops::expandable::expand(FloatConvSpec { attrs, isa: family(node)? }), vec![]))
}

#[derive(Debug, Clone)]
struct FloatConvSpec {
    attrs: FloatConvAttrs,
    isa: Isa,
}

impl Expansion for FloatConvSpec {
    fn name(&self) -> StaticName {
        FLOAT_CONV.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        if inputs.len() < 2 || inputs.len() > 3 {
            bail!("{FLOAT_CONV} takes 2 or 3 inputs, got {}", inputs.len());
        }
        check_output_arity(outputs, 1)?;
        for i in inputs {
            s.equals(&i.datum_type, f32::datum_type())?;
        }
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].rank, 4)?;
        s.equals(&inputs[1].rank, 4)?;
        let [pt, pl, pb, pr] = self.attrs.pads.map(|p| p as i64);
        s.given_2(&inputs[0].shape, &inputs[1].shape, move |s, x, w| {
            // Stride 1: out = in + pads - (kernel - 1).
            let out: Vec<TDim> = vec![
                x[0].clone(),
                w[0].clone(),
                x[2].clone() + pt + pb - w[2].clone() + 1,
                x[3].clone() + pl + pr - w[3].clone() + 1,
            ];
            s.equals(&outputs[0].shape, ShapeFactoid::from(out))
        })
    }

    fn wire(
        &self,
        prefix: &str,
        model: &mut TypedModel,
        inputs: &[OutletId],
    ) -> TractResult<TVec<OutletId>> {
        let shape = fixed_shape(model, prefix, inputs[0], "float conv")?;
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
        let geometry = Conv2dGeometry {
            in_channels: ci,
            out_channels: wshape[0],
            height: h,
            width: w,
            kernel: [wshape[2], wshape[3]],
            stride: [1, 1],
            dilation: [1, 1],
            pads: self.attrs.pads,
        };
        let kernel = FloatConv::new(geometry, &weights, bias.as_deref(), self.attrs.relu, self.isa)
            .and_then(|k| if self.attrs.half { k.with_f16() } else { Ok(k) })
            .map_err(|e| format_err!("{prefix}: {e}"))?;
        let (oh, ow) = kernel.output_hw();
        let out_shape = vec![n, wshape[0], oh, ow];
        model.wire_node(prefix, OneInputOp::new(kernel, out_shape), &inputs[..1])
    }
}

impl OneInputKernel for FloatConv {
    const OP: &'static str = FLOAT_CONV;
    fn label(&self) -> String {
        self.kernel_name()
    }
    fn run_into(
        &self,
        x: &[f32],
        out_shape: &[usize],
        y: &mut [f32],
        threads: usize,
    ) -> edge_depth_kernels::Result<()> {
        self.run(x, out_shape[0], y, threads)
    }
}
