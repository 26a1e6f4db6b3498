//! `EdgeDepthMaxPool`: a 2-D `MaxPool` without dilation, ceil rounding or indices, on our kernel.

use edge_depth_kernels::pool::MaxPool2d;
use edge_depth_kernels::Isa;
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::NodeProto;

use super::common::{fixed_shape, OneInputKernel, OneInputOp};
use super::{bad_node, family, MAX_POOL};
use crate::graph::proto::{attr_ints, ints_attr};

pub(crate) fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(MAX_POOL, build);
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct MaxPoolAttrs {
    pub kernel: [usize; 2],
    pub strides: [usize; 2],
    /// top, left, bottom, right.
    pub pads: [usize; 4],
}

impl MaxPoolAttrs {
    pub fn to_node(self, name: &str, input: String, output: String) -> NodeProto {
        let v = |x: &[usize]| x.iter().map(|&d| d as i64).collect();
        let attrs = vec![
            ints_attr("kernel_shape", v(&self.kernel)),
            ints_attr("strides", v(&self.strides)),
            ints_attr("pads", v(&self.pads)),
        ];
        super::node(MAX_POOL, name, vec![input], output, attrs)
    }

    pub fn from_node(n: &NodeProto) -> Result<Self, String> {
        let ints = |name: &str| attr_ints(n, name).ok_or(format!("no {name}"));
        let (k, s, p) = (ints("kernel_shape")?, ints("strides")?, ints("pads")?);
        if k.len() != 2
            || s.len() != 2
            || p.len() != 4
            || k.iter().chain(&s).chain(&p).any(|&v| v < 0)
        {
            return Err(
                "a 2-d pool needs 2 kernel dims, 2 strides and 4 pads, none negative".into()
            );
        }
        let u = |v: i64| v as usize;
        Ok(MaxPoolAttrs {
            kernel: [u(k[0]), u(k[1])],
            strides: [u(s[0]), u(s[1])],
            pads: [u(p[0]), u(p[1]), u(p[2]), u(p[3])],
        })
    }
}

fn build(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = MaxPoolAttrs::from_node(node).map_err(|e| bad_node(node, e))?;
    Ok((tract_hir::ops::expandable::expand(MaxPoolSpec { attrs, isa: family(node)? }), vec![]))
}

#[derive(Debug, Clone)]
struct MaxPoolSpec {
    attrs: MaxPoolAttrs,
    isa: Isa,
}

impl MaxPoolSpec {
    fn kernel_for(&self, shape: &[usize]) -> TractResult<MaxPool2d> {
        let [n, c, h, w] = shape[..] else { bail!("max pool input {shape:?} is not NCHW") };
        let a = &self.attrs;
        MaxPool2d::new(n * c, (h, w), a.kernel, a.strides, a.pads, self.isa)
            .map_err(|e| format_err!("{e}"))
    }
}

impl Expansion for MaxPoolSpec {
    fn name(&self) -> StaticName {
        MAX_POOL.into()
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
        s.given(&inputs[0].shape, move |s, shape| {
            let dims: Option<Vec<usize>> = shape.iter().map(|d| d.to_usize().ok()).collect();
            let Some(dims) = dims else { return Ok(()) };
            let (oh, ow) = self.kernel_for(&dims)?.output;
            s.equals(
                &outputs[0].shape,
                ShapeFactoid::from(vec![
                    dims[0].to_dim(),
                    dims[1].to_dim(),
                    oh.to_dim(),
                    ow.to_dim(),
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
        let shape = fixed_shape(model, prefix, inputs[0], "max pool")?;
        let kernel = self.kernel_for(&shape).with_context(|| prefix.to_string())?;
        let out_shape = vec![shape[0], shape[1], kernel.output.0, kernel.output.1];
        model.wire_node(prefix, OneInputOp::new(kernel, out_shape), inputs)
    }
}

impl OneInputKernel for MaxPool2d {
    const OP: &'static str = MAX_POOL;
    fn label(&self) -> String {
        let [kh, kw] = self.kernel;
        format!("max_pool_f32_{kh}x{kw}")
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
