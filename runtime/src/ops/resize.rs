//! `EdgeDepthResizeBilinear`: ONNX `Resize` in linear mode with constant sizes or scales, on
//! the separable bilinear kernel; the same attributes (prefixed) describe a resize folded into
//! the int8 convolution it feeds.

use edge_depth_kernels::resize::{Bilinear, CoordinateMode};
use edge_depth_kernels::Isa;
use tract_hir::internal::*;
use tract_onnx::model::ParsingContext;
use tract_onnx::pb::{AttributeProto, NodeProto};

use super::common::{fixed_shape, OneInputKernel, OneInputOp};
use super::{bad_node, family, RESIZE};
use crate::graph::proto::{attr, floats_attr, ints_attr, string_attr};

pub(crate) fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(RESIZE, build);
}

/// What the output size is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ResizeTarget {
    /// (height, width).
    Sizes(usize, usize),
    /// (height, width) factors.
    Scales(f32, f32),
}

/// A bilinear resize's attributes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ResizeAttrs {
    pub mode: CoordinateMode,
    pub target: ResizeTarget,
}

impl ResizeAttrs {
    pub fn to_node(self, name: &str, input: String, output: String) -> NodeProto {
        super::node(RESIZE, name, vec![input], output, self.to_attributes(""))
    }

    /// The attributes, each name prefixed by `prefix` (empty on the resize's own node).
    pub fn to_attributes(self, prefix: &str) -> Vec<AttributeProto> {
        let mode: &[u8] = match self.mode {
            CoordinateMode::HalfPixel => b"half_pixel",
            CoordinateMode::AlignCorners => b"align_corners",
        };
        let target = match self.target {
            ResizeTarget::Sizes(h, w) => {
                ints_attr(&format!("{prefix}sizes"), vec![1, 1, h as i64, w as i64])
            }
            ResizeTarget::Scales(h, w) => {
                floats_attr(&format!("{prefix}scales"), vec![1.0, 1.0, h, w])
            }
        };
        vec![string_attr(&format!("{prefix}mode"), mode), target]
    }

    /// The resize described by `node`'s attributes whose names start with `prefix`, if any.
    pub fn from_attributes(node: &NodeProto, prefix: &str) -> Result<Option<Self>, String> {
        let get = |n: &str| attr(node, &format!("{prefix}{n}"));
        let Some(mode) = get("mode") else { return Ok(None) };
        let mode = match mode.s.as_slice() {
            b"align_corners" => CoordinateMode::AlignCorners,
            b"half_pixel" => CoordinateMode::HalfPixel,
            other => {
                return Err(format!("unknown {prefix}mode {:?}", String::from_utf8_lossy(other)))
            }
        };
        let target = match (get("sizes"), get("scales")) {
            (Some(s), _) if s.ints.len() == 4 && s.ints.iter().all(|&d| d > 0) => {
                ResizeTarget::Sizes(s.ints[2] as usize, s.ints[3] as usize)
            }
            (None, Some(s)) if s.floats.len() == 4 && s.floats[2] > 0.0 && s.floats[3] > 0.0 => {
                ResizeTarget::Scales(s.floats[2], s.floats[3])
            }
            _ => return Err(format!("no 4-d positive {prefix}sizes or {prefix}scales")),
        };
        Ok(Some(ResizeAttrs { mode, target }))
    }

    /// Output (height, width) for an input of h x w.
    pub fn output(&self, h: usize, w: usize) -> (usize, usize) {
        match self.target {
            ResizeTarget::Sizes(oh, ow) => (oh, ow),
            ResizeTarget::Scales(sh, sw) => {
                ((h as f32 * sh).floor() as usize, (w as f32 * sw).floor() as usize)
            }
        }
    }

    /// The kernel for `planes` planes of h x w on `isa`.
    pub fn kernel(&self, planes: usize, h: usize, w: usize, isa: Isa) -> TractResult<Bilinear> {
        Bilinear::new(planes, (h, w), self.output(h, w), self.mode, isa)
            .map_err(|e| format_err!("{e}"))
    }
}

fn build(
    _ctx: &ParsingContext,
    node: &NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let attrs = ResizeAttrs::from_attributes(node, "")
        .map_err(|e| bad_node(node, e))?
        .ok_or_else(|| bad_node(node, "no mode attribute"))?;
    Ok((tract_hir::ops::expandable::expand(ResizeSpec { attrs, isa: family(node)? }), vec![]))
}

#[derive(Debug, Clone)]
struct ResizeSpec {
    attrs: ResizeAttrs,
    isa: Isa,
}

impl Expansion for ResizeSpec {
    fn name(&self) -> StaticName {
        RESIZE.into()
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
            let (Ok(h), Ok(w)) = (shape[2].to_usize(), shape[3].to_usize()) else { return Ok(()) };
            let (oh, ow) = self.attrs.output(h, w);
            s.equals(
                &outputs[0].shape,
                ShapeFactoid::from(vec![
                    shape[0].clone(),
                    shape[1].clone(),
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
        let shape = fixed_shape(model, prefix, inputs[0], "resize")?;
        let (oh, ow) = self.attrs.output(shape[2], shape[3]);
        let kernel = self
            .attrs
            .kernel(shape[0] * shape[1], shape[2], shape[3], self.isa)
            .with_context(|| prefix.to_string())?;
        model.wire_node(prefix, OneInputOp::new(kernel, vec![shape[0], shape[1], oh, ow]), inputs)
    }
}

impl OneInputKernel for Bilinear {
    const OP: &'static str = RESIZE;
    fn label(&self) -> String {
        self.name().into()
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
