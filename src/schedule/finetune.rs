//! Schedule 3: planning fine-tuning (docs/MODEL.md §7). The PWM transformer reads history frames,
//! the command and the ego status, answers in text, forecasts the future frames and plans the
//! trajectory through its action queries.
//!
//! Loss = weight_text · shifted text CE + weight_video · future-frame DFL (plain CE with
//! `schedule.dfl = false`) + weight_traj · masked trajectory L1. Switches: `data.future_frames`
//! (0 = no forecasting), `schedule.ego_status`, `schedule.dfl`, `schedule.text_task`.
//!
//! Data: `video_clips` token shards with planning truth; each draw picks a clip and a current
//! frame inside it (uniformly over the frames where history and future fit). The last
//! `data.eval_clips` clips are held out; evaluation uses their first frame with a full history.

use super::setup::{self, ClipShards, Placement};
use crate::checkpoint::resolve_checkpoint_dir;
use crate::config::Config;
use crate::data::loader::{Loader, LoaderSpec};
use crate::data::sampler::StreamPosition;
use crate::data::shards::ShardDataset;
use crate::runtime::splitmix64;
use crate::engine::{MicroBatch, Task};
use crate::loss::{dynamic_focal_loss_at, shifted_cross_entropy_at};
use crate::model::{load_weights, ModelDir, PhiConfig};
use crate::observe::MetricsSink;
use crate::planner::config::TextTask;
/// The fine-tuning sections (`[data]`, `[schedule]`): defined by the planner, which reads them
/// back from a checkpoint for planning and evaluation.
pub use crate::planner::config::{FinetuneData, FinetuneSchedule};
use crate::planner::example::{collate_examples, trajectory_l1, ExampleBuilder, PlanningBatch, PlanningExample, ShardFacts};
use crate::planner::heads::load_heads;
use crate::planner::PlannerModel;
use crate::text_tokenizer::TextTokenizer;
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use tch::{nn, Device, Kind, Tensor};

/// The fine-tuning task.
pub struct FinetuneTask {
    vs: nn::VarStore,
    planner: PlannerModel,
    builder: Arc<ExampleBuilder>,
    text: Arc<TextTokenizer>,
    dataset: Arc<ShardDataset>,
    loader: Loader<PlanningExample>,
    n_train: u64,
    device: Device,
}

/// The transformer config of a fine-tuning run: `[model]`, or (when `[model]` is absent and
/// `checkpoint.init_from` is set) the config of the model it starts from.
pub fn finetune_model_config(cfg: &Config, vocab_total: u32) -> Result<PhiConfig> {
    let file = cfg.source.display();
    let mut model_cfg: PhiConfig = if cfg.model.is_empty() && !cfg.checkpoint.init_from.is_empty() {
        let src = init_source(Path::new(&cfg.checkpoint.init_from))?;
        ModelDir::open(&src)?.config
    } else {
        cfg.section("model")?
    };
    setup::fit_vocab(&file.to_string(), &mut model_cfg, vocab_total)?;
    model_cfg.validate().with_context(|| format!("config {file}"))?;
    Ok(model_cfg)
}

/// A run or step directory (pwm) or a HF / Show-o model directory.
fn init_source(path: &Path) -> Result<std::path::PathBuf> {
    if path.join(crate::file_names::CHECKPOINTS_DIR).is_dir() || path.join(crate::file_names::MANIFEST).is_file() {
        resolve_checkpoint_dir(path)
    } else {
        Ok(path.to_path_buf())
    }
}

/// The fine-tuning losses of one batch, with the waypoints they were computed from.
pub struct PlanningLosses {
    /// weight_traj · L1 + weight_text · text CE + weight_video · frame loss.
    pub total: Tensor,
    /// The unweighted parts, detached (`traj_l1`, `text`, `video`).
    pub parts: Vec<(String, Tensor)>,
    /// Predicted waypoints `[B, M, O]` (fp32).
    pub waypoints_BMO: Tensor,
}

