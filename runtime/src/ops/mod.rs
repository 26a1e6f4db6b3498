//! This project's ops as tract sees them, one module per op family. Each op has typed
//! attributes: `to_node` is how a rewrite rule writes the node, `from_node` how the op's builder
//! reads it back, and the few fusions later rules add to a node are functions here too; no
//! attribute name appears outside this module. Every node also names the kernel family it runs
//! on ([`family`]), set once per session, so no setting lives in a global.

mod attention;
pub(crate) mod common;
mod float_conv;
pub(crate) mod int8;
mod norm;
mod pointwise;
mod pool;
pub(crate) mod resize;

use edge_depth_kernels::Isa;
use tract_hir::internal::*;
use tract_onnx::pb::{ModelProto, NodeProto};

use crate::graph::proto::string_attr;

pub(crate) use attention::{AttentionAttrs, Heads};
pub(crate) use float_conv::FloatConvAttrs;
pub(crate) use int8::{
    ActivationAttrs, Int8ConvAttrs, Int8MatMulAttrs, QuantDequantAttrs, WeightAttrs, WeightCodes,
};
pub(crate) use norm::{GctAttrs, GroupNormAttrs, LayerNormAttrs};
pub(crate) use pointwise::PointwiseAttrs;
pub(crate) use pool::MaxPoolAttrs;
pub(crate) use resize::{ResizeAttrs, ResizeTarget};

/// The ONNX domain of our ops.
pub const DOMAIN: &str = "edge_depth";

pub const INT8_CONV: &str = "EdgeDepthInt8Conv";
pub const INT8_MATMUL: &str = "EdgeDepthInt8MatMul";
/// A `DequantizeLinear(QuantizeLinear(x))` pair left after the products were lowered.
pub const QUANT_DEQUANT: &str = "EdgeDepthQuantDequant";
pub const ATTENTION: &str = "EdgeDepthAttention";
pub const RESIZE: &str = "EdgeDepthResizeBilinear";
pub const GROUP_NORM: &str = "EdgeDepthGroupNorm";
pub const LAYER_NORM: &str = "EdgeDepthLayerNorm";
pub const POINTWISE: &str = "EdgeDepthPointwiseConv";
pub const FLOAT_CONV: &str = "EdgeDepthFloatConv";
pub const GCT: &str = "EdgeDepthGct";
pub const MAX_POOL: &str = "EdgeDepthMaxPool";

/// Adds every op of ours to an ONNX framework instance.
pub fn register(onnx: &mut tract_onnx::Onnx) {
    int8::register(onnx);
    attention::register(onnx);
    resize::register(onnx);
    norm::register(onnx);
    pool::register(onnx);
    pointwise::register(onnx);
    float_conv::register(onnx);
}

/// A node of ours, of type `op`.
pub(crate) fn is_ours(n: &NodeProto, op: &str) -> bool {
    n.domain == DOMAIN && n.op_type == op
}

/// A node of ours named `name`, of type `op`.
pub(crate) fn node(
    op: &str,
    name: &str,
    input: Vec<String>,
    output: String,
    attribute: Vec<tract_onnx::pb::AttributeProto>,
) -> NodeProto {
    NodeProto {
        name: name.into(),
        op_type: op.into(),
        domain: DOMAIN.into(),
        input,
        output: vec![output],
        attribute,
        ..Default::default()
    }
}

/// The attribute of each of our nodes that names the kernel family it runs on.
const KERNELS_ATTR: &str = "kernels";

/// Names `isa` in every node of our domain: the op builders read it there, so one session's
/// family cannot leak into another's (tract's op builders are plain functions).
pub(crate) fn stamp_family(model: &mut ModelProto, isa: Isa) {
    let Some(g) = model.graph.as_mut() else { return };
    for n in g.node.iter_mut().filter(|n| n.domain == DOMAIN) {
        n.attribute.retain(|a| a.name != KERNELS_ATTR);
        n.attribute.push(string_attr(KERNELS_ATTR, isa.name().as_bytes()));
    }
}

/// `model` with every node of our domain naming `isa`: itself when they all do already (the
/// passes' own copies), a stamped copy otherwise (a file that carries our ops itself).
pub(crate) fn with_family(model: &ModelProto, isa: Isa) -> std::borrow::Cow<'_, ModelProto> {
    let named = |n: &NodeProto| {
        n.attribute.iter().any(|a| a.name == KERNELS_ATTR && a.s == isa.name().as_bytes())
    };
    let nodes = model.graph.iter().flat_map(|g| g.node.iter());
    if nodes.filter(|n| n.domain == DOMAIN).all(named) {
        return std::borrow::Cow::Borrowed(model);
    }
    let mut copy = model.clone();
    stamp_family(&mut copy, isa);
    std::borrow::Cow::Owned(copy)
}

/// The kernel family `node` names (see [`stamp_family`]).
pub(crate) fn family(node: &NodeProto) -> TractResult<Isa> {
    let a = node.attribute.iter().find(|a| a.name == KERNELS_ATTR);
    let name = a.map(|a| String::from_utf8_lossy(&a.s).into_owned());
    let name = name.ok_or_else(|| {
        format_err!("{}: no {KERNELS_ATTR} attribute naming its kernel family", node.name)
    })?;
    Isa::by_name(&name).map_err(|e| format_err!("{}: {e}", node.name))
}

/// A `from_node` error as tract's builders report it: the node's name first.
pub(crate) fn bad_node(n: &NodeProto, why: impl std::fmt::Display) -> TractError {
    format_err!("{}: {why}", n.name)
}
