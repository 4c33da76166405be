//! The step loop. [`Engine::run`] reads as the recipe: restore (resume or start fresh), then per
//! step: get batch → forward → loss → backward ([`Engine::forward_backward`]) → reduce → check →
//! clip → step ([`Engine::step`]) → log ([`Engine::log_step`]) → evaluate → maybe checkpoint
//! ([`Engine::maybe_checkpoint`]).

use crate::runtime::{is_set, param_gate, peak_host_mem_gib, seed_micro_batch};
use super::state::{self, TrainerState};
use super::task::Task;
use super::throughput::ThroughputWindow;
use crate::checkpoint::{find_resume_point, AsyncSaver, CheckpointStore, ResumePoint, SaveRequest};
use crate::config::{Config, NonFinite};
use crate::dist::overlap::OverlapReducer;
use crate::dist::Communicator;
use crate::file_names::EXTRA_FILE;
use crate::observe::profiler::ProfileWindow;
use crate::observe::{peak_tflops, MetricsSink, Progress, StepRecord};
use crate::optim::{clip_factor, default_decay_rule, grad_norm, AdamW, AdamWParams, FlatParams, LossScaler, LrCurve, PipelinedStep, SLOT_ALIGN};
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;
use tch::{Kind, Tensor};
use tracing::{info, warn};

/// How a run ended.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// Optimizer steps completed.
    pub step: u64,
    /// The run stopped before `train.steps` (`train.stop_at` or preemption) with a checkpoint.
    pub stopped_early: bool,
    /// Mean loss of the last step.
    pub last_loss: f64,
    pub last_checkpoint: Option<PathBuf>,
    /// The last evaluation's metrics.
    pub eval: BTreeMap<String, f64>,
    /// The run directory's checkpoint was already at `train.steps`: nothing was trained.
    pub already_complete: bool,
}

/// Everything the loop needs besides the task.
pub struct Engine<'a> {
    pub cfg: &'a Config,
    pub run_dir: &'a Path,
    pub comm: &'a dyn Communicator,
    /// Set by SIGTERM/SIGUSR1.
    pub preempt: &'a AtomicBool,
    /// Name of the compute device (for the MFU peak table).
    pub device_name: String,
}

/// What the optimizer trains: the flat parameter buffer, AdamW over this rank's shard of it,
/// and the counters that go into a checkpoint.
struct Training {
    flat: FlatParams,
    opt: AdamW,
    ts: TrainerState,
    /// ZeRO-1: each rank keeps the optimizer state of one equal slice of the (padded) buffer.
    zero1: bool,
    /// `dist.overlap_grad_reduce`: reduces gradient buckets during the last backward of a step.
    overlap: Option<OverlapReducer>,
    /// `optim.overlap_next_forward`: the step runs beside the next forward.
    pipelined: Option<PipelinedStep>,
}

/// This rank's sums over the micro-batches of one step, still on the device.
struct LocalSums {
    loss: Tensor,
    /// Each part is averaged over the micro-batches that carry it (in a task mix, a task's loss
    /// appears in only some of them): (sum, count).
    parts: BTreeMap<String, (Tensor, u32)>,
    tokens: u64,
    samples: u64,
    data_wait_s: f64,
}

/// [`LocalSums`] read to the host.
struct HostSums {
    loss: f64,
    parts: BTreeMap<String, (f64, u32)>,
    tokens: u64,
    samples: u64,
    data_wait_s: f64,
}

/// This rank's gradient norm and its loss sums, read from the device in one copy: every host
/// read waits for the device, and the host then takes a while to issue the next call (about
/// 0.25 ms a read on an H100 in round 41's trace, benches/RESULTS.md), with the device idle.
fn read_step_values(grad: &Tensor, local: LocalSums) -> Result<(f64, HostSums)> {
    let mut on_device = vec![grad_norm(grad), local.loss];
    on_device.extend(local.parts.values().map(|(sum, _)| sum.shallow_clone()));
    let host = Vec::<f64>::try_from(Tensor::f_stack(&on_device, 0)?.f_to_kind(Kind::Double)?)?;
    let parts = local.parts.into_iter().zip(&host[2..]).map(|((name, (_, n)), &sum)| (name, (sum, n))).collect();
    Ok((host[0], HostSums { loss: host[1], parts, tokens: local.tokens, samples: local.samples, data_wait_s: local.data_wait_s }))
}