/// The fine-tuning loss of a collated batch (what the schedule trains and `pwm bench train`
/// times). The text CE and the frame loss apply `lm_head` at their supervised rows only; the
/// action head reads the states at the query positions. `future_frames` = 0 means no frame
/// is supervised (forecasting off).
pub fn planning_losses(planner: &PlannerModel, pb: &PlanningBatch, sched: &FinetuneSchedule, future_frames: usize) -> Result<PlanningLosses> {
    let (h_BLD, wp) = planner.forward_hidden(pb)?;
    let lm_head = |h: &Tensor| planner.phi.lm_head(h);
    let traj = trajectory_l1(&wp, &pb.target_BMO, &pb.valid_BM)?;
    let mut total = &traj * sched.weight_traj;
    let mut parts = vec![("traj_l1".to_string(), traj.detach())];
    if sched.text_task != TextTask::None {
        let t = shifted_cross_entropy_at(&h_BLD, lm_head, &pb.batch.text_rows)?;
        total += &t * sched.weight_text;
        parts.push(("text".into(), t.detach()));
    }
    if future_frames > 0 && sched.weight_video > 0.0 {
        let v = dynamic_focal_loss_at(&h_BLD, lm_head, &pb.batch.frame_rows, &sched.frame_loss())?;
        total += &v * sched.weight_video;
        parts.push(("video".into(), v.detach()));
    }
    Ok(PlanningLosses { total, parts, waypoints_BMO: wp })
}

/// A fine-tuning config checked against its shards, before any model is built.
struct Resolved {
    dataset: Arc<ShardDataset>,
    text: Arc<TextTokenizer>,
    n_train: u64,
    data: FinetuneData,
    model_cfg: PhiConfig,
    builder: Arc<ExampleBuilder>,
}

impl FinetuneTask {
    pub fn new(cfg: &mut Config, at: Placement) -> Result<Self> {
        let Resolved { dataset, text, n_train, data, model_cfg, builder } = Self::resolve(cfg)?;
        let (vs, planner) = setup::seeded_var_store(cfg.run.seed, at, |root| PlannerModel::new(root, &model_cfg, &builder))?;
        let (ds, b, t) = (Arc::clone(&dataset), Arc::clone(&builder), Arc::clone(&text));
        let seed = cfg.run.seed;
        let sample = Arc::new(move |i: u64, pos: u64| b.build(&ds.get(i)?, i, b.train_current(splitmix64(seed ^ pos)), &t));
        let spec = LoaderSpec { len: n_train, seed, shuffle: true, batch: cfg.train.batch_size, rank: at.rank, world: at.world, prefetch: data.prefetch };
        let loader = Loader::new(spec, sample)?;
        Ok(Self { vs, planner, builder, text, dataset, loader, n_train, device: at.device })
    }

    /// Every check `new` makes of `cfg` against its shards (keys, data, sequence length), without
    /// building the model: `pwm study` checks all its cells before it trains the first.
    pub fn check(cfg: &mut Config) -> Result<()> {
        Self::resolve(cfg).map(drop)
    }

    fn resolve(cfg: &mut Config) -> Result<Resolved> {
        let file = cfg.source.display().to_string();
        let data: FinetuneData = cfg.section("data")?;
        let sched: FinetuneSchedule = cfg.section("schedule")?;
        let ClipShards { dataset, text, n_train, .. } = ClipShards::open(&file, &data.shards, data.eval_clips)?;
        let facts = ShardFacts::of(&dataset).with_context(|| format!("config {file}: data.shards"))?;
        crate::planner::example::validate_planning_records(&dataset).with_context(|| format!("config {file}: data.shards"))?;
        data.validate(&file, facts.frames, facts.waypoints)?;
        facts.check_data(&data, &file)?;
        sched.validate(&file)?;
        if sched.text_task != TextTask::None && sched.weight_text <= 0.0 {
            bail!("config {file}: schedule.text_task = {:?} needs schedule.weight_text > 0 (or text_task = \"none\")", sched.text_task);
        }
        let model_cfg = finetune_model_config(cfg, facts.layout.total())?;
        let builder = Arc::new(ExampleBuilder::new(facts, data.clone(), sched.clone(), &text)?);
        let probe = builder.build(&dataset.get(0)?, 0, builder.eval_current(), &text)?;
        setup::check_positions(&file, "planning", probe.sample.len(), &model_cfg)?;
        cfg.resolve_section("model", &model_cfg)?;
        cfg.resolve_section("data", &data)?;
        cfg.resolve_section("schedule", &sched)?;
        Ok(Resolved { dataset, text, n_train, data, model_cfg, builder })
    }

