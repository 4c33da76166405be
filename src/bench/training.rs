//! `pwm bench pretrain` and `pwm bench train`: one training step of the PWM transformer through
//! the engine's own pieces, timed.
//!
//! A step is what the engine's loop does for one micro-batch (src/engine/trainer.rs): zero the
//! flat gradient buffer → forward → loss → backward → bind gradients into the flat buffer →
//! global gradient norm (read on the host, the step's one sync point) → clip → AdamW step over
//! the flat buffer (fp32 master weights and moments when the parameters are bf16). The batch is
//! collated once and reused (no data loading in the timing).
//!
//! - `pretrain`: the video pretraining sequence (src/sequence/video.rs): `--frames` frames
//!   (paper 24) of 28 codes with a 448-code context frame once every 10 frames, DFL on the
//!   next-frame labels (the video task, 3 of every 5 pretraining batches and the longest).
//! - `train`: the nuScenes planning fine-tuning sequence (src/sequence/planning.rs, ≈1620
//!   tokens) through [`PlannerModel`] (Phi + command / ego / action-query heads) with the
//!   fine-tuning schedule's own loss ([`planning_losses`]: 0.1 · text CE + 0.3 · DFL + 1.0 ·
//!   trajectory L1).
//!
//! As in training, `lm_head` and the CE run at the supervised rows only
//! ([`crate::loss::sparse`]; `"logits": "supervised"` in the line); the PyTorch reference does
//! the same with `--sparse-logits` and projects every position by default.
//!
//! On the CPU at the paper size the optimizer is left out (forward + backward only; fp32
//! master weights and moments alone would take 18 GB), which the line says (`"optimizer":
//! "none"`).

use super::cuda_mem::MemProbe;
use super::flops::{layout, param_counts, train_flops_per_token};
use super::{emit, merge, round, time_back_to_back, time_steps, Ctx, Size};
use crate::loss::{dynamic_focal_loss_at, DflConfig};
use crate::model::{Phi, PhiConfig};
use crate::optim::{clip_factor, default_decay_rule, grad_norm, AdamW, AdamWParams, FlatParams, PipelinedStep, SLOT_ALIGN};
use crate::planner::config::{FinetuneData, FinetuneSchedule, HeadsConfig, PlanningStyle};
use crate::planner::example::{collate_examples, ExampleBuilder, PlanningBatch, PlanningExample, ShardFacts};
use crate::planner::PlannerModel;
use crate::schedule::finetune::planning_losses;
use crate::sequence::planning::{build_planning_sample, PlanningInput};
use crate::sequence::{build_video_sample, collate, Batch, VideoFrame, VideoSeqConfig};
use crate::text_tokenizer::TextTokenizer;
use crate::vocab::VocabLayout;
use crate::dist::overlap::OverlapReducer;
use crate::dist::{all_reduce_buckets, Communicator, NcclComm, SingleProcess};
use crate::engine::grad_overlap::{backward_reducing, reducer_over};
use crate::runtime::grad_hooks::GradReadyHooks;
use crate::runtime::param_gate;
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};
use tch::{nn, Device, Kind, Tensor};

/// Seed of every random draw (weights, codes, targets).
pub const SEED: u64 = 0;

/// The hyper-parameters of the step (nuScenes fine-tuning: AdamW 3e-5, betas 0.9 / 0.999,
/// weight decay 0.01, clip 4.0; pretraining uses lr 1e-4 and clip 1.0 — the speed is the same).
fn adamw_params() -> AdamWParams {
    AdamWParams { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
}

/// `--grad-reduce`: which data-parallel gradient reduction the step carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GradReduce {
    None,
    After,
    Overlap,
}

impl std::str::FromStr for GradReduce {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "none" => Ok(Self::None),
            "after" => Ok(Self::After),
            "overlap" => Ok(Self::Overlap),
            other => anyhow::bail!("--grad-reduce {other:?}: expected none, after or overlap"),
        }
    }
}

impl GradReduce {
    fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::After => "after backward",
            Self::Overlap => "during backward",
        }
    }
}

/// The engine's default bucket size (`dist.bucket_mb = 25`).
const BUCKET_BYTES: usize = 25 << 20;

/// A one-rank communicator for `--grad-reduce`: NCCL on CUDA (real all-reduce kernels on the
/// compute stream, as on several cards), the host no-op otherwise.
fn one_rank_comm(device: Device) -> Result<Box<dyn Communicator>> {
    Ok(match device {
        Device::Cuda(gpu) => Box::new(NcclComm::single(gpu, 600.0)?),
        _ => Box::new(SingleProcess),
    })
}

