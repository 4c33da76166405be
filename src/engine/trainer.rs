//! The step loop. It reads as the recipe:
//! get batch → forward → loss → backward → reduce → check → clip → step → log → maybe checkpoint.

use super::runtime::{is_set, peak_host_mem_gib, seed_micro_batch};
use super::state::{self, TrainerState};
use super::task::Task;
use crate::checkpoint::{AsyncSaver, find_resume_point, CheckpointStore, SaveRequest};
use crate::config::Config;
use crate::dist::Communicator;
use crate::observe::profiler::ProfileWindow;
use crate::observe::{peak_tflops, MetricsSink, Progress, StepRecord};
use crate::optim::{clip_grad_norm, default_decay_rule, grad_norm, AdamW, AdamWParams, FlatParams, LossScaler, LrSchedule};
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

impl Engine<'_> {
    /// Trains `task` to `train.steps` (or `train.stop_at`), resuming when the run directory
    /// holds a checkpoint.
    pub fn run(&self, task: &mut dyn Task) -> Result<RunOutcome> {
        let cfg = self.cfg;
        let rank = self.comm.rank();
        let world = self.comm.world_size();
        let store = CheckpointStore::new(self.run_dir, cfg.checkpoint.keep);
        let resume = find_resume_point(&store, &cfg.checkpoint)?;
        if resume.is_none() && !cfg.checkpoint.init_from.is_empty() {
            info!("fresh run: initial weights from {}", cfg.checkpoint.init_from);
            task.init_from(Path::new(&cfg.checkpoint.init_from))?;
        }

        // ZeRO-1: each rank keeps the optimizer state of one equal slice of the (padded) buffer.
        let zero1 = cfg.dist.zero1 && world > 1;
        let mut flat = FlatParams::adopt_padded(task.named_parameters(), default_decay_rule, world as i64)?;
        // Before the first collective whose size depends on the config.
        super::agreement::check_ranks_agree(self.comm, cfg, &flat, &state::layout_digest(&flat))?;
        if resume.is_none() {
            // Every rank starts from rank 0's initial weights.
            self.comm.broadcast(&mut flat.data, 0)?;
        }
        let shard = if zero1 {
            let r = crate::dist::shard_range(flat.padded_len() as usize, world, rank);
            r.start as i64..r.end as i64
        } else {
            0..flat.numel()
        };
        let mut opt = AdamW::new(AdamWParams::from(&cfg.optim), &flat.data, flat.decay_len, shard, zero1);
        let fp16 = flat.kind() == Kind::Half;
        let o = &cfg.optim;
        let mut ts = TrainerState {
            scaler: Some(LossScaler::new(fp16, o.loss_scale_init, o.loss_scale_growth_interval, o.loss_scale_backoff)),
            layout_digest: state::layout_digest(&flat),
            param_dtype: format!("{:?}", flat.kind()),
            ..Default::default()
        };
        info!("{} trainable parameters ({:?}), world size {world}", flat.numel(), flat.kind());

        if let Some(rp) = &resume {
            for (dir, why) in &rp.skipped {
                warn!("skipping damaged checkpoint {}: {why}", dir.display());
            }
            crate::checkpoint::check_resume_changes(&rp.manifest.config, rp.manifest.world_size, cfg, world)
                .map_err(|e| anyhow::anyhow!("{}: {e:#}", rp.dir.display()))?;
            let saved: TrainerState = serde_json::from_value(rp.manifest.trainer.clone())
                .map_err(|e| anyhow::anyhow!("{}: trainer state: {e}", rp.dir.display()))?;
            if saved.layout_digest != ts.layout_digest {
                bail!("{}: parameter layout differs from this model (was the config changed?)", rp.dir.display());
            }
            state::load_model(&rp.dir, &rp.manifest, &flat)?;
            state::load_optimizer(&rp.dir, &rp.manifest, &flat, &mut opt, saved.adam_step)?;
            // Task states hold global stream positions (identical on every rank), which is what
            // lets a run saved on N ranks resume on M; anything rank-specific cannot convert.
            let rank_state = if rp.manifest.world_size == world {
                &rp.manifest.ranks[rank]
            } else if rp.manifest.ranks.windows(2).all(|w| w[0] == w[1]) {
                info!("resharding: checkpoint saved with {} ranks, resuming with {world}", rp.manifest.world_size);
                &rp.manifest.ranks[0]
            } else {
                bail!(
                    "{} was saved with {} ranks whose data positions differ; they cannot be converted to {world} ranks",
                    rp.dir.display(),
                    rp.manifest.world_size
                );
            };
            task.load_state(rank_state)?;
            if rp.manifest.tensors.contains_key(state::EXTRA_FILE) || rp.manifest.files.contains_key(state::EXTRA_FILE) {
                let extra = crate::io::safetensors::load_all(&rp.dir.join(state::EXTRA_FILE))?;
                task.load_extra_tensors(&extra)?;
            }
            ts = TrainerState { layout_digest: ts.layout_digest, param_dtype: ts.param_dtype, ..saved };
            if ts.step > cfg.train.steps {
                bail!(
                    "{} is at step {}, past train.steps = {}: raise train.steps to train on, or rewind with checkpoint.resume_step",
                    rp.dir.display(),
                    ts.step,
                    cfg.train.steps
                );
            }
            info!("resumed from {} (step {})", rp.dir.display(), ts.step);
            if rank == 0 {
                if let Some((aside, steps)) = store.set_aside_newer_than(rp.manifest.step)? {
                    warn!("moved the newer checkpoints (steps {steps:?}) to {}: this run continues from step {} and the next start resumes its branch", aside.display(), rp.manifest.step);
                }
            }
        } else {
            info!("fresh run in {}", self.run_dir.display());
        }

        let sched = LrSchedule::from_config(&cfg.optim, cfg.train.steps);
        let mut sink = if rank == 0 { Some(MetricsSink::open(self.run_dir, cfg.logging.tensorboard, ts.step)?) } else { None };
        let progress = Progress::new(&cfg.run.name, cfg.train.steps, cfg.logging.progress && rank == 0);
        progress.set_position(ts.step);
        let accum = cfg.train.grad_accum;
        let stop_at = if cfg.train.stop_at > 0 { cfg.train.stop_at.min(cfg.train.steps) } else { cfg.train.steps };
        let already_complete = resume.is_some() && ts.step == cfg.train.steps;
        let mut outcome = RunOutcome { step: ts.step, stopped_early: false, last_loss: f64::NAN, last_checkpoint: None, eval: BTreeMap::new(), already_complete };
        let peak = peak_tflops(&self.device_name);
        let flops_per_token = task.flops_per_token();
        let (mut window_start, mut window_steps, mut window_tokens, mut window_samples, mut window_wait) = (Instant::now(), 0u64, 0u64, 0u64, 0f64);
        let mut profile = ProfileWindow::new(&cfg.logging.profile_steps, self.run_dir, rank, flat.device())?;
        let mut saver = AsyncSaver::new(flat.device());

        while ts.step < stop_at {
            let step = ts.step;
            profile.before_step(step + 1);
            let lr = sched.lr(step);
            let scale = ts.scaler.as_ref().map(|s| s.scale()).unwrap_or(1.0);

            // get batch → forward → loss → backward, over the micro-batches.
            flat.zero_grads();
            let mut loss_sum = Tensor::zeros([], (Kind::Float, flat.device()));
            // Each part is averaged over the micro-batches that carry it (in a task mix, a
            // task's loss appears in only some of them).
            let mut parts: BTreeMap<String, (Tensor, u32)> = BTreeMap::new();
            let (mut tokens, mut samples, mut wait) = (0u64, 0u64, 0f64);
            for micro in 0..accum {
                seed_micro_batch(cfg.run.seed, step, micro, rank);
                let mb = task.micro_batch(step, micro)?;
                (&mb.loss * (scale / accum as f64)).backward();
                flat.bind_grads();
                loss_sum += mb.loss.detach().to_kind(Kind::Float);
                for (k, v) in mb.parts {
                    let v = v.detach().to_kind(Kind::Float);
                    let e = parts.entry(k).or_insert_with(|| (Tensor::zeros([], (Kind::Float, v.device())), 0));
                    e.0 += v;
                    e.1 += 1;
                }
                tokens += mb.tokens;
                samples += mb.samples;
                wait += mb.data_wait_s;
            }

            // reduce: average gradients (and take the loss scale out) over ranks.
            let mut grad = self.reduce_gradients(&mut flat, &opt.shard, zero1, scale)?;
            // This host read of the norm and the loss is the step's one sync point: the
            // non-finite decision needs it.
            let norm = self.global_norm(&grad, zero1)?;
            let mut host = vec![loss_sum.double_value(&[]) / accum as f64, tokens as f64, samples as f64];
            let part_names: Vec<String> = parts.keys().cloned().collect();
            host.extend(parts.values().map(|(sum, n)| sum.double_value(&[]) / *n as f64));
            let global = self.comm.all_reduce_f64(&host)?;
            let loss = global[0] / world as f64;
            let (g_tokens, g_samples) = (global[1] as u64, global[2] as u64);

            // check: a non-finite loss or gradient norm refuses the step on every rank alike.
            let finite = loss.is_finite() && norm.is_finite();
            let overflow = ts.scaler.as_mut().is_some_and(|s| s.update(finite));
            let refused = if overflow {
                warn!("step {}: fp16 overflow, loss scale now {}", step + 1, ts.scaler.as_ref().map(|s| s.scale()).unwrap_or(1.0));
                true
            } else if !finite {
                if cfg.optim.nonfinite == "stop" {
                    bail!("step {}: non-finite loss ({loss}) or gradient norm ({norm}); stopping (optim.nonfinite = \"stop\"; \"skip\" skips up to optim.max_skips steps)", step + 1);
                }
                ts.skipped_steps += 1;
                if ts.skipped_steps > cfg.optim.max_skips {
                    bail!("step {}: {} non-finite steps skipped, more than optim.max_skips = {}", step + 1, ts.skipped_steps, cfg.optim.max_skips);
                }
                warn!("step {}: non-finite loss ({loss}) or gradient norm ({norm}); step skipped ({} so far)", step + 1, ts.skipped_steps);
                true
            } else {
                false
            };

            // clip → step.
            if !refused {
                clip_grad_norm(&mut grad, norm, cfg.optim.clip_norm);
                opt.step(lr, &grad, &flat.data)?;
                if zero1 {
                    // Every rank stepped its slice; gather the updated parameters everywhere.
                    crate::dist::all_gather_flat(self.comm, &mut flat.data)?;
                }
                task.after_step(step)?;
            }
            ts.adam_step = opt.step;
            ts.step += 1;
            ts.tokens_seen += g_tokens;
            ts.samples_seen += g_samples;
            outcome.step = ts.step;
            outcome.last_loss = loss;
            progress.set_position(ts.step);
            progress.set_message(format!("loss {loss:.4}"));
            window_steps += 1;
            window_tokens += g_tokens;
            window_samples += g_samples;
            window_wait += wait;

            // log.
            let last = ts.step == stop_at;
            if ts.step % cfg.train.log_every.max(1) == 0 || last || ts.step == 1 {
                let dt = window_start.elapsed().as_secs_f64().max(1e-9);
                let tokens_per_s = window_tokens as f64 / dt;
                let mfu = peak.filter(|_| flops_per_token > 0.0).map(|p| tokens_per_s * flops_per_token / (p * 1e12 * world as f64));
                let record = StepRecord {
                    step: ts.step,
                    loss,
                    losses: part_names.iter().cloned().zip(global[3..].iter().map(|v| v / world as f64)).collect(),
                    grad_norm: norm,
                    lr,
                    tokens_per_s,
                    samples_per_s: window_samples as f64 / dt,
                    step_time_s: dt / window_steps.max(1) as f64,
                    data_wait_s: window_wait,
                    peak_mem_gib: peak_host_mem_gib(),
                    mfu,
                    tokens_seen: ts.tokens_seen,
                    samples_seen: ts.samples_seen,
                    skipped_steps: ts.skipped_steps,
                    extra: BTreeMap::new(),
                };
                if let Some(s) = &mut sink {
                    s.record(&record)?;
                }
                let line = format!("step {:>6}/{} loss {loss:.4} lr {lr:.3e} gnorm {norm:.3} tok/s {tokens_per_s:.0}", ts.step, cfg.train.steps);
                if cfg.logging.progress && rank == 0 {
                    progress.println(&line);
                }
                info!(step = ts.step, loss, lr, grad_norm = norm, tokens_per_s, "train");
                (window_start, window_steps, window_tokens, window_samples, window_wait) = (Instant::now(), 0, 0, 0, 0.0);
            }
            profile.after_step(ts.step);
            let eval_due = cfg.train.eval_every > 0 && ts.step % cfg.train.eval_every == 0;
            if eval_due || ts.step == cfg.train.steps {
                outcome.eval = task.evaluate(ts.step, sink.as_mut())?;
                if !outcome.eval.is_empty() {
                    info!(step = ts.step, metrics = ?outcome.eval, "eval");
                    if let Some(s) = &mut sink {
                        s.record_eval(ts.step, &outcome.eval)?;
                    }
                }
            }

            // maybe checkpoint: on cadence, at the end, at stop_at, or when preempted. A save
            // written in the background commits at the first step boundary after its writers finish.
            if let Some(dir) = saver.poll(&store, self.comm)? {
                outcome.last_checkpoint = Some(dir);
            }
            let preempted = self.preempted()?;
            let due = cfg.checkpoint.every > 0 && ts.step % cfg.checkpoint.every == 0;
            if due || last || preempted {
                if let Some(dir) = self.save(&store, &mut saver, &ts, &flat, &opt, task, last || preempted)? {
                    outcome.last_checkpoint = Some(dir);
                }
            }
            if preempted {
                warn!("preemption signal: checkpoint committed at step {}, exiting", ts.step);
                outcome.stopped_early = true;
                break;
            }
        }
        progress.finish();
        if ts.step < cfg.train.steps && !outcome.stopped_early {
            outcome.stopped_early = true;
            info!("stopped at step {} (train.stop_at); the same command resumes", ts.step);
        }
        Ok(outcome)
    }

    /// The averaged gradient of the optimizer's shard: all-reduced in buckets (or, under ZeRO-1,
    /// reduce-scattered to the shard), divided by world size and loss scale.
    fn reduce_gradients(&self, flat: &mut FlatParams, shard: &std::ops::Range<i64>, zero1: bool, scale: f64) -> Result<Tensor> {
        let world = self.comm.world_size();
        let mut g = if zero1 {
            let mut s = Tensor::zeros([shard.end - shard.start], (flat.kind(), flat.device()));
            crate::dist::reduce_scatter_flat(self.comm, &flat.grad, &mut s)?;
            s
        } else {
            if world > 1 {
                crate::dist::all_reduce_buckets(self.comm, &mut flat.grad, crate::dist::bucket_bytes(&self.cfg.dist)?)?;
            }
            flat.grad.narrow(0, shard.start, shard.end - shard.start)
        };
        let unscale = 1.0 / (scale * world as f64);
        if unscale != 1.0 {
            tch::no_grad(|| {
                let _ = g.g_mul_scalar_(unscale);
            });
        }
        Ok(g)
    }

    /// Global L2 norm of the averaged gradient (summed over shards under ZeRO-1).
    fn global_norm(&self, grad: &Tensor, zero1: bool) -> Result<f64> {
        if !zero1 {
            return Ok(grad_norm(grad).double_value(&[]));
        }
        let local = tch::no_grad(|| grad.to_kind(Kind::Float).square().sum(Kind::Float)).double_value(&[]);
        Ok(self.comm.all_reduce_f64(&[local])?[0].sqrt())
    }

    /// Whether any rank received a preemption signal (all ranks agree).
    fn preempted(&self) -> Result<bool> {
        let local = if is_set(self.preempt) { 1.0 } else { 0.0 };
        if self.comm.world_size() == 1 {
            return Ok(local > 0.0);
        }
        Ok(self.comm.all_reduce_f64(&[local])?[0] > 0.0)
    }

    /// Saves the state of step `ts.step`: written before the next step, or (with
    /// `checkpoint.async_save`) snapshotted now and written in the background; `wait` (the last
    /// step, a preemption) commits it before returning. Returns the directory committed now.
    #[allow(clippy::too_many_arguments)]
    fn save(&self, store: &CheckpointStore, saver: &mut AsyncSaver, ts: &TrainerState, flat: &FlatParams, opt: &AdamW, task: &dyn Task, wait: bool) -> Result<Option<PathBuf>> {
        let t0 = Instant::now();
        let rank = self.comm.rank();
        let config_toml = self.cfg.to_toml()?;
        let req = SaveRequest {
            step: ts.step,
            trainer: serde_json::to_value(ts)?,
            config_toml: &config_toml,
            files: state::payload(rank, flat, opt, if rank == 0 { task.extra_tensors() } else { Vec::new() }, self.cfg.dist.zero1 && self.comm.world_size() > 1),
            rank_state: task.state(),
        };
        if !self.cfg.checkpoint.async_save {
            let dir = store.save(self.comm, req)?;
            info!("checkpoint {} saved in {:.2}s", dir.display(), t0.elapsed().as_secs_f64());
            return Ok(Some(dir));
        }
        let (previous, timing) = saver.start(store, self.comm, req)?;
        info!("checkpoint of step {}: training paused {:.2}s for the snapshot; writing in the background", ts.step, timing.stall_s);
        if wait {
            return saver.finish(store, self.comm);
        }
        Ok(previous)
    }
}
