//! The gate between an optimizer step still running on a side stream and the next forward on
//! the main stream (`optim::pipeline` arms it; docs/ENGINE.md, "The optimizer step beside the
//! next forward").
//!
//! The step is issued as stages in the order the forward reads the parameters: stage 0 what
//! the forward reads before its first decoder layer (the embeddings, the task's heads), stage
//! `1 + i` decoder layer `i`, the last stage the final LayerNorm and the LM head. Each stage
//! ends with a marker. Code that reads the parameters on the main stream waits first:
//! [`wait_stage`] for what it needs (the engine: stage 0 before a micro-batch; the decoder
//! stack: [`before_layer`]), or [`join`] for all of them (before a backward, an evaluation, a
//! checkpoint). Nothing armed: every call is a no-op, so code paths outside training pay
//! nothing. The waits are on the device; the host never blocks here.

use super::cuda_graph::StreamMarker;
use anyhow::{anyhow, Result};
use std::sync::Mutex;

/// The markers of the step in flight, and how many of them the main stream already waits for.
struct Pending {
    markers: Vec<StreamMarker>,
    waited: usize,
}

static PENDING: Mutex<Option<Pending>> = Mutex::new(None);

fn with_pending<R>(f: impl FnOnce(&mut Option<Pending>) -> Result<R>) -> Result<R> {
    let mut guard = PENDING.lock().map_err(|_| anyhow!("the parameter gate's lock was poisoned by a panic"))?;
    f(&mut guard)
}

/// Hands the gate the markers of a step just issued on a side stream, one a stage (a step
/// still pending is joined first).
pub fn arm(markers: Vec<StreamMarker>) -> Result<()> {
    join()?;
    with_pending(|p| {
        *p = Some(Pending { markers, waited: 0 });
        Ok(())
    })
}

/// Whether a step is in flight (its stages also zero the gradients they stepped: the next
/// micro-batch must not zero them again on the main stream, ahead of the step's reads).
pub fn pending() -> bool {
    with_pending(|p| Ok(p.is_some())).unwrap_or(false)
}

/// Makes the main (current) stream wait for stages `0..=stage` of the step in flight.
pub fn wait_stage(stage: usize) -> Result<()> {
    with_pending(|p| {
        let Some(p) = p.as_mut() else { return Ok(()) };
        let upto = (stage + 1).min(p.markers.len());
        if upto > p.waited {
            p.markers[upto - 1].block_current()?;
            p.waited = upto;
        }
        Ok(())
    })
}

/// Before decoder layer `layer`: its stage and the next one. The fused residual norm of a
/// layer normalises with the next layer's input LayerNorm (the final LayerNorm after the last
/// layer, which shares the last stage with the LM head).
pub fn before_layer(layer: usize) -> Result<()> {
    wait_stage(layer + 2)
}

/// Makes the main stream wait for the whole step in flight, and disarms the gate.
pub fn join() -> Result<()> {
    let taken = with_pending(|p| Ok(p.take()))?;
    if let Some(p) = taken {
        if p.waited < p.markers.len() {
            if let Some(last) = p.markers.last() {
                last.block_current()?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn with_nothing_armed_every_wait_is_a_no_op() {
        assert!(!pending());
        wait_stage(0).unwrap();
        before_layer(5).unwrap();
        join().unwrap();
        assert!(!pending());
    }
}