/// The engine's parameter handling: one flat buffer, gradients bound into one flat buffer, the
/// framework's AdamW (optional), and the gradient reduction of `--grad-reduce`.
pub struct FlatStep {
    pub flat: FlatParams,
    pub opt: Option<AdamW>,
    lr: f64,
    clip: f64,
    reduce: GradReduce,
    comm: Option<Box<dyn Communicator>>,
    overlap: Option<OverlapReducer>,
    /// The step beside the next forward (`PWM_OPTIMIZER_OVERLAP=1`, the engine's
    /// `optim.overlap_next_forward`).
    pipelined: Option<PipelinedStep>,
}

impl FlatStep {
    /// Lays out `vars` as the engine does (decayed first, aligned slots, no padding on one rank).
    pub fn new(vars: Vec<(String, Tensor)>, with_optimizer: bool, lr: f64, clip: f64) -> Result<Self> {
        let flat = FlatParams::adopt_padded(vars, default_decay_rule, 1, SLOT_ALIGN)?;
        let opt = with_optimizer.then(|| AdamW::new(adamw_params(), &flat.data, flat.decay_len, 0..flat.used_len(), false));
        Ok(Self { flat, opt, lr, clip, reduce: GradReduce::None, comm: None, overlap: None, pipelined: None })
    }

    /// Runs each AdamW step beside the next forward of a model of `layers` decoder layers when
    /// `PWM_OPTIMIZER_OVERLAP=1` (on `PWM_OPTIMIZER_OVERLAP_SMS` multiprocessors, default the
    /// config's 40) and the step can: a CUDA device, the fused AdamW.
    pub fn pipelined_if_asked(mut self, layers: i64) -> Result<Self> {
        let asked = crate::runtime::env_switch("PWM_OPTIMIZER_OVERLAP", crate::config::OptimConfig::default().overlap_next_forward);
        let fused = self.opt.as_ref().is_some_and(|o| o.fused) && crate::runtime::fused_ops::fused_available(self.flat.device());
        if asked && fused {
            let sms = match std::env::var("PWM_OPTIMIZER_OVERLAP_SMS") {
                Ok(v) => v.parse::<u32>().map_err(|_| anyhow::anyhow!("PWM_OPTIMIZER_OVERLAP_SMS={v}: expected a count of multiprocessors"))?,
                Err(_) => crate::config::OptimConfig::default().overlap_sms,
            };
            self.pipelined = Some(PipelinedStep::new(&self.flat, layers.max(0) as usize, self.flat.device(), sms)?);
            self.flat.zero_eagerly();
        }
        Ok(self)
    }

    /// Adds `reduce` to every step, over a one-rank communicator on `device`.
    pub fn reducing(mut self, reduce: GradReduce, device: Device) -> Result<Self> {
        if reduce != GradReduce::None {
            self.comm = Some(one_rank_comm(device)?);
        }
        if reduce == GradReduce::Overlap {
            if !GradReadyHooks::available() {
                anyhow::bail!("--grad-reduce overlap: this build has no gradient-hook shim (csrc/grad_hooks.cpp did not compile)");
            }
            self.overlap = Some(reducer_over(&mut self.flat, BUCKET_BYTES)?);
        }
        self.reduce = reduce;
        Ok(self)
    }

    /// Zeroes the flat gradients (before the forward, as the engine does; a step still in
    /// flight beside the forward zeroes them itself) and waits for what the forward reads first.
    pub fn zero(&mut self) -> Result<()> {
        if !param_gate::pending() {
            self.flat.zero_grads();
        }
        param_gate::wait_stage(0)
    }

