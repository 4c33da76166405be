//! The interface between the engine's step loop and a schedule (what is trained and on what).
//!
//! A task owns its model(s), data and losses; the engine owns the optimizer, precision,
//! communication, checkpoints and logging. The engine never looks inside a model: it sees named
//! parameters, a scalar loss per micro-batch and a little serialisable state.

use crate::observe::MetricsSink;
use anyhow::Result;
use std::collections::BTreeMap;
use tch::Tensor;

/// The result of one micro-batch's forward pass.
pub struct MicroBatch {
    /// Differentiable scalar loss of this micro-batch (already weighted across tasks); the
    /// engine divides by the number of micro-batches before backward.
    pub loss: Tensor,
    /// Detached per-task losses for logging (name → scalar tensor).
    pub parts: Vec<(String, Tensor)>,
    /// Supervised tokens and samples in this micro-batch (for throughput and MFU).
    pub tokens: u64,
    pub samples: u64,
    /// Seconds spent waiting for data.
    pub data_wait_s: f64,
}

/// A trainable schedule.
pub trait Task {
    /// Named trainable parameters (checkpoint keys). Called once, before the engine packs them
    /// into its flat buffer.
    fn named_parameters(&self) -> Vec<(String, Tensor)>;

    /// Forward and loss of micro-batch `micro` (0-based) of optimizer step `step` (0-based).
    fn micro_batch(&mut self, step: u64, micro: usize) -> Result<MicroBatch>;

    /// Training samples one epoch holds (what `train.epochs` counts); None = the schedule has
    /// no epochs (its data is a stream).
    fn samples_per_epoch(&self) -> Option<u64> {
        None
    }

    /// Training FLOPs per supervised token (forward + backward), for MFU; 0 when unknown.
    fn flops_per_token(&self) -> f64 {
        0.0
    }

    /// Loads initial weights for a fresh run (`checkpoint.init_from`).
    fn init_from(&mut self, path: &std::path::Path) -> Result<()> {
        anyhow::bail!("this schedule cannot initialise from {}", path.display())
    }

    /// The decoder layers of the model when the task may train with the optimizer step beside
    /// its next forward (`optim.overlap_next_forward`, `optim::PipelinedStep`): its forward
    /// reads the parameters only as PWM's model does (what it reads before the first decoder
    /// layer, then the layers through `runtime::param_gate`'s waits, then the final norm and
    /// the LM head), and nothing else reads them between steps. None: the plain step.
    fn overlappable_layers(&self) -> Option<usize> {
        None
    }

    /// Called after each successful optimizer step (e.g. a GAN discriminator's own step).
    fn after_step(&mut self, _step: u64) -> Result<()> {
        Ok(())
    }

    /// Evaluation at the logging cadence; returns named metrics and may write images.
    fn evaluate(&mut self, _step: u64, _sink: Option<&mut MetricsSink>) -> Result<BTreeMap<String, f64>> {
        Ok(BTreeMap::new())
    }

    /// This rank's resumable state (data position, task-mix cursor, …).
    fn state(&self) -> serde_json::Value {
        serde_json::Value::Null
    }

    fn load_state(&mut self, _state: &serde_json::Value) -> Result<()> {
        Ok(())
    }

    /// Extra tensors to checkpoint (a discriminator and its optimizer moments, …), replicated
    /// on every rank; written by rank 0.
    fn extra_tensors(&self) -> Vec<(String, Tensor)> {
        Vec::new()
    }

    /// Restores what [`Task::extra_tensors`] saved.
    fn load_extra_tensors(&mut self, _tensors: &[(String, Tensor)]) -> Result<()> {
        Ok(())
    }
}