/// The pipelined optimizer step when `optim.overlap_next_forward` asks for it and the run allows
/// it (a CUDA device with the fused step, no ZeRO-1, a task whose forward waits layer by layer);
/// otherwise None, saying why when it was asked for. The decision depends only on the config,
/// the build and the task, so all ranks take the same one.
fn pipelined_step(cfg: &Config, flat: &FlatParams, zero1: bool, task: &dyn Task) -> Result<Option<PipelinedStep>> {
    let o = &cfg.optim;
    if !o.overlap_next_forward {
        return Ok(None);
    }
    let device = flat.device();
    let why_not = if !device.is_cuda() || !crate::runtime::fused_ops::fused_available(device) {
        Some("it needs a CUDA device with pwm's fused kernels")
    } else if !o.fused {
        Some("it needs the fused AdamW step (optim.fused = true)")
    } else if zero1 {
        Some("ZeRO-1 steps one shard and then gathers the parameters")
    } else if task.overlappable_layers().is_none() {
        Some("this schedule's forward does not wait for its parameters layer by layer")
    } else {
        None
    };
    if let Some(why) = why_not {
        warn!("optim.overlap_next_forward is ignored: {why}; the step runs after backward");
        return Ok(None);
    }
    let layers = task.overlappable_layers().unwrap_or(0);
    info!(layers, sms = o.overlap_sms, "each optimizer step runs beside the next forward (optim.overlap_next_forward)");
    PipelinedStep::new(flat, layers, device, o.overlap_sms).map(Some)
}

/// One finished step, with values averaged (losses) or summed (tokens, samples) over ranks.
struct StepOutput {
    loss: f64,
    losses: BTreeMap<String, f64>,
    grad_norm: f64,
    lr: f64,
    tokens: u64,
    samples: u64,
    /// This rank's data wait.
    data_wait_s: f64,
}