    /// Backward of `loss`, then clip and step. Returns the loss, read with the gradient norm
    /// before the optimizer step as the engine's step reads them (`Engine::step`, one copy): the
    /// device then runs AdamW while the host returns, drops the step's graph and queues the next
    /// step. Read after the step, the device idled through that host work (0.7 ms a
    /// fine-tuning step on an H100, round 37's trace).
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<f64> {
        param_gate::join()?;
        match (&self.comm, &mut self.overlap) {
            (Some(comm), Some(reducer)) => backward_reducing(comm.as_ref(), reducer, &mut self.flat, loss)?,
            (Some(comm), None) => {
                loss.backward();
                self.flat.settle_grads()?;
                self.flat.bind_grads();
                all_reduce_buckets(comm.as_ref(), &mut self.flat.grad, BUCKET_BYTES)?;
            }
            _ => {
                loss.backward();
                self.flat.settle_grads()?;
                self.flat.bind_grads();
            }
        }
        let Some(opt) = &mut self.opt else { return Ok(loss.double_value(&[])) };
        let grad = self.flat.grad.narrow(0, 0, self.flat.used_len());
        // One copy for both values, as the engine reads them.
        let on_device = [grad_norm(&grad), loss.detach().to_kind(Kind::Float)];
        let host = Vec::<f64>::try_from(Tensor::f_stack(&on_device, 0)?.f_to_kind(Kind::Double)?)?;
        let factor = clip_factor(host[0], self.clip);
        match &self.pipelined {
            Some(p) => p.step(opt, self.lr, &grad, factor, &self.flat)?,
            None => opt.step(self.lr, &grad, factor, &self.flat.data)?,
        }
        Ok(host[1])
    }

    pub fn optimizer_name(&self) -> &'static str {
        let fused = self.opt.as_ref().is_some_and(|o| o.fused && crate::runtime::fused_ops::fused_available(self.flat.device()));
        match (&self.opt, self.flat.kind(), fused) {
            (None, _, _) => "none",
            (Some(_), Kind::Float, false) => "pwm AdamW (flat buffer, fp32)",
            (Some(_), Kind::Float, true) => "pwm AdamW (flat buffer, fp32, one fused kernel)",
            (Some(_), _, false) => "pwm AdamW (flat buffer, fp32 master + moments)",
            (Some(_), _, true) => "pwm AdamW (flat buffer, fp32 master + moments, one fused kernel)",
        }
    }

    /// Runs the AdamW step unfused (`--unfused-adamw`).
    pub fn unfused_adamw(mut self, unfused: bool) -> Self {
        if let Some(o) = &mut self.opt {
            o.fused = !unfused;
        }
        self
    }
}

fn random_codes(rng: &mut ChaCha8Rng, n: usize, codebook: u32) -> Vec<u32> {
    (0..n).map(|_| rng.gen_range(0..codebook)).collect()
}

/// The next frame: each code kept with probability `keep` (driving video changes little from
/// frame to frame; DFL weights the kept ones with β), else redrawn.
fn next_codes(rng: &mut ChaCha8Rng, prev: &[u32], codebook: u32, keep: f64) -> Vec<u32> {
    prev.iter().map(|&c| if rng.gen_bool(keep) { c } else { rng.gen_range(0..codebook) }).collect()
}

/// A random clip of `frames` frames with context frames where the video layout puts them.
pub fn random_clip(rng: &mut ChaCha8Rng, layout: &VocabLayout, seq: &VideoSeqConfig, frames: usize) -> Vec<VideoFrame> {
    let ctx_at = seq.context_frames(frames);
    let (nd, nc) = (layout.dynamic_codebook_size(), layout.context_codebook_size());
    let mut prev = random_codes(rng, seq.dynamic_tokens, nd);
    (0..frames)
        .map(|t| {
            if t > 0 {
                prev = next_codes(rng, &prev, nd, 0.6);
            }
            VideoFrame { dynamic: prev.clone(), context: ctx_at.contains(&t).then(|| random_codes(rng, seq.context_tokens, nc)) }
        })
        .collect()
}

/// The fields every training bench reports about its step loop.
fn step_fields(ctx: &Ctx, stepper: &FlatStep, timing: &super::Timing, last_loss: f64) -> Value {
    json!({
        "optimizer": stepper.optimizer_name(),
        // each AdamW step beside the next forward (PWM_OPTIMIZER_OVERLAP)
        "optimizer_overlap": stepper.pipelined.is_some(),
        "grad_reduce": stepper.reduce.name(),
        "logits": "supervised",
        // weight gradients added into the flat buffer by their own GEMMs (PWM_GRAD_INTO_SLOT)
        "grad_into_slot": crate::runtime::linear_grad::enabled(),
        // ... and q, k, v, fc1 of a block as one node summing their input gradients in its GEMMs
        "shared_input_grad": crate::runtime::linear_grad::shared_input_enabled(),
        // ... with the LM head's logits (and their gradient) in 16-byte aligned rows (PWM_ALIGN_ROWS)
        "aligned_rows": crate::runtime::linear_grad::enabled() && crate::runtime::linear_grad::aligns_rows(),
        "steps": ctx.steps,
        "warmup": ctx.warmup,
        "step_ms_min": round(timing.min(), 3),
        "step_ms_max": round(timing.max(), 3),
        "loss": round(last_loss, 4),
    })
}

