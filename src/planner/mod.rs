//! Planning with the world model (docs/MODEL.md §7): the fine-tuning sequence's examples and
//! targets, the heads around the transformer, KV-cached planning inference and the
//! checkpoint-level evaluation behind `pwm plan` / `pwm eval --checkpoint`.

pub mod attention_share;
pub mod batched;
pub mod config;
pub mod evaluate;
pub mod example;
pub mod heads;
pub mod infer;
pub mod load;

#[cfg(test)]
mod tests;

pub use evaluate::{eval_checkpoint, evaluate_checkpoint, EvalOptions};
pub use load::LoadedPlanner;

use crate::model::{Phi, PhiConfig};
use anyhow::Result;
use example::{ExampleBuilder, PlanningBatch};
use heads::PlanningHeads;
use tch::{nn, Tensor};

/// The transformer plus its planning heads.
#[derive(Debug)]
pub struct PlannerModel {
    pub phi: Phi,
    pub heads: PlanningHeads,
}

impl PlannerModel {
    /// Builds both at the VarStore root (`model.*`, `lm_head.*`, `planner.*`).
    pub fn new(root: &nn::Path, model_cfg: &PhiConfig, builder: &ExampleBuilder) -> Result<Self> {
        let phi = Phi::new(root, model_cfg)?;
        let style = builder.data.style;
        let h = &builder.sched.heads;
        let scale = if h.ego_input_scale.is_empty() { config::default_ego_scale(style) } else { h.ego_input_scale.clone() };
        if scale.len() != style.ego_dim() {
            anyhow::bail!("schedule.heads.ego_input_scale has {} entries, the {style:?} ego vector has {}", scale.len(), style.ego_dim());
        }
        let heads = PlanningHeads::new(root, model_cfg.hidden_size, &scale, builder.data.waypoints as i64, style.waypoint_dim() as i64, h)?;
        Ok(Self { phi, heads })
    }

    /// Teacher-forced forward of a batch: (logits `[B, L, V]`, waypoints `[B, M, O]`).
    pub fn forward(&self, pb: &PlanningBatch) -> Result<(Tensor, Tensor)> {
        self.heads.forward(&self.phi, &pb.batch, &pb.slots)
    }

    /// The same without `lm_head`: (final-LayerNorm states `[B, L, D]`, waypoints `[B, M, O]`).
    pub fn forward_hidden(&self, pb: &PlanningBatch) -> Result<(Tensor, Tensor)> {
        self.heads.forward_hidden(&self.phi, &pb.batch, &pb.slots)
    }
}
