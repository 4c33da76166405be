//! The planning heads around the transformer (docs/MODEL.md §7):
//! - a learned command embedding (3 rows: 0 left, 1 right, 2 straight) written over the
//!   command slot's token embedding;
//! - an ego MLP (n → hidden SiLU → D) written over the ego slot;
//! - m learned action queries (zero-initialised) written over the last m `<|act|>` embeddings;
//! - an action head on the final-LayerNorm hidden states at those m positions
//!   (D → hidden SiLU → hidden SiLU → out), out = 2 (x, y) or 3 (x, y, heading).
//!
//! Variables live under `planner.` in the same VarStore as the [`Phi`] (so the engine trains
//! and checkpoints them with it; the HF loader and saver leave them alone).
//!
//! Legend: B batch, L tokens, D hidden, M action queries, E ego values, O waypoint values.

use super::config::HeadsConfig;
use crate::model::layers::Linear;
use crate::model::{gather_positions, replace_positions, Phi};
use crate::sequence::Batch;
use anyhow::{bail, Result};
use tch::{nn, nn::Init, Kind, Tensor};

/// Prefix of every planning-head variable.
pub const HEADS_PREFIX: &str = "planner";

/// Copies the `planner.*` variables of `vs` from `src`; returns how many were found. With
/// `required`, a missing head tensor is an error (a fine-tuning checkpoint must carry them);
/// otherwise it keeps its fresh initialisation (starting from a pretraining checkpoint).
pub fn load_heads(vs: &nn::VarStore, src: &crate::model::ModelDir, required: bool) -> Result<usize> {
    let _guard = tch::no_grad_guard();
    let mut loaded = 0;
    for (name, mut var) in vs.variables() {
        if !name.starts_with(HEADS_PREFIX) {
            continue;
        }
        let t = match src.tensor(&name)? {
            Some(t) => t,
            None if required => bail!("{}: the fine-tuning checkpoint lacks its planning head tensor {name:?}", src.dir.display()),
            None => continue,
        };
        if t.size() != var.size() {
            bail!("{}: tensor {name:?} has shape {:?}, the planner expects {:?}", src.dir.display(), t.size(), var.size());
        }
        var.f_copy_(&t.f_to_kind(var.kind())?.f_to_device(var.device())?)?;
        loaded += 1;
    }
    Ok(loaded)
}

/// Number of navigation commands.
pub const NUM_COMMANDS: i64 = 3;

/// What the heads need besides the token ids, per batch.
#[derive(Debug)]
pub struct SlotTensors {
    /// Command slot position `[B, 1]` (int64) and the command `[B]` (int64, 0..3).
    pub command_pos_B1: Tensor,
    pub command_B: Tensor,
    /// Ego slot position `[B, 1]` and the ego vector `[B, E]` (float), when ego status is on.
    pub ego: Option<(Tensor, Tensor)>,
    /// Action-query positions `[B, M]`, in waypoint order.
    pub query_pos_BM: Tensor,
}

/// The learned pieces of the planner.
#[derive(Debug)]
pub struct PlanningHeads {
    command_embed: Tensor,
    ego_fc1: Linear,
    ego_fc2: Linear,
    action_queries: Tensor,
    head_fc1: Linear,
    head_fc2: Linear,
    head_fc3: Linear,
    waypoint_dim: i64,
    output_scale: f64,
    /// `[E]`: what the ego vector is divided by before the MLP (a constant, not trained).
    ego_scale: Tensor,
}

impl PlanningHeads {
    /// Creates the heads under `root / planner` for a model of width `hidden`.
    /// `ego_scale` has one positive entry per ego value (see [`HeadsConfig::ego_input_scale`]).
    pub fn new(root: &nn::Path, hidden: i64, ego_scale: &[f64], queries: i64, waypoint_dim: i64, cfg: &HeadsConfig) -> Result<Self> {
        if cfg.ego_hidden <= 0 || cfg.action_hidden <= 0 || cfg.output_scale <= 0.0 {
            bail!("schedule.heads: ego_hidden, action_hidden and output_scale must be positive");
        }
        if ego_scale.is_empty() || ego_scale.iter().any(|&s| s.is_nan() || s <= 0.0) {
            bail!("schedule.heads.ego_input_scale: every entry must be positive, got {ego_scale:?}");
        }
        let ego_dim = ego_scale.len() as i64;
        let p = root / HEADS_PREFIX;
        let std = 0.02;
        Ok(Self {
            command_embed: p.f_var("command_embed", &[NUM_COMMANDS, hidden], Init::Randn { mean: 0.0, stdev: std })?,
            ego_fc1: Linear::new(&(&p / "ego_mlp" / "fc1"), ego_dim, cfg.ego_hidden, std)?,
            ego_fc2: Linear::new(&(&p / "ego_mlp" / "fc2"), cfg.ego_hidden, hidden, std)?,
            action_queries: p.f_zeros("action_queries", &[queries, hidden])?,
            head_fc1: Linear::new(&(&p / "action_head" / "fc1"), hidden, cfg.action_hidden, std)?,
            head_fc2: Linear::new(&(&p / "action_head" / "fc2"), cfg.action_hidden, cfg.action_hidden, std)?,
            head_fc3: Linear::new(&(&p / "action_head" / "fc3"), cfg.action_hidden, waypoint_dim, std)?,
            waypoint_dim,
            output_scale: cfg.output_scale,
            ego_scale: Tensor::from_slice(&ego_scale.iter().map(|&v| v as f32).collect::<Vec<_>>()).to_device(root.device()),
        })
    }