/// The steps run back to back ([`time_back_to_back`]): the time a step takes in a training run,
/// where one step's optimizer may overlap the next one's forward.
fn back_to_back_fields(step_ms: f64, tokens: i64) -> Value {
    json!({ "step_ms_back_to_back": round(step_ms, 3), "tokens_per_s_back_to_back": round(tokens as f64 / (step_ms / 1e3), 1) })
}

fn training_line(ctx: &Ctx, cfg: &PhiConfig, named: &[(String, Tensor)], batch: i64, seq_len: i64, step_ms: f64, tokens: i64) -> Value {
    let (params, matmul_params) = param_counts(named);
    let tokens_per_s = tokens as f64 / (step_ms / 1e3);
    let tflops = tokens_per_s * train_flops_per_token(cfg, matmul_params, seq_len) / 1e12;
    merge(ctx.transformer_fields(), json!({
        "batch": batch,
        "seq_len": seq_len,
        "params": params,
        "step_ms": round(step_ms, 3),
        "tokens_per_s": round(tokens_per_s, 1),
        "tflops": round(tflops, 4),
        "mfu": ctx.peak_tflops().map(|p| round(tflops / p, 4)),
    }))
}

/// The model's variables in `kind` from the start (no fp32 copy first: at the paper size that
/// would be 6 GB more at build time).
fn var_store(ctx: &Ctx) -> nn::VarStore {
    tch::manual_seed(SEED as i64);
    let mut vs = nn::VarStore::new(ctx.device);
    if ctx.kind != Kind::Float {
        vs.set_kind(ctx.kind);
    }
    vs
}

/// Whether the step includes the optimizer: not at the paper size on the CPU.
pub(super) fn with_optimizer(ctx: &Ctx) -> bool {
    ctx.size != Size::Paper || ctx.device.is_cuda()
}

fn default_batch(ctx: &Ctx) -> i64 {
    ctx.batch.unwrap_or(if ctx.size == Size::Paper && !ctx.device.is_cuda() { 1 } else { 4 })
}

pub fn pretrain(ctx: &Ctx) -> Result<()> {
    let layout = layout(ctx.size);
    let cfg = ctx.model_config();
    let seq = VideoSeqConfig::default();
    let frames = ctx.frames.unwrap_or(24);
    let batch = default_batch(ctx);
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let samples = (0..batch).map(|_| build_video_sample(&layout, &seq, &random_clip(&mut rng, &layout, &seq, frames))).collect::<Result<Vec<_>>>()?;
    let b: Batch = collate(&samples, &layout, None, ctx.device)?;
    let seq_len = b.ids_BL.size()[1];
    let vs = var_store(ctx);
    let model = Phi::new(&vs.root(), &cfg)?;
    let named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    let mut stepper = FlatStep::new(named.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect(), with_optimizer(ctx), 1e-4, 1.0)?.reducing(ctx.grad_reduce, ctx.device)?.unfused_adamw(ctx.unfused_adamw).pipelined_if_asked(cfg.num_layers)?;
    let dfl = DflConfig::default();
    let mut probe = MemProbe::start(ctx.device);
    let mut last_loss = f64::NAN;
    let mut step = || {
        stepper.zero()?;
        let h_BLD = model.forward_batch(&model.embed(&b.ids_BL)?, &b.mask_B1LL, b.prefix.as_ref())?;
        let loss = dynamic_focal_loss_at(&h_BLD, |h| model.lm_head(h), &b.frame_rows, &dfl)?;
        last_loss = stepper.backward_step(&loss)?;
        Ok(())
    };
    let timing = time_steps(ctx, "step", Some(&mut probe), &mut step)?;
    let back_to_back = time_back_to_back(ctx, &mut step)?;
    let line = merge(training_line(ctx, &cfg, &named, batch, seq_len, timing.median(), batch * seq_len), back_to_back_fields(back_to_back, batch * seq_len));
    let extra = json!({
        "frames": frames,
        "context_every": seq.context_every,
        "task": "video (DFL)",
    });
    emit("pretrain", &ctx.device_name, merge(merge(merge(line, extra), step_fields(ctx, &stepper, &timing, last_loss)), probe.finish()));
    Ok(())
}