    /// The losses of a collated batch under this run's schedule.
    fn losses(&self, pb: &PlanningBatch) -> Result<PlanningLosses> {
        planning_losses(&self.planner, pb, &self.builder.sched, self.builder.data.future_frames)
    }

    /// Held-out examples at their evaluation frame.
    pub fn eval_examples(&self) -> Result<Vec<PlanningExample>> {
        let t = self.builder.eval_current();
        (self.n_train..self.dataset.len()).map(|i| self.builder.build(&self.dataset.get(i)?, i, t, &self.text)).collect()
    }
}

impl Task for FinetuneTask {
    fn named_parameters(&self) -> Vec<(String, Tensor)> {
        setup::parameters_of(&self.vs)
    }

    /// The heads read before the decoder layers are stage 0 (`optim::ParamStages`), waited for
    /// before each micro-batch.
    fn overlappable_layers(&self) -> Option<usize> {
        Some(self.planner.phi.config().num_layers.max(0) as usize)
    }

    fn micro_batch(&mut self, _step: u64, _micro: usize) -> Result<MicroBatch> {
        let examples = self.loader.next_batch()?;
        let data_wait_s = self.loader.take_wait();
        let pb = collate_examples(&examples, &self.builder.facts.layout, self.builder.waypoint_dim(), self.device)?;
        let tokens = examples.iter().map(|e| e.sample.len() as u64).sum();
        let PlanningLosses { total: loss, parts, .. } = self.losses(&pb)?;
        Ok(MicroBatch { loss, parts, tokens, samples: examples.len() as u64, data_wait_s })
    }

    fn flops_per_token(&self) -> f64 {
        setup::dense_flops_per_token(&self.vs)
    }

    /// Every (training clip, valid current frame) pair once: the analogue of the paper's
    /// samples, one per annotated frame of a scene.
    fn samples_per_epoch(&self) -> Option<u64> {
        Some(self.n_train * self.builder.data.current_range(self.builder.facts.frames).len() as u64)
    }

    fn init_from(&mut self, path: &Path) -> Result<()> {
        let src = ModelDir::open(&init_source(path)?)?;
        load_weights(&self.vs, &src, Some(&self.builder.facts.layout))?;
        // A fine-tuning checkpoint also carries the heads: take them when present.
        let loaded = load_heads(&self.vs, &src, false)?;
        tracing::info!(from = %src.dir.display(), heads_loaded = loaded, "initial weights");
        Ok(())
    }

    fn evaluate(&mut self, step: u64, sink: Option<&mut MetricsSink>) -> Result<BTreeMap<String, f64>> {
        let examples = self.eval_examples()?;
        let pb = collate_examples(&examples, &self.builder.facts.layout, self.builder.waypoint_dim(), self.device)?;
        let PlanningLosses { parts, waypoints_BMO: wp, .. } = tch::no_grad(|| self.losses(&pb))?;
        let mut m: BTreeMap<String, f64> = parts.into_iter().map(|(k, v)| (format!("eval_{k}"), v.double_value(&[]))).collect();
        // Teacher-forced L2 (ground-truth frames and text in the sequence) of x, y.
        let d = (wp.narrow(2, 0, 2) - pb.target_BMO.narrow(2, 0, 2)).square().sum_dim_intlist(2, false, Kind::Float).sqrt();
        let l2 = (d * &pb.valid_BM).sum(Kind::Float) / pb.valid_BM.sum(Kind::Float).clamp_min(1.0);
        m.insert("eval_l2_teacher_forced".into(), l2.double_value(&[]));
        if let Some(s) = sink {
            for (k, v) in &m {
                s.scalar(&format!("eval/{k}"), step, *v)?;
            }
        }
        Ok(m)
    }

    fn state(&self) -> serde_json::Value {
        serde_json::json!({ "stream": self.loader.position() })
    }

    fn load_state(&mut self, state: &serde_json::Value) -> Result<()> {
        let pos: StreamPosition = serde_json::from_value(state["stream"].clone()).context("fine-tuning state has no `stream`")?;
        self.loader.restore(pos);
        Ok(())
    }
}
