//! A tract session for one model at one input size: preprocess -> run -> inverse depth.
//!
//! The input shape is fixed at load so tract can optimise the whole graph statically. Threads go
//! through tract-linalg's `multithread-mm` executor (tract runs single-threaded by default).

use std::borrow::Cow;
use std::path::Path;
use std::time::{Duration, Instant};

use image::RgbImage;
use tract_onnx::pb::ModelProto;
use tract_onnx::prelude::*;

use crate::fused::FuseReport;
use crate::half::F16Path;
use crate::model::{load_model, LoadedModel};
use crate::postprocess::DepthMap;
use crate::preprocess::Preprocess;
use crate::quantized::{Int8Path, Isa, LowerReport};
use crate::{Error, Result};

#[derive(Debug, Clone)]
pub struct SessionOptions {
    /// Worker threads for matrix products; 1 = tract's single-threaded default.
    pub threads: usize,
    /// (width, height) for models whose input size is symbolic; must match a fixed one.
    pub size: Option<(usize, usize)>,
    /// How quantized (QDQ) layers run: integer kernels or tract's float path.
    pub int8: Int8Path,
    /// Run attention and bilinear resize as fused ops (off: tract's own ops, for comparison).
    pub fuse: bool,
    /// Whether fp16 files compute in f16 (FEAT_FP16 cores) or f32.
    pub f16: F16Path,
    /// Fused attention in f32 or bf16 (auto: bf16 in int8 plans on AMX).
    pub attention: crate::fused::AttentionPath,
    /// The kernel family of every op of ours; None: `EDGE_DEPTH_KERNELS`, else the best here.
    pub kernels: Option<Isa>,
    /// Write the graph handed to tract (prepared, lowered, fused) here as ONNX, for a look at
    /// what the rewrites made of a file (`edge-depth info --write-graph`).
    pub write_graph: Option<std::path::PathBuf>,
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions {
            threads: 1,
            size: None,
            int8: Int8Path::Auto,
            fuse: true,
            f16: F16Path::Auto,
            attention: crate::fused::AttentionPath::Auto,
            kernels: None,
            write_graph: None,
        }
    }
}

type Plan = std::sync::Arc<TypedRunnableModel>;

/// Wall time of one node in a profiled run.
#[derive(Debug, Clone)]
pub struct NodeTiming {
    pub op: String,
    pub node: String,
    /// The compute kernel the node ran on, where the op names one.
    pub kernel: Option<String>,
    pub time: Duration,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct KernelUse {
    pub op: String,
    pub kernel: String,
    pub nodes: usize,
}

/// The kernel an op reports in its info lines: our int8 ops name theirs first, tract's
/// matrix products say `Mult: ... with [kernel]`.
fn kernel_of(op: &dyn tract_onnx::tract_core::ops::Op) -> Option<String> {
    let info = op.info().ok()?;
    let name = op.name();
    if name.starts_with("EdgeDepth") {
        return info.into_iter().next();
    }
    info.iter().find_map(|l| {
        l.strip_prefix("Mult: ")
            .and_then(|m| m.split(" with ").nth(1))
            .map(|k| k.trim_matches(|c| c == '[' || c == ']').to_string())
    })
}

pub struct Session {
    plan: Plan,
    /// This session's own executor, so sessions with different thread counts can coexist.
    executor: tract_linalg::multithread::Executor,
    pub preprocess: Preprocess,
    pub width: usize,
    pub height: usize,
    pub model_name: String,
    pub threads: usize,
    /// How long loading + optimising took.
    pub load_time: Duration,
    /// The quantized layers that run on the integer kernels, and the kernels' ISA.
    pub int8: LowerReport,
    pub int8_isa: Option<Isa>,
    /// The kernel family every op of ours runs on (int8 and float alike).
    pub isa: Isa,
    /// Float subgraphs running as fused ops (attention, resize).
    pub fused: FuseReport,
    /// The graph computes in f16 (input cast to half, output back to f32).
    pub f16: bool,
    /// Why f16 compute was wanted but tract could not build the graph in f16 (f32 then runs).
    pub f16_fallback: Option<String>,
}

/// A tract executor for `threads` (a rayon pool of that size, or tract's single thread).
pub fn executor_for(threads: usize) -> tract_linalg::multithread::Executor {
    use tract_linalg::multithread::Executor;
    if threads > 1 {
        Executor::multithread_with_name(threads, "edge-depth")
    } else {
        Executor::SingleThread
    }
}

/// The graph a session is built from: the caller's (copied by the first rewrite), or its own
/// (rewritten in place, then gone; read from the file again if a fallback needs it).
enum Graph<'a> {
    Borrowed(&'a ModelProto),
    Owned { proto: Option<Box<ModelProto>>, path: std::path::PathBuf },
}

impl<'a> Graph<'a> {
    fn peek(&self) -> Result<&ModelProto> {
        match self {
            Graph::Borrowed(p) => Ok(p),
            Graph::Owned { proto: Some(p), .. } => Ok(&**p),
            Graph::Owned { proto: None, path } => Err(Error::InvalidModel {
                path: path.clone(),
                reason: "internal: the graph was handed on already".into(),
            }),
        }
    }