/// Geometry of the nuScenes planning sequence (docs/MODEL.md §7, public code).
pub struct NuscenesLayout {
    pub prompt: usize,
    pub history: usize,
    /// Forecast frames (the future block holds one more: the input-only seed frame).
    pub future: usize,
    pub answer: usize,
    pub num_act: usize,
    pub waypoints: usize,
    pub ego_dim: usize,
}

impl Default for NuscenesLayout {
    fn default() -> Self {
        Self { prompt: 28, history: 11, future: 11, answer: 20, num_act: 7, waypoints: 6, ego_dim: PlanningStyle::Nuscenes.ego_dim() }
    }
}

/// Random text ids that are never `<|endoftext|>` (the sot/eot id).
fn random_text(rng: &mut ChaCha8Rng, layout: &VocabLayout, n: usize) -> Vec<u32> {
    let eot = layout.eot();
    (0..n).map(|_| loop {
        let t = rng.gen_range(0..layout.text_vocab_size());
        if t != eot {
            break t;
        }
    })
    .collect()
}

/// A random nuScenes planning example (the fine-tuning sequence around random codes).
pub fn planning_example(rng: &mut ChaCha8Rng, layout: &VocabLayout, nl: &NuscenesLayout, index: u64) -> Result<PlanningExample> {
    let seq = VideoSeqConfig::default();
    let (nd, nc) = (layout.dynamic_codebook_size(), layout.context_codebook_size());
    let prompt = random_text(rng, layout, nl.prompt);
    let answer = random_text(rng, layout, nl.answer);
    let hist_ctx = random_codes(rng, seq.context_tokens, nc);
    let cur_ctx = random_codes(rng, seq.context_tokens, nc);
    let mut prev = random_codes(rng, seq.dynamic_tokens, nd);
    let mut frames = Vec::with_capacity(nl.history + nl.future + 1);
    for _ in 0..nl.history + nl.future + 1 {
        frames.push(prev.clone());
        prev = next_codes(rng, &prev, nd, 0.6);
    }
    let (history, future) = frames.split_at(nl.history);
    let input = PlanningInput {
        system_prompt: &prompt,
        history_context: &hist_ctx,
        history,
        current_context: &cur_ctx,
        with_ego: true,
        answer: Some(&answer),
        future,
        num_act: nl.num_act,
        num_queries: nl.waypoints,
    };
    let (sample, slots) = build_planning_sample(layout, &input)?;
    let target = (0..nl.waypoints * 2).map(|k| (k / 2 + 1) as f32 * if k % 2 == 0 { 2.0 } else { rng.gen_range(-0.2..0.2) }).collect();
    Ok(PlanningExample {
        sample,
        slots,
        clip: index,
        current: nl.history,
        command: rng.gen_range(0..3),
        ego: (0..nl.ego_dim).map(|_| rng.gen_range(-1.0..1.0)).collect(),
        target,
        target_valid: vec![true; nl.waypoints],
    })
}

/// The planner through the fine-tuning schedule's own constructor ([`PlannerModel::new`]: Phi
/// + heads at the paper's widths, or 64 for the tiny model) on `vs`, for the nuScenes style.
pub fn planner_model(vs: &nn::VarStore, cfg: &PhiConfig, size: Size, nl: &NuscenesLayout, layout: &VocabLayout) -> Result<PlannerModel> {
    let seq = VideoSeqConfig::default();
    let facts = ShardFacts { layout: *layout, frames: 40, context_tokens: seq.context_tokens, dynamic_tokens: seq.dynamic_tokens, fps: 12, waypoints: nl.waypoints, real: None };
    let data = FinetuneData { style: PlanningStyle::Nuscenes, waypoints: nl.waypoints, num_act: nl.num_act, history_frames: nl.history, future_frames: nl.future, ..FinetuneData::default() };
    let heads = match size {
        Size::Paper => HeadsConfig::default(),
        Size::Tiny => HeadsConfig { ego_hidden: 64, action_hidden: 64, ..HeadsConfig::default() },
    };
    let sched = FinetuneSchedule { heads, ..FinetuneSchedule::default() };
    // The builder encodes the system prompt; the benchmark builds its own random prompt.
    let text = TextTokenizer::train_word_level(["the ego vehicle keeps straight"], 16)?;
    let builder = ExampleBuilder::new(facts, data, sched, &text)?;
    PlannerModel::new(&vs.root(), cfg, &builder)
}

