//! The graph-rewrite layer: every pass edge-depth makes over an ONNX graph before tract builds
//! it. `proto` (attribute and tensor helpers), `index` (who writes and reads each value, the
//! splice), `rewrite` (the rule trait and the one claiming mechanism), `rules` (one file per
//! rule, each with its own small-graph tests) and `pipeline` (the stages, in order). The ops
//! the rules write live in `crate::ops`.

pub(crate) mod index;
pub(crate) mod pipeline;
pub(crate) mod proto;
pub(crate) mod rewrite;
pub(crate) mod rules;
#[cfg(test)]
pub(crate) mod testing;
