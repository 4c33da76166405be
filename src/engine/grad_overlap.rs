//! The engine's side of `dist.overlap_grad_reduce`: whether it applies to this run, and the
//! backward pass of a step's last micro-batch with the gradient hooks feeding
//! [`crate::dist::overlap`], which reduces each bucket as soon as it is complete.

use crate::config::Config;
use crate::dist::overlap::{BucketPlan, OverlapReducer};
use crate::dist::Communicator;
use crate::optim::FlatParams;
use crate::runtime::grad_hooks::GradReadyHooks;
use anyhow::{bail, Result};
use tch::Tensor;
use tracing::{debug, info, warn};

/// The reducer when overlap is asked for and possible (several ranks, no ZeRO-1, the hook shim
/// built); it then points every gradient into the flat buffer before the first backward. The
/// decision depends only on the config and the build, so all ranks take the same one.
pub fn reducer_for(cfg: &Config, comm: &dyn Communicator, flat: &mut FlatParams, zero1: bool) -> Result<Option<OverlapReducer>> {
    if !cfg.dist.overlap_grad_reduce || comm.world_size() == 1 {
        return Ok(None);
    }
    if zero1 {
        warn!("dist.overlap_grad_reduce is ignored with dist.zero1 = true: ZeRO-1 reduce-scatters the whole gradient after backward");
        return Ok(None);
    }
    if !GradReadyHooks::available() {
        warn!("dist.overlap_grad_reduce: this build has no gradient-hook shim (csrc/grad_hooks.cpp); gradients are reduced after backward");
        return Ok(None);
    }
    let reducer = reducer_over(flat, crate::dist::bucket_bytes(&cfg.dist)?)?;
    info!(buckets = reducer.buckets(), "gradient buckets are reduced during backward (dist.overlap_grad_reduce)");
    Ok(Some(reducer))
}

/// The reducer over `flat`'s gradient in buckets of `bucket_bytes`, with every gradient pointed
/// into the flat buffer (shared by the engine and `pwm bench --grad-reduce overlap`).
pub fn reducer_over(flat: &mut FlatParams, bucket_bytes: usize) -> Result<OverlapReducer> {
    flat.preset_grads()?;
    let elt = flat.kind().elt_size_in_bytes();
    let plan = BucketPlan::new(flat.padded_len() as usize, elt, bucket_bytes, &flat.spans())?;
    Ok(OverlapReducer::new(plan))
}

/// `loss.backward()` with each gradient bucket all-reduced (summed over ranks) as soon as all
/// its parameters have their gradient; what is left is reduced when backward returns.
pub fn backward_reducing(comm: &dyn Communicator, reducer: &mut OverlapReducer, flat: &mut FlatParams, loss: &Tensor) -> Result<()> {
    let mut pass = reducer.pass(comm, &flat.grad)?;
    let hooks = GradReadyHooks::install(flat.slots.iter().map(|s| &s.var).collect(), |i| pass.param_ready(i))?;
    loss.backward();
    let panicked = hooks.panicked();
    drop(hooks);
    if panicked {
        bail!("a gradient hook panicked during backward");
    }
    // A deferred gradient nothing wrote holds the last step's values until settled, and its
    // bucket (never complete during backward) is reduced by `finish` below.
    flat.settle_grads()?;
    let (completion, report) = pass.finish()?;
    reducer.after_pass(comm, &completion)?;
    // The first pass only learns backward's order; the second is the first that overlaps.
    if reducer.passes() == 2 {
        info!("{} of {} gradient buckets were reduced during backward", report.during_backward, report.buckets);
    } else {
        debug!(during_backward = report.during_backward, buckets = report.buckets, "gradient buckets reduced");
    }
    Ok(())
}