/// The collated batch of `pwm bench train` (seeded): also what `pwm bench attention` attends over.
pub(super) fn train_batch(ctx: &Ctx) -> Result<PlanningBatch> {
    let layout = layout(ctx.size);
    let nl = NuscenesLayout::default();
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let examples = (0..default_batch(ctx) as u64).map(|i| planning_example(&mut rng, &layout, &nl, i)).collect::<Result<Vec<_>>>()?;
    collate_examples(&examples, &layout, 2, ctx.device)
}

pub fn train(ctx: &Ctx) -> Result<()> {
    let layout = layout(ctx.size);
    let cfg = ctx.model_config();
    let nl = NuscenesLayout::default();
    let batch = default_batch(ctx);
    let pb = train_batch(ctx)?;
    let seq_len = pb.batch.ids_BL.size()[1];
    let vs = var_store(ctx);
    let model = planner_model(&vs, &cfg, ctx.size, &nl, &layout)?;
    let named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    let mut stepper = FlatStep::new(named.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect(), with_optimizer(ctx), 3e-5, 4.0)?.reducing(ctx.grad_reduce, ctx.device)?.unfused_adamw(ctx.unfused_adamw).pipelined_if_asked(cfg.num_layers)?;
    // The schedule's defaults are the nuScenes weights with DFL on.
    let sched = FinetuneSchedule::default();
    let mut probe = MemProbe::start(ctx.device);
    let mut last_loss = f64::NAN;
    let mut step = || {
        stepper.zero()?;
        let loss = planning_losses(&model, &pb, &sched, nl.future)?.total;
        last_loss = stepper.backward_step(&loss)?;
        Ok(())
    };
    let timing = time_steps(ctx, "step", Some(&mut probe), &mut step)?;
    let back_to_back = time_back_to_back(ctx, &mut step)?;
    let line = merge(training_line(ctx, &cfg, &named, batch, seq_len, timing.median(), batch * seq_len), back_to_back_fields(back_to_back, batch * seq_len));
    let extra = json!({
        "layout": "nuscenes",
        "history_frames": nl.history,
        "future_frames": nl.future,
        "answer_tokens": nl.answer,
        "waypoints": nl.waypoints,
        "losses": format!("{} text CE + {} DFL + {} trajectory L1", sched.weight_text, sched.weight_video, sched.weight_traj),
    });
    emit("train", &ctx.device_name, merge(merge(merge(line, extra), step_fields(ctx, &stepper, &timing, last_loss)), probe.finish()));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::sparse::tests::{assert_same, value_and_grads};
    use crate::loss::{dynamic_focal_loss, shifted_cross_entropy};
    use crate::planner::example::trajectory_l1;
    use tch::Device;

    #[test]
    fn timed_planning_loss_equals_the_dense_formula() {
        let (layout, cfg, nl) = (layout(Size::Tiny), super::super::flops::model_config(Size::Tiny), NuscenesLayout::default());
        let mut rng = ChaCha8Rng::seed_from_u64(SEED);
        let examples = (0..2).map(|i| planning_example(&mut rng, &layout, &nl, i)).collect::<Result<Vec<_>>>().unwrap();
        let pb = collate_examples(&examples, &layout, 2, Device::Cpu).unwrap();
        tch::manual_seed(SEED as i64);
        let vs = nn::VarStore::new(Device::Cpu);
        let model = planner_model(&vs, &cfg, Size::Tiny, &nl, &layout).unwrap();
        let sched = FinetuneSchedule::default();
        let dense = value_and_grads(&vs, || {
            let (logits, wp) = model.forward(&pb).unwrap();
            let b = &pb.batch;
            trajectory_l1(&wp, &pb.target_BMO, &pb.valid_BM).unwrap()
                + shifted_cross_entropy(&logits, &b.text_labels_BL).unwrap() * sched.weight_text
                + dynamic_focal_loss(&logits, &b.frame_labels_BL, &b.unchanged_BL, &b.frame_code_BL, &sched.frame_loss()).unwrap() * sched.weight_video
        });
        let sparse = value_and_grads(&vs, || planning_losses(&model, &pb, &sched, nl.future).unwrap().total);
        assert_same("fine-tuning loss", dense, sparse);
    }
}
