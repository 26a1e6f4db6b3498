//! What every op of ours does the same way: run a kernel on f32 tensors inside the plan's
//! thread pool, read a constant input, and the typed op shared by the single-input kernels.

use tract_hir::internal::*;

/// Runs `f(threads)` inside the rayon pool of the executor the plan runs on.
pub(crate) fn on_tract_pool<R: Send>(f: impl FnOnce(usize) -> R + Send) -> R {
    use tract_linalg::multithread::{current_tract_executor, Executor};
    match current_tract_executor() {
        Executor::MultiThread(pool) => {
            let threads = pool.current_num_threads();
            pool.install(|| f(threads))
        }
        _ => f(1),
    }
}

/// Runs a kernel on the f32 data of `inputs` into a new f32 tensor of `out_shape`, inside the
/// plan's thread pool: what every op of ours does in `eval`.
pub(crate) fn eval_on_kernel(
    inputs: &[TValue],
    out_shape: &[usize],
    kernel: impl FnOnce(&[&[f32]], &mut [f32], usize) -> edge_depth_kernels::Result<()> + Send,
) -> TractResult<TVec<TValue>> {
    let mut out = unsafe { Tensor::uninitialized::<f32>(out_shape)? };
    {
        let views = inputs.iter().map(|t| t.try_as_plain_ram()).collect::<TractResult<Vec<_>>>()?;
        let xs = views.iter().map(|v| v.as_slice::<f32>()).collect::<TractResult<Vec<_>>>()?;
        let mut dst = out.try_as_plain_ram_mut()?;
        let y = dst.as_slice_mut::<f32>()?;
        on_tract_pool(|threads| kernel(&xs, y, threads)).map_err(|e| format_err!("{e}"))?;
    }
    Ok(tvec!(out.into_tvalue()))
}

/// Input `i` of a node being wired, which must be a constant (the fused ops' weights): its shape
/// and values as f32.
pub(crate) fn constant_input(
    model: &TypedModel,
    prefix: &str,
    inputs: &[OutletId],
    i: usize,
) -> TractResult<(Vec<usize>, Vec<f32>)> {
    let fact = model.outlet_fact(inputs[i])?;
    let k =
        fact.konst.as_ref().with_context(|| format!("{prefix}: input {i} is not a constant"))?;
    let k = k.cast_to::<f32>()?;
    let view = k.try_as_plain_ram()?;
    Ok((k.shape().to_vec(), view.as_slice::<f32>()?.to_vec()))
}

/// The concrete shape of an input being wired.
pub(crate) fn fixed_shape(
    model: &TypedModel,
    prefix: &str,
    outlet: OutletId,
    what: &str,
) -> TractResult<Vec<usize>> {
    model
        .outlet_fact(outlet)?
        .shape
        .as_concrete()
        .map(|s| s.to_vec())
        .with_context(|| format!("{prefix}: {what} needs a fixed shape"))
}

/// A kernel behind one of the single-input ops (resize, max pool, pointwise conv, exact
/// quantize-dequantize): the op's name, the label `info` and profiles show, and the run on the
/// input's f32 data into an output of `out_shape`.
pub trait OneInputKernel: std::fmt::Debug + Send + Sync + 'static {
    const OP: &'static str;
    fn label(&self) -> String;
    fn run_into(
        &self,
        x: &[f32],
        out_shape: &[usize],
        y: &mut [f32],
        threads: usize,
    ) -> edge_depth_kernels::Result<()>;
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
        eval_on_kernel(&inputs, &self.out_shape, |x, y, threads| {
            self.kernel.run_into(x[0], &self.out_shape, y, threads)
        })
    }
}

impl<K: OneInputKernel> TypedOp for OneInputOp<K> {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&self.out_shape)))
    }
    as_op!();
}