    /// Number of action queries (waypoints).
    pub fn queries(&self) -> i64 {
        self.action_queries.size()[0]
    }

    /// Writes the command, ego and action-query embeddings over their slots of `x_BLD`.
    pub fn fill_slots(&self, x_BLD: &Tensor, slots: &SlotTensors) -> Result<Tensor> {
        let x = self.fill_conditions(x_BLD, &slots.command_pos_B1, &slots.command_B, slots.ego.as_ref())?;
        self.fill_queries(&x, &slots.query_pos_BM)
    }

    /// Writes the command embedding (and the ego MLP output) over their slots.
    pub fn fill_conditions(&self, x_BLD: &Tensor, command_pos_B1: &Tensor, command_B: &Tensor, ego: Option<&(Tensor, Tensor)>) -> Result<Tensor> {
        let cmd_B1D = self.command_embed.f_index_select(0, command_B)?.f_unsqueeze(1)?;
        let x = replace_positions(x_BLD, command_pos_B1, &cmd_B1D)?;
        match ego {
            Some((pos_B1, ego_BE)) => replace_positions(&x, pos_B1, &self.ego_mlp(ego_BE)?.f_unsqueeze(1)?),
            None => Ok(x),
        }
    }

    /// Writes the action queries over positions `query_pos_BM` of `x_BLD`.
    pub fn fill_queries(&self, x_BLD: &Tensor, query_pos_BM: &Tensor) -> Result<Tensor> {
        let (b, q) = (x_BLD.size()[0], query_pos_BM.size()[1]);
        if q != self.queries() {
            bail!("planning batch has {q} action-query positions, the heads have {} queries", self.queries());
        }
        let queries_BMD = self.action_queries.f_unsqueeze(0)?.f_expand([b, q, -1], false)?;
        replace_positions(x_BLD, query_pos_BM, &queries_BMD)
    }

    /// The ego MLP: `[B, E]` → `[B, D]`.
    pub fn ego_mlp(&self, ego_BE: &Tensor) -> Result<Tensor> {
        if ego_BE.size().last() != self.ego_scale.size().last() {
            bail!("ego vectors of shape {:?}, the ego MLP takes {} values", ego_BE.size(), self.ego_scale.size()[0]);
        }
        let x = (ego_BE.f_to_kind(Kind::Float)? / &self.ego_scale).f_to_kind(self.ego_fc1.weight.kind())?;
        self.ego_fc2.forward(&self.ego_fc1.forward(&x)?.f_silu()?)
    }

    /// Waypoints `[B, M, O]` (fp32) from final-LayerNorm states at the query positions.
    pub fn waypoints(&self, h_BLD: &Tensor, query_pos_BM: &Tensor) -> Result<Tensor> {
        self.waypoints_of(&gather_positions(h_BLD, query_pos_BM)?)
    }

    /// The action head on already-gathered states `[B, M, D]`.
    pub fn waypoints_of(&self, h_BMD: &Tensor) -> Result<Tensor> {
        let y = self.head_fc1.forward(h_BMD)?.f_silu()?;
        let y = self.head_fc2.forward(&y)?.f_silu()?;
        let out = self.head_fc3.forward(&y)?.f_to_kind(Kind::Float)? * self.output_scale;
        debug_assert_eq!(out.size()[2], self.waypoint_dim);
        Ok(out)
    }

    /// The planner forward up to the final LayerNorm: embeddings with filled slots → Phi →
    /// (hidden states `h_BLD`, waypoints). Training applies `lm_head` at the supervised rows only
    /// ([`crate::loss::sparse`]).
    pub fn forward_hidden(&self, phi: &Phi, batch: &Batch, slots: &SlotTensors) -> Result<(Tensor, Tensor)> {
        let x = self.fill_slots(&phi.embed(&batch.ids_BL)?, slots)?;
        let h = phi.forward_batch(&x, &batch.mask_B1LL, batch.prefix.as_ref())?;
        let wp = self.waypoints(&h, &slots.query_pos_BM)?;
        Ok((h, wp))
    }

    /// The whole planner forward with full logits: (logits `[B, L, V]`, waypoints).
    pub fn forward(&self, phi: &Phi, batch: &Batch, slots: &SlotTensors) -> Result<(Tensor, Tensor)> {
        let (h, wp) = self.forward_hidden(phi, batch, slots)?;
        Ok((phi.lm_head(&h)?, wp))
    }
}