    /// The graph for a rewrite that returns a new one: borrowed, or taken (reloaded when it
    /// was taken before).
    fn take(&mut self) -> Result<Cow<'a, ModelProto>> {
        match self {
            Graph::Borrowed(p) => Ok(Cow::Borrowed(*p)),
            Graph::Owned { proto, path } => match proto.take() {
                Some(p) => Ok(Cow::Owned(*p)),
                None => Ok(Cow::Owned(load_model(path)?.proto)),
            },
        }
    }

    /// A rewrite that changed nothing returns the graph.
    fn give_back(&mut self, graph: ModelProto) {
        if let Graph::Owned { proto, .. } = self {
            *proto = Some(Box::new(graph));
        }
    }
}

impl Session {
    /// Loads the file and builds its session. The model's graph goes to the rewrites by value
    /// (they rewrite it in place) and is gone once tract has built its plan: on the fp32 hybrid
    /// (641 MB) loading peaked at 2.46 GB with a copy per rewrite stage, 1.86 GB with those
    /// gone but the caller's graph kept ([`Session::new`]), 1.6 GB this way; the int8 hybrid
    /// at 0.50 GB (BENCHMARKS.md). The rare fallback to the unfused graph reads the file again.
    pub fn load(path: &Path, opts: &SessionOptions) -> Result<Self> {
        Self::from_model(load_model(path)?, opts)
    }

    /// [`Session::load`] on a model already loaded from its file (`load_model`), consumed: the
    /// model must be the file at `model.path`, unchanged, since a fallback reads it again.
    pub fn from_model(mut model: LoadedModel, opts: &SessionOptions) -> Result<Self> {
        let proto = std::mem::take(&mut model.proto);
        let graph = Graph::Owned { proto: Some(Box::new(proto)), path: model.path.clone() };
        Self::build(&model, graph, opts)
    }

    /// Builds a session on `model`, which stays as it is (its graph is copied once).
    pub fn new(model: &LoadedModel, opts: &SessionOptions) -> Result<Self> {
        Self::build(model, Graph::Borrowed(&model.proto), opts)
    }