impl Engine<'_> {
    /// Trains `task` to `train.steps` (or `train.stop_at`), resuming when the run directory
    /// holds a checkpoint.
    pub fn run(&self, task: &mut dyn Task) -> Result<RunOutcome> {
        let cfg = self.cfg;
        let rank = self.comm.rank();
        let store = CheckpointStore::new(self.run_dir, cfg.checkpoint.keep);
        let (mut t, resumed) = self.restore(&store, task)?;

        let lr_curve = LrCurve::from_config(&cfg.optim, cfg.train.steps);
        let mut sink = if rank == 0 { Some(MetricsSink::open(self.run_dir, cfg.logging.tensorboard, t.ts.step)?) } else { None };
        let progress = Progress::new(&cfg.run.name, cfg.train.steps, cfg.logging.progress && rank == 0);
        progress.set_position(t.ts.step);
        let stop_at = if cfg.train.stop_at > 0 { cfg.train.stop_at.min(cfg.train.steps) } else { cfg.train.steps };
        let already_complete = resumed && t.ts.step == cfg.train.steps;
        let mut outcome = RunOutcome { step: t.ts.step, stopped_early: false, last_loss: f64::NAN, last_checkpoint: None, eval: BTreeMap::new(), already_complete };
        let mut window = ThroughputWindow::new(peak_tflops(&self.device_name), task.flops_per_token(), self.comm.world_size());
        let mut profile = ProfileWindow::new(&cfg.logging.profile_steps, self.run_dir, rank, t.flat.device())?;
        let mut saver = AsyncSaver::new(t.flat.device());
        if cfg.checkpoint.async_save {
            // Pin the snapshot's host buffers while the first steps run (the shapes of a save
            // are fixed; the task's extra tensors, if any, get theirs at the first save).
            saver.prepare(&state::payload(rank, &t.flat, &t.opt, Vec::new(), t.zero1))?;
        }

        while t.ts.step < stop_at {
            profile.before_step(t.ts.step + 1);
            let out = self.step(&mut t, task, &lr_curve)?;
            outcome.step = t.ts.step;
            outcome.last_loss = out.loss;
            progress.set_position(t.ts.step);
            progress.set_message(format!("loss {:.4}", out.loss));
            window.add(out.tokens, out.samples, out.data_wait_s);

            let step = t.ts.step;
            if step % cfg.train.log_every.max(1) == 0 || step == stop_at || step == 1 {
                self.log_step(&out, &t.ts, &mut window, sink.as_mut(), &progress)?;
            }
            profile.after_step(step);
            if (cfg.train.eval_every > 0 && step % cfg.train.eval_every == 0) || step == cfg.train.steps {
                outcome.eval = self.evaluate(step, task, sink.as_mut())?;
            }
            if self.maybe_checkpoint(&store, &mut saver, &t, task, step == stop_at, &mut outcome)? {
                break;
            }
        }
        progress.finish();
        param_gate::join()?;
        if t.ts.step < cfg.train.steps && !outcome.stopped_early {
            outcome.stopped_early = true;
            info!("stopped at step {} (train.stop_at); the same command resumes", t.ts.step);
        }
        Ok(outcome)
    }

    /// Packs the task's parameters into the flat buffer and builds the optimizer, then restores
    /// both (and the task) from the newest valid checkpoint, or starts fresh: from
    /// `checkpoint.init_from` when set, with every rank on rank 0's initial weights. Returns
    /// whether it resumed.
    fn restore(&self, store: &CheckpointStore, task: &mut dyn Task) -> Result<(Training, bool)> {
        let cfg = self.cfg;
        let world = self.comm.world_size();
        let resume = find_resume_point(store, &cfg.checkpoint)?;
        if resume.is_none() && !cfg.checkpoint.init_from.is_empty() {
            info!("fresh run: initial weights from {}", cfg.checkpoint.init_from);
            task.init_from(Path::new(&cfg.checkpoint.init_from))?;
        }

        let zero1 = cfg.dist.zero1 && world > 1;
        let mut flat = FlatParams::adopt_padded(task.named_parameters(), default_decay_rule, world as i64, SLOT_ALIGN)?;
        // Every backward of the run, the first of this process included, then accumulates into
        // the flat buffer the same way. Bound only after the first backward, that one would
        // take other kernels (a weight's gradient written to a temporary and copied, instead
        // of added into its slot by the GEMM: other roundings in bf16), so a resumed run would
        // part from the uninterrupted one at its first step.
        if crate::runtime::grad_hooks::GradReadyHooks::available() {
            flat.preset_grads()?;
        } else if crate::runtime::linear_grad::enabled() && flat.kind() != Kind::Float {
            warn!("this build has no gradient-hook shim (csrc/grad_hooks.cpp): a resumed {:?} run will not be bit-identical to an uninterrupted one", flat.kind());
        }
        // Before the first collective whose size depends on the config.
        super::agreement::check_ranks_agree(self.comm, cfg, &flat, &state::layout_digest(&flat))?;
        if resume.is_none() {
            self.comm.broadcast(&mut flat.data, 0)?;
        }
        let shard = if zero1 {
            let r = crate::dist::shard_range(flat.padded_len() as usize, world, self.comm.rank());
            r.start as i64..r.end as i64
        } else {
            0..flat.used_len()
        };
        let mut opt = AdamW::new(AdamWParams::from(&cfg.optim), &flat.data, flat.decay_len, shard, zero1);
        opt.fused = cfg.optim.fused;
        let o = &cfg.optim;
        let fp16 = flat.kind() == Kind::Half;
        let ts = TrainerState {
            scaler: Some(LossScaler::new(fp16, o.loss_scale_init, o.loss_scale_growth_interval, o.loss_scale_backoff)),
            layout_digest: state::layout_digest(&flat),
            param_dtype: format!("{:?}", flat.kind()),
            ..Default::default()
        };
        info!("{} trainable parameters ({:?}), world size {world}", flat.param_count(), flat.kind());

        let overlap = super::grad_overlap::reducer_for(cfg, self.comm, &mut flat, zero1)?;
        let pipelined = pipelined_step(cfg, &flat, zero1, task)?;
        if pipelined.is_some() {
            // Its step zeroes the gradients; the GEMMs then add in every step alike.
            flat.zero_eagerly();
        }
        let mut t = Training { flat, opt, ts, zero1, overlap, pipelined };
        match &resume {
            Some(rp) => self.resume(store, rp, &mut t, task)?,
            None => info!("fresh run in {}", self.run_dir.display()),
        }
        Ok((t, resume.is_some()))
    }

    /// Loads weights, optimizer state, counters and the task's state from `rp`, after checking
    /// that the config's changes since that checkpoint keep the resume meaningful. Checkpoints
    /// newer than `rp` (a rewind, or a fallback past damaged ones) are moved aside, so the
    /// branch trained now is the one the next plain start resumes.
    fn resume(&self, store: &CheckpointStore, rp: &ResumePoint, t: &mut Training, task: &mut dyn Task) -> Result<()> {
        let cfg = self.cfg;
        for (dir, why) in &rp.skipped {
            warn!("skipping damaged checkpoint {}: {why}", dir.display());
        }
        crate::checkpoint::check_resume_changes(&rp.manifest.config, rp.manifest.world_size, cfg, self.comm.world_size())
            .map_err(|e| anyhow::anyhow!("{}: {e:#}", rp.dir.display()))?;
        let saved: TrainerState = serde_json::from_value(rp.manifest.trainer.clone())
            .map_err(|e| anyhow::anyhow!("{}: trainer state: {e}", rp.dir.display()))?;
        let Some(layout) = state::saved_layout(&t.flat, &saved.layout_digest) else {
            bail!("{}: parameter layout differs from this model (was the config changed?)", rp.dir.display());
        };
        state::load_model(&rp.dir, &rp.manifest, &t.flat)?;
        state::load_optimizer(&rp.dir, &rp.manifest, &t.flat, &mut t.opt, saved.adam_step, layout)?;
        task.load_state(self.rank_state(rp)?)?;
        if rp.manifest.tensors.contains_key(EXTRA_FILE) || rp.manifest.files.contains_key(EXTRA_FILE) {
            let extra = crate::io::safetensors::load_all(&rp.dir.join(EXTRA_FILE))?;
            task.load_extra_tensors(&extra)?;
        }
        let fresh = std::mem::take(&mut t.ts);
        t.ts = TrainerState { layout_digest: fresh.layout_digest, param_dtype: fresh.param_dtype, ..saved };
        if t.ts.step > cfg.train.steps {
            bail!(
                "{} is at step {}, past train.steps = {}: raise train.steps to train on, or rewind with checkpoint.resume_step",
                rp.dir.display(),
                t.ts.step,
                cfg.train.steps
            );
        }
        info!("resumed from {} (step {})", rp.dir.display(), t.ts.step);
        if self.comm.rank() == 0 {
            if let Some((aside, steps)) = store.set_aside_newer_than(rp.manifest.step)? {
                warn!("moved the newer checkpoints (steps {steps:?}) to {}: this run continues from step {} and the next start resumes its branch", aside.display(), rp.manifest.step);
            }
        }
        Ok(())
    }

    /// This rank's task state in `rp`, resharded when the world size changed. Task states hold
    /// global stream positions (identical on every rank), which is what lets a run saved on N
    /// ranks resume on M; anything rank-specific cannot convert.
    fn rank_state<'m>(&self, rp: &'m ResumePoint) -> Result<&'m serde_json::Value> {
        let (rank, world) = (self.comm.rank(), self.comm.world_size());
        let m = &rp.manifest;
        if m.world_size == world {
            return Ok(&m.ranks[rank]);
        }
        if m.ranks.windows(2).all(|w| w[0] == w[1]) {
            info!("resharding: checkpoint saved with {} ranks, resuming with {world}", m.world_size);
            return Ok(&m.ranks[0]);
        }
        bail!("{} was saved with {} ranks whose data positions differ; they cannot be converted to {world} ranks", rp.dir.display(), m.world_size)
    }

    /// One optimizer step: the micro-batches, the reduction over ranks, the non-finite check,
    /// then clip and step (unless refused); advances the counters either way.
    fn step(&self, t: &mut Training, task: &mut dyn Task, lr_curve: &LrCurve) -> Result<StepOutput> {
        let step = t.ts.step;
        let lr = lr_curve.lr(step);
        let scale = t.ts.scaler.as_ref().map(|s| s.scale()).unwrap_or(1.0);
        let local = self.forward_backward(&mut t.flat, t.overlap.as_mut(), task, step, scale)?;

        // reduce: sum gradients over ranks (already done when it overlapped backward). The
        // average over ranks and the loss scale's removal are the factor `unscale`, which the
        // norm takes into account and the optimizer applies as it reads the gradient.
        let summed = t.overlap.is_some();
        let grad = self.reduce_gradients(&mut t.flat, &t.opt.shard, t.zero1, summed)?;
        let unscale = 1.0 / (scale * self.comm.world_size() as f64);
        // This host read of the norm and the loss is the step's one sync point: the non-finite
        // decision needs it.
        let (local_norm, local) = read_step_values(&grad, local)?;
        let norm = self.global_norm(local_norm, t.zero1)? * unscale;
        let out = self.reduce_sums(local, norm, lr)?;

        if self.accept(&mut t.ts, step, out.loss, norm)? {
            let clip = clip_factor(norm, self.cfg.optim.clip_norm);
            match &t.pipelined {
                Some(p) => p.step(&mut t.opt, lr, &grad, unscale * clip, &t.flat)?,
                None => t.opt.step(lr, &grad, unscale * clip, &t.flat.data)?,
            }
            if t.zero1 {
                // Every rank stepped its slice; gather the updated parameters everywhere.
                crate::dist::all_gather_flat(self.comm, &mut t.flat.data)?;
            }
            task.after_step(step)?;
        }
        t.ts.adam_step = t.opt.step;
        t.ts.step += 1;
        t.ts.tokens_seen += out.tokens;
        t.ts.samples_seen += out.samples;
        Ok(out)
    }

    /// get batch → forward → loss → backward, over the micro-batches of optimizer step `step`;
    /// gradients accumulate in the flat gradient buffer. With `overlap`, the last backward also
    /// sums them over ranks, bucket by bucket.
    fn forward_backward(&self, flat: &mut FlatParams, mut overlap: Option<&mut OverlapReducer>, task: &mut dyn Task, step: u64, scale: f64) -> Result<LocalSums> {
        let (accum, rank) = (self.cfg.train.grad_accum, self.comm.rank());
        // A step still in flight beside this forward zeroes the gradients itself, behind its
        // reads of them; the forward waits for what it reads before the first layer.
        if !param_gate::pending() {
            flat.zero_grads();
        }
        param_gate::wait_stage(0)?;
        let mut sums = LocalSums { loss: Tensor::zeros([], (Kind::Float, flat.device())), parts: BTreeMap::new(), tokens: 0, samples: 0, data_wait_s: 0.0 };
        for micro in 0..accum {
            seed_micro_batch(self.cfg.run.seed, step, micro, rank);
            let mb = task.micro_batch(step, micro)?;
            let scaled = &mb.loss * (scale / accum as f64);
            param_gate::join()?;
            match overlap.as_deref_mut().filter(|_| micro + 1 == accum) {
                Some(reducer) => super::grad_overlap::backward_reducing(self.comm, reducer, flat, &scaled)?,
                None => scaled.backward(),
            }
            flat.settle_grads()?;
            flat.bind_grads();
            sums.loss += mb.loss.detach().to_kind(Kind::Float);
            for (k, v) in mb.parts {
                let v = v.detach().to_kind(Kind::Float);
                let e = sums.parts.entry(k).or_insert_with(|| (Tensor::zeros([], (Kind::Float, v.device())), 0));
                e.0 += v;
                e.1 += 1;
            }
            sums.tokens += mb.tokens;
            sums.samples += mb.samples;
            sums.data_wait_s += mb.data_wait_s;
        }
        Ok(sums)
    }

    /// Averages the loss and its parts, and sums tokens and samples, over ranks (one small
    /// all-reduce of host values).
    fn reduce_sums(&self, local: HostSums, grad_norm: f64, lr: f64) -> Result<StepOutput> {
        let (accum, world) = (self.cfg.train.grad_accum as f64, self.comm.world_size() as f64);
        let mut host = vec![local.loss / accum, local.tokens as f64, local.samples as f64];
        host.extend(local.parts.values().map(|(sum, n)| sum / *n as f64));
        let global = self.comm.all_reduce_f64(&host)?;
        let losses = local.parts.into_keys().zip(global[3..].iter().map(|v| v / world)).collect();
        Ok(StepOutput {
            loss: global[0] / world,
            losses,
            grad_norm,
            lr,
            tokens: global[1] as u64,
            samples: global[2] as u64,
            data_wait_s: local.data_wait_s,
        })
    }

    /// check: a non-finite loss or gradient norm refuses the step on every rank alike (fp16:
    /// the loss scaler backs off; otherwise `optim.nonfinite` stops the run or skips the step).
    /// Returns whether the step is taken.
    fn accept(&self, ts: &mut TrainerState, step: u64, loss: f64, norm: f64) -> Result<bool> {
        let o = &self.cfg.optim;
        let finite = loss.is_finite() && norm.is_finite();
        if ts.scaler.as_mut().is_some_and(|s| s.update(finite)) {
            warn!("step {}: fp16 overflow, loss scale now {}", step + 1, ts.scaler.as_ref().map(|s| s.scale()).unwrap_or(1.0));
            return Ok(false);
        }
        if finite {
            return Ok(true);
        }
        if o.nonfinite == NonFinite::Stop {
            bail!("step {}: non-finite loss ({loss}) or gradient norm ({norm}); stopping (optim.nonfinite = \"stop\"; \"skip\" skips up to optim.max_skips steps)", step + 1);
        }
        ts.skipped_steps += 1;
        if ts.skipped_steps > o.max_skips {
            bail!("step {}: {} non-finite steps skipped, more than optim.max_skips = {}", step + 1, ts.skipped_steps, o.max_skips);
        }
        warn!("step {}: non-finite loss ({loss}) or gradient norm ({norm}); step skipped ({} so far)", step + 1, ts.skipped_steps);
        Ok(false)
    }

    /// log: one record (metrics.jsonl, TensorBoard) with the throughput of the window since the
    /// last logged step, and one log line.
    fn log_step(&self, out: &StepOutput, ts: &TrainerState, window: &mut ThroughputWindow, sink: Option<&mut MetricsSink>, progress: &Progress) -> Result<()> {
        let rates = window.take();
        let record = StepRecord {
            step: ts.step,
            loss: out.loss,
            losses: out.losses.clone(),
            grad_norm: out.grad_norm,
            lr: out.lr,
            tokens_per_s: rates.tokens_per_s,
            samples_per_s: rates.samples_per_s,
            step_time_s: rates.step_time_s,
            data_wait_s: rates.data_wait_s,
            peak_mem_gib: peak_host_mem_gib(),
            mfu: rates.mfu,
            tokens_seen: ts.tokens_seen,
            samples_seen: ts.samples_seen,
            skipped_steps: ts.skipped_steps,
            extra: BTreeMap::new(),
        };
        if let Some(s) = sink {
            s.record(&record)?;
        }
        let (loss, lr, grad_norm, tokens_per_s) = (out.loss, out.lr, out.grad_norm, rates.tokens_per_s);
        if self.cfg.logging.progress && self.comm.rank() == 0 {
            progress.println(&format!("step {:>6}/{} loss {loss:.4} lr {lr:.3e} gnorm {grad_norm:.3} tok/s {tokens_per_s:.0}", ts.step, self.cfg.train.steps));
        }
        info!(step = ts.step, loss, lr, grad_norm, tokens_per_s, "train");
        Ok(())
    }

    /// The task's evaluation after step `step`, logged and recorded.
    fn evaluate(&self, step: u64, task: &mut dyn Task, mut sink: Option<&mut MetricsSink>) -> Result<BTreeMap<String, f64>> {
        param_gate::join()?;
        let metrics = task.evaluate(step, sink.as_deref_mut())?;
        if !metrics.is_empty() {
            info!(step, metrics = ?metrics, "eval");
            if let Some(s) = sink {
                s.record_eval(step, &metrics)?;
            }
        }
        Ok(metrics)
    }

    /// maybe checkpoint: on cadence, at the last step of this run (`last`), or when preempted.
    /// A save written in the background commits here, at the first step boundary after its
    /// writers finish. Returns true when a preemption signal ends the run here.
    fn maybe_checkpoint(&self, store: &CheckpointStore, saver: &mut AsyncSaver, t: &Training, task: &dyn Task, last: bool, outcome: &mut RunOutcome) -> Result<bool> {
        if let Some(dir) = saver.poll(store, self.comm)? {
            outcome.last_checkpoint = Some(dir);
        }
        let every = self.cfg.checkpoint.every;
        let preempted = self.preempted()?;
        if (every > 0 && t.ts.step.is_multiple_of(every)) || last || preempted {
            if let Some(dir) = self.save(store, saver, t, task, last || preempted)? {
                outcome.last_checkpoint = Some(dir);
            }
        }
        if preempted {
            warn!("preemption signal: checkpoint committed at step {}, exiting", t.ts.step);
            outcome.stopped_early = true;
        }
        Ok(preempted)
    }

    /// The gradient of the optimizer's shard summed over ranks: all-reduced in buckets (or,
    /// under ZeRO-1, reduce-scattered to the shard); still to be divided by world size and loss
    /// scale, which the optimizer does as it reads it. `summed`: the sum over ranks was already
    /// taken during backward.
    fn reduce_gradients(&self, flat: &mut FlatParams, shard: &std::ops::Range<i64>, zero1: bool, summed: bool) -> Result<Tensor> {
        let world = self.comm.world_size();
        Ok(if zero1 {
            let mut s = Tensor::zeros([shard.end - shard.start], (flat.kind(), flat.device()));
            crate::dist::reduce_scatter_flat(self.comm, &flat.grad, &mut s)?;
            s
        } else {
            if world > 1 && !summed {
                crate::dist::all_reduce_buckets(self.comm, &mut flat.grad, crate::dist::bucket_bytes(&self.cfg.dist)?)?;
            }
            flat.grad.narrow(0, shard.start, shard.end - shard.start)
        })
    }

    /// Global L2 norm of the gradient as reduced (over the shards under ZeRO-1).
    fn global_norm(&self, local: f64, zero1: bool) -> Result<f64> {
        if !zero1 {
            return Ok(local);
        }
        Ok(self.comm.all_reduce_f64(&[local * local])?[0].sqrt())
    }

    /// Whether any rank received a preemption signal (all ranks agree).
    fn preempted(&self) -> Result<bool> {
        let local = if is_set(self.preempt) { 1.0 } else { 0.0 };
        if self.comm.world_size() == 1 {
            return Ok(local > 0.0);
        }
        Ok(self.comm.all_reduce_f64(&[local])?[0] > 0.0)
    }

    /// Saves the state of step `t.ts.step`: written before the next step, or (with
    /// `checkpoint.async_save`) snapshotted now and written in the background; `wait` (the last
    /// step, a preemption) commits it before returning. Returns the directory committed now.
    fn save(&self, store: &CheckpointStore, saver: &mut AsyncSaver, t: &Training, task: &dyn Task, wait: bool) -> Result<Option<PathBuf>> {
        param_gate::join()?;
        let t0 = Instant::now();
        let rank = self.comm.rank();
        let config_toml = self.cfg.to_toml()?;
        let extra = if rank == 0 { task.extra_tensors() } else { Vec::new() };
        let req = SaveRequest {
            step: t.ts.step,
            trainer: serde_json::to_value(&t.ts)?,
            config_toml: &config_toml,
            files: state::payload(rank, &t.flat, &t.opt, extra, t.zero1),
            rank_state: task.state(),
        };
        if !self.cfg.checkpoint.async_save {
            let dir = store.save(self.comm, req)?;
            info!("checkpoint {} saved in {:.2}s", dir.display(), t0.elapsed().as_secs_f64());
            return Ok(Some(dir));
        }
        let (previous, timing) = saver.start(store, self.comm, req)?;
        info!("checkpoint of step {}: training paused {:.2}s for the snapshot; writing in the background", t.ts.step, timing.stall_s);
        if wait {
            return saver.finish(store, self.comm);
        }
        Ok(previous)
    }
}