    /// `model` gives the metadata (path, size, normalisation); `graph` the ONNX graph.
    fn build(model: &LoadedModel, mut graph: Graph<'_>, opts: &SessionOptions) -> Result<Self> {
        let started = Instant::now();
        let path = model.path.clone();
        let precision = crate::inspect::precision_of(graph.peek()?);
        let ctx = model.path.display().to_string();
        let (height, width) = match (model.fixed_size(), opts.size) {
            (Some((h, w)), None) => (h, w),
            (Some((h, w)), Some((sw, sh))) if (sw, sh) == (w, h) => (h, w),
            (Some((h, w)), Some((sw, sh))) => {
                return Err(Error::UnsupportedModel {
                    path: model.path.clone(),
                    reason: format!(
                        "the model's input is fixed at {w}x{h}; --size {sw}x{sh} does not match"
                    ),
                })
            }
            (None, Some((w, h))) => (h, w),
            (None, None) => {
                return Err(Error::UnsupportedModel {
                    path: model.path.clone(),
                    reason: "the input height/width are symbolic: give the size (--size WxH)"
                        .into(),
                })
            }
        };
        if width == 0 || height == 0 {
            return Err(Error::UnsupportedModel {
                path: model.path.clone(),
                reason: "input size is zero".into(),
            });
        }
        let executor = executor_for(opts.threads.max(1));
        let (mean, std) = model.normalisation()?;
        // One kernel family for every op of this session (EDGE_DEPTH_KERNELS, or the best).
        let isa = match opts.kernels {
            Some(isa) => isa,
            None => Isa::select().map_err(|e| Error::Kernels(e.to_string()))?,
        };
        if !isa.is_supported() {
            return Err(Error::Kernels(format!("this CPU cannot run the {isa} kernels")));
        }
        let mut onnx = tract_onnx::onnx();
        crate::ops::register(&mut onnx);
        // The int8 graph: the model's with the QDQ layers lowered (None: nothing was, and the
        // graph goes back where it came from).
        let lower = |graph: &mut Graph<'_>| -> Result<(Option<ModelProto>, LowerReport)> {
            let (mut proto, report) = crate::graph::pipeline::lower_int8(graph.take()?)?;
            // A file whose products all stay float may still have pairs and coded constants
            // to run exactly (tract's own float QDQ path cannot load some such files).
            let changed =
                report.lowered() + report.quant_dequants + report.dequantized_constants > 0;
            if !changed {
                graph.give_back(proto);
                return Ok((None, report));
            }
            crate::ops::stamp_family(&mut proto, isa);
            Ok((Some(proto), report))
        };
        // A float graph has nothing to lower: no copy of it is made.
        let has_quantization = graph.peek()?.graph.as_ref().is_some_and(|g| {
            g.node
                .iter()
                .any(|n| ["Quant", "QLinear", "Integer"].iter().any(|k| n.op_type.contains(k)))
        });
        let (mut int8_proto, int8, int8_isa) = match opts.int8.isa(isa) {
            Some(isa) if has_quantization => {
                let (proto, report) = lower(&mut graph)?;
                let isa = (report.lowered() > 0).then_some(isa);
                (proto, report, isa)
            }
            // tract's float path, but the 16-bit pairs it cannot read run exactly.
            _ if has_quantization => {
                match crate::graph::pipeline::lower_wide_pairs(graph.peek()?)? {
                    Some((mut proto, pairs)) => {
                        crate::ops::stamp_family(&mut proto, isa);
                        let report = LowerReport { quant_dequants: pairs, ..Default::default() };
                        (Some(proto), report, None)
                    }
                    None => (None, LowerReport::default(), None),
                }
            }
            _ => (None, LowerReport::default(), None),
        };
        let mut f16 = opts.f16.computes_in_f16(precision);
        let f16_asked = f16;
        // Takes the graph by value where it can. An int8 plan drops it as soon as tract has its
        // own tensors, before optimisation packs the weights again (int8 hybrid peak 646 ->
        // 501 MB). A float plan keeps it until tract has optimised: released earlier, tract's
        // packed f32 weights land in the freed memory and the fp32 hybrid ran 3.5% slower (four
        // alternating rounds, for a reason not found; peak 1.27 GB that way, 1.6 GB this way).
        let release_before_optimising = int8_isa.is_some();
        let build_in = |proto: Cow<'_, tract_onnx::pb::ModelProto>,
                        f16: bool|
         -> TractResult<Plan> {
            let proto = match proto {
                Cow::Borrowed(p) => crate::ops::with_family(p, isa),
                Cow::Owned(mut p) => {
                    crate::ops::stamp_family(&mut p, isa);
                    Cow::Owned(p)
                }
            };
            let typed = onnx.model_for_proto_model(&proto)?;
            crate::memory::trace("parsed by tract");
            let kept = if release_before_optimising {
                drop(proto);
                crate::memory::trace("graph dropped");
                None
            } else {
                Some(proto)
            };
            let typed = typed.with_input_fact(0, f32::fact([1, 3, height, width]).into())?;
            let optimized = if f16 {
                crate::half::to_f16(typed.into_typed()?.into_decluttered()?)?.into_optimized()?
            } else {
                typed.into_optimized()?
            };
            crate::memory::trace("optimised by tract");
            drop(kept);
            optimized.into_runnable()
        };
        // An f16 graph that tract refuses falls back to f32, with the reason kept.
        let mut f16_fallback = None;
        let mut build = |proto: Cow<'_, tract_onnx::pb::ModelProto>| -> TractResult<Plan> {
            if f16 {
                // Borrowed: an f32 retry needs the graph again.
                match build_in(Cow::Borrowed(&proto), true) {
                    Ok(plan) => return Ok(plan),
                    Err(e) => {
                        f16_fallback = Some(format!("{e:#}"));
                        f16 = false;
                    }
                }
            }
            build_in(proto, false)
        };
        let mut fused = FuseReport::default();
        let fused_proto = if opts.fuse {
            let precision = opts
                .attention
                .resolve(int8_isa, f16_asked)
                .map_err(|reason| Error::UnsupportedModel { path: path.clone(), reason })?;
            // The int8 copy goes in by value (rewritten in place, not copied again); it comes
            // back as the int8 graph when nothing fused.
            let from_int8 = int8_proto.is_some();
            let base = match int8_proto.take() {
                Some(p) => Cow::Owned(p),
                None => graph.take()?,
            };
            // Our float convolutions where the family has FMA tiles (x86), and in f16 plans on
            // the f16 tiles (FEAT_FP16): tract's f16 path gathers an im2col first. Tract's for
            // f32 on ARM, where its kernels are the better ones.
            use crate::graph::rules::float_conv::FloatConvs;
            use edge_depth_kernels::float_conv::{accelerated, f16_accelerated};
            let float_convs = match f16_asked {
                true if f16_accelerated() => FloatConvs::F16,
                false if accelerated(isa) => FloatConvs::F32,
                _ => FloatConvs::Tract,
            };
            let (mut proto, report) = crate::graph::pipeline::fuse(base, precision, float_convs)?;
            crate::memory::trace("fused");
            fused = report;
            if fused.fused() > 0 {
                crate::ops::stamp_family(&mut proto, isa);
                Some(proto)
            } else {
                if from_int8 {
                    int8_proto = Some(proto);
                } else {
                    graph.give_back(proto);
                }
                None
            }
        } else {
            None
        };
        if let Some(out) = &opts.write_graph {
            use prost::Message;
            let bytes = match fused_proto.as_ref().or(int8_proto.as_ref()) {
                Some(p) => p.encode_to_vec(),
                None => graph.peek()?.encode_to_vec(),
            };
            crate::atomic::write_atomic(out, &bytes)?;
        }
        // While tract builds the fused graph, the unfused int8 copy is not kept beside it (a
        // hybrid's is 163 MB): the rare fallback lowers the model again.
        if fused_proto.is_some() {
            int8_proto = None;
        }
        // A fused graph that tract refuses (a foreign model with shapes our ops do not take)
        // falls back to the unfused one; the report keeps the reason.
        let plan = match fused_proto.map(|p| build(Cow::Owned(p))) {
            Some(Ok(plan)) => plan,
            other => {
                if let Some(Err(e)) = other {
                    fused = FuseReport { fallback: Some(format!("{e:#}")), ..Default::default() };
                }
                if has_quantization && int8_proto.is_none() {
                    int8_proto = match opts.int8.isa(isa) {
                        Some(_) => lower(&mut graph)?.0,
                        // tract's float path: its 16-bit pairs and constants again.
                        None => crate::graph::pipeline::lower_wide_pairs(graph.peek()?)?.map(
                            |(mut proto, _)| {
                                crate::ops::stamp_family(&mut proto, isa);
                                proto
                            },
                        ),
                    };
                }
                let base = match int8_proto.take() {
                    Some(p) => Cow::Owned(p),
                    None => graph.take()?,
                };
                build(base).map_err(|e| {
                    Error::tract(format!("{ctx}: optimising the graph for 1x3x{height}x{width}"), e)
                })?
            }
        };
        Ok(Session {
            plan,
            executor,
            preprocess: Preprocess { width, height, mean, std },
            width,
            height,
            model_name: model.name(),
            threads: opts.threads.max(1),
            load_time: started.elapsed(),
            int8,
            int8_isa,
            isa,
            fused,
            f16,
            f16_fallback,
        })
    }

    /// The 1x3xHxW input tensor in the plan's precision.
    fn input_tensor(&self, input: Vec<f32>) -> Result<Tensor> {
        let (h, w) = (self.height, self.width);
        if input.len() != 3 * h * w {
            return Err(Error::bad_frame(
                &self.model_name,
                format!("input has {} values, expected 3x{h}x{w}", input.len()),
            ));
        }
        let tensor = tract_ndarray::Array4::from_shape_vec((1, 3, h, w), input)
            .map_err(|e| Error::tract("building the input tensor", e))?
            .into_tensor();
        if self.f16 {
            return tensor
                .cast_to::<f16>()
                .map(|t| t.into_owned())
                .map_err(|e| Error::tract("casting the input to f16", e));
        }
        Ok(tensor)
    }

    /// Runs `f` (a plan run) with this session's executor as tract's, on one of the executor's
    /// own threads: each op's parallel work then starts from a pool thread, without the two
    /// cross-thread wake-ups per op that a call from outside the pool takes (about 400 ops a
    /// frame on the hybrid).
    fn on_executor<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        use tract_linalg::multithread::{multithread_tract_scope, Executor};
        match &self.executor {
            Executor::MultiThread(pool) => {
                pool.install(|| multithread_tract_scope(self.executor.clone(), f))
            }
            _ => multithread_tract_scope(self.executor.clone(), f),
        }
    }

    /// Checks the input's size, wraps it as 1x3xHxW and runs the plan on this session's executor;
    /// outputs come back as f32 whatever the plan computes in.
    fn run_plan(&self, input: Vec<f32>) -> Result<TVec<TValue>> {
        let tensor = self.input_tensor(input)?;
        let outputs = self
            .on_executor(|| self.plan.run(tvec!(tensor.into())))
            .map_err(|e| Error::tract(format!("{}: inference", self.model_name), e))?;
        if !self.f16 {
            return Ok(outputs);
        }
        outputs
            .into_iter()
            .map(|o| match o.datum_type() {
                DatumType::F16 => o
                    .cast_to::<f32>()
                    .map(|t| t.into_owned().into_tvalue())
                    .map_err(|e| Error::tract("casting an output to f32", e)),
                _ => Ok(o),
            })
            .collect()
    }

    /// Runs one preprocessed 1x3xHxW input and returns the inverse depth at model resolution.
    pub fn run_nchw(&self, input: Vec<f32>) -> Result<DepthMap> {
        let outputs = self.run_plan(input)?;
        let out = outputs[0]
            .to_plain_array_view::<f32>()
            .map_err(|e| Error::tract(format!("{}: reading the output", self.model_name), e))?;
        let shape = out.shape().to_vec();
        let (oh, ow) = match shape[..] {
            [.., oh, ow] if oh * ow == out.len() => (oh, ow),
            _ => {
                return Err(Error::UnsupportedModel {
                    path: self.model_name.clone().into(),
                    reason: format!("output shape {shape:?} is not a single HxW map"),
                })
            }
        };
        Ok(DepthMap { width: ow, height: oh, inverse: out.iter().copied().collect() })
    }

    /// Runs one input and returns every output of the graph, flattened, in graph order. The
    /// calibrator uses this on a graph whose tapped activations were made outputs.
    pub fn run_all_outputs(&self, input: Vec<f32>) -> Result<Vec<Vec<f32>>> {
        Ok(self.run_all_outputs_shaped(input)?.into_iter().map(|(_, v)| v).collect())
    }

    /// As [`Session::run_all_outputs`], each output with its shape.
    pub fn run_all_outputs_shaped(&self, input: Vec<f32>) -> Result<Vec<(Vec<usize>, Vec<f32>)>> {
        self.run_plan(input)?
            .iter()
            .map(|o| {
                o.to_plain_array_view::<f32>()
                    .map(|v| (v.shape().to_vec(), v.iter().copied().collect()))
                    .map_err(|e| Error::tract(format!("{}: reading an output", self.model_name), e))
            })
            .collect()
    }

    /// Runs one input node by node, timing each: (op name, node name, time) in execution order.
    pub fn profile(&self, input: Vec<f32>) -> Result<Vec<NodeTiming>> {
        let tensor = self.input_tensor(input)?;
        let mut timings = Vec::new();
        let mut state =
            TypedSimpleState::new(&self.plan).map_err(|e| Error::tract("profiling", e))?;
        self.on_executor(|| {
            state.run_plan_with_eval(tvec!(tensor.into()), |ctx, op_state, node, inputs| {
                let t = Instant::now();
                let r = tract_onnx::tract_core::plan::eval(ctx, op_state, node, inputs);
                timings.push(NodeTiming {
                    op: node.op.name().to_string(),
                    node: node.name.clone(),
                    kernel: kernel_of(node.op.as_ref()),
                    time: t.elapsed(),
                });
                r
            })
        })
        .map_err(|e| Error::tract(format!("{}: profiling", self.model_name), e))?;
        Ok(timings)
    }

    /// Which kernel each op of the optimised plan runs on: (op, kernel, node count), ops that
    /// name no kernel left out.
    pub fn kernels(&self) -> Vec<KernelUse> {
        let mut by: std::collections::BTreeMap<(String, String), usize> = Default::default();
        for node in self.plan.model().nodes() {
            if let Some(k) = kernel_of(node.op.as_ref()) {
                *by.entry((node.op.name().to_string(), k)).or_default() += 1;
            }
        }
        by.into_iter().map(|((op, kernel), nodes)| KernelUse { op, kernel, nodes }).collect()
    }

    /// The arithmetic this plan runs in, in one line for reports: where the int8 layers run,
    /// and the fused attentions' precision.
    pub fn arithmetic(&self) -> String {
        let mut parts = Vec::new();
        if let Some(isa) = self.int8_isa {
            parts.push(match self.int8.six_bit_weight_products {
                0 => format!("int8 layers on {}", isa.name()),
                n => format!("int8 layers on {} ({n} with 6-bit weights)", isa.name()),
            });
        }
        if self.f16 {
            parts.push("f16 compute".into());
        }
        if self.fused.attentions > 0 {
            parts.push(match (self.fused.bf16_attention, self.fused.binned_key_attention) {
                (true, _) => "attention in bf16".to_string(),
                (_, true) => "attention in f32 (one-dimensional keys in 256 bins)".to_string(),
                _ => "attention in f32".to_string(),
            });
        }
        if parts.is_empty() {
            "f32".into()
        } else {
            parts.join(", ")
        }
    }

    /// Preprocesses and runs one RGB frame.
    pub fn infer(&self, rgb: &RgbImage) -> Result<DepthMap> {
        self.run_nchw(self.preprocess.to_nchw(rgb))
    }
}
