//! The typed sections every schedule shares: `[run]`, `[train]`, `[optim]`, `[checkpoint]`,
//! `[logging]`, `[dist]`.
//!
//! Schedule-specific sections (`[model]`, `[tokenizer]`, `[data]`, `[schedule]`) are kept as raw
//! TOML in [`super::Config`] and typed by the schedule that owns them, so that each component is
//! handed exactly its own sub-config (the torchtitan habit) and a tiny CPU config and a paper-scale
//! config share one schema.

use super::choices::{Backend, Decay, DeviceSetting, LogFormat, NonFinite, OnCorrupt, Precision, ResumePolicy, Schedule};
use serde::{Deserialize, Serialize};

/// `[run]`: what to run, where, and how reproducibly.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Name of the run; the default run directory is `checkpoints/<name>`.
    pub name: String,
    /// Which schedule trains: `engine` (the test language model that exercises the engine), `tokenizer`,
    /// `pretrain`, `finetune`.
    pub schedule: Schedule,
    /// `cpu` (the debug mode), `cuda` (one GPU per process, chosen by local rank) or `cuda:N`
    /// (GPU N, one process per node).
    pub device: DeviceSetting,
    /// Seed of everything random: initial weights, data order, dropout.
    pub seed: u64,
    /// `fp32`, `bf16` (bf16 parameters, fp32 master weights and moments), `fp16` (with a dynamic
    /// loss scaler) or `auto` (bf16 on CUDA, fp32 on CPU).
    pub precision: Precision,
    /// Deterministic kernels (always true in effect on CPU); on CUDA it trades speed for
    /// bit-identical resume.
    pub deterministic: bool,
    /// Intra-op CPU threads; 0 keeps libtorch's default.
    pub threads: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            name: "run".into(),
            schedule: Schedule::TestLm,
            device: DeviceSetting::Cpu,
            seed: 0,
            precision: Precision::Auto,
            deterministic: true,
            threads: 0,
        }
    }
}

/// `[train]`: length and shape of the step loop.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Total optimizer steps of the run (the learning-rate curve is laid out over these).
    pub steps: u64,
    /// Samples per rank per micro-batch (derived from `global_batch` when that is set).
    pub batch_size: usize,
    /// Micro-batches accumulated into one optimizer step.
    pub grad_accum: usize,
    /// Samples per optimizer step over all ranks (batch_size × grad_accum × ranks), as papers
    /// state batch sizes. 0 = not set; when set, `batch_size` is derived from it at start
    /// ([`TrainConfig::resolve_global_batch`]), so one config holds on any number of GPUs.
    pub global_batch: usize,
    /// Passes over the schedule's training samples; when set (> 0), `steps` is derived from it
    /// at start ([`TrainConfig::steps_for_epochs`]). 0 = `steps` as written.
    pub epochs: f64,
    /// End the run after this step with a committed checkpoint, as a preemption would; the
    /// learning-rate curve still follows `steps`. 0 = run to the end.
    pub stop_at: u64,
    /// Log metrics every this many steps.
    pub log_every: u64,
    /// Run the schedule's evaluation every this many steps (0 = only at the end).
    pub eval_every: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self { steps: 100, batch_size: 8, grad_accum: 1, global_batch: 0, epochs: 0.0, stop_at: 0, log_every: 10, eval_every: 0 }
    }
}

impl TrainConfig {
    /// Samples per optimizer step over `world` ranks.
    pub fn samples_per_step(&self, world: usize) -> usize {
        self.batch_size * self.grad_accum * world.max(1)
    }

    /// With `global_batch` set, derives the per-rank `batch_size` for `world` ranks; the global
    /// batch must split evenly over ranks and accumulation steps.
    pub fn resolve_global_batch(&mut self, file: &str, world: usize) -> anyhow::Result<()> {
        if self.global_batch == 0 {
            return Ok(());
        }
        let per = self.grad_accum.max(1) * world.max(1);
        if !self.global_batch.is_multiple_of(per) {
            anyhow::bail!(
                "config {file}: key `train.global_batch` = {} does not split over {} rank(s) × train.grad_accum = {}: expected a multiple of {per}",
                self.global_batch, world, self.grad_accum
            );
        }
        self.batch_size = self.global_batch / per;
        Ok(())
    }

    /// Optimizer steps of `epochs` passes over `samples_per_epoch` samples at the global batch
    /// of `world` ranks (rounded up: the last partial step counts). None with `epochs` unset.
    pub fn steps_for_epochs(&self, samples_per_epoch: u64, world: usize) -> Option<u64> {
        (self.epochs > 0.0).then(|| ((self.epochs * samples_per_epoch as f64) / self.samples_per_step(world) as f64).ceil().max(1.0) as u64)
    }
}

/// `[optim]`: AdamW and the learning-rate curve.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Peak learning rate.
    pub lr: f64,
    /// Learning-rate floor reached at the end of a decaying schedule.
    pub min_lr: f64,
    /// Steps of linear warm-up from 0 to `lr`.
    pub warmup_steps: u64,
    /// After warm-up: `constant`, `cosine` or `linear` decay to `min_lr` at `train.steps`.
    pub decay: Decay,
    /// Adam β1.
    pub beta1: f64,
    /// Adam β2.
    pub beta2: f64,
    /// Adam ε.
    pub eps: f64,
    /// Decoupled weight decay (not applied to biases, norm weights or embeddings of norms).
    pub weight_decay: f64,
    /// Clip the global gradient norm to this value; 0 disables clipping.
    pub clip_norm: f64,
    /// What a non-finite loss or gradient norm does: `stop` with a clear message, or `skip` the
    /// step (at most `max_skips` times in a run).
    pub nonfinite: NonFinite,
    /// Upper bound on skipped steps before the run stops anyway.
    pub max_skips: u64,
    /// fp16 dynamic loss scaler: initial scale.
    pub loss_scale_init: f64,
    /// fp16 dynamic loss scaler: steps without overflow before the scale doubles.
    pub loss_scale_growth_interval: u64,
    /// fp16 dynamic loss scaler: factor applied on overflow.
    pub loss_scale_backoff: f64,
    /// Run each AdamW step as one CUDA kernel where the build has it (`csrc/fused_adamw.cu`);
    /// off: the composition of libtorch ops (the CPU always runs that).
    pub fused: bool,
    /// Issue each AdamW step on a side stream, a decoder layer at a time, beside the next
    /// step's forward, which waits for each layer's weights just before it reads them (CUDA,
    /// the fused step, no ZeRO-1, PWM's own model; elsewhere the plain step). The same values
    /// bit for bit; docs/ENGINE.md, "The optimizer step beside the next forward".
    pub overlap_next_forward: bool,
    /// Multiprocessors the overlapped step takes from the forward (one block of 1024 threads
    /// each; the first stage, before the forward can start, takes the whole card).
    pub overlap_sms: u32,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            min_lr: 0.0,
            warmup_steps: 0,
            decay: Decay::Constant,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            clip_norm: 1.0,
            nonfinite: NonFinite::Stop,
            max_skips: 10,
            loss_scale_init: 65536.0,
            loss_scale_growth_interval: 1000,
            loss_scale_backoff: 0.5,
            fused: true,
            overlap_next_forward: false,
            overlap_sms: 40,
        }
    }
}

/// `[checkpoint]`: when to save, what to keep, how to resume.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Save every this many steps (0 = only at the end and on preemption).
    pub every: u64,
    /// Keep the newest `keep` checkpoints (at least 2); older ones are pruned after a commit.
    pub keep: usize,
    /// `auto`: resume from the newest valid checkpoint of the run directory when there is one;
    /// `never`: refuse to start when the run directory already holds checkpoints.
    pub resume: ResumePolicy,
    /// Resume from exactly this step; the run refuses to start when it is not there. 0 = newest.
    pub resume_step: u64,
    /// A damaged checkpoint (bad checksum, missing file): `fallback` to the previous valid one
    /// with a warning, or `refuse` to start.
    pub on_corrupt: OnCorrupt,
    /// Initial weights for a fresh run (a checkpoint directory or a model directory); ignored
    /// when the run resumes.
    pub init_from: String,
    /// Config keys that may change on resume although they make it meaningless (a model size,
    /// `run.precision`, …), and `"global_batch"` for a global-batch change when resharding.
    /// Every change is logged either way.
    pub allow_changes: Vec<String>,
    /// Write checkpoints on a background thread: the step loop pauses only to copy the state
    /// into host memory (pinned on CUDA); the commit follows once the files are written, and
    /// the next save, the end of the run or a preemption waits for it. `false` writes each
    /// save before the next step.
    pub async_save: bool,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        Self {
            every: 0,
            keep: 2,
            resume: ResumePolicy::Auto,
            resume_step: 0,
            on_corrupt: OnCorrupt::Fallback,
            init_from: String::new(),
            allow_changes: Vec::new(),
            async_save: true,
        }
    }
}

/// `[logging]`: logs, TensorBoard, progress bar.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LoggingConfig {
    /// `human` or `json` log lines on stderr.
    pub format: LogFormat,
    /// Log level (`error`, `warn`, `info`, `debug`, `trace`); `RUST_LOG` overrides it.
    pub level: String,
    /// Write TensorBoard event files under `<run dir>/tb/`.
    pub tensorboard: bool,
    /// Show a progress bar with ETA (only when stderr is a terminal).
    pub progress: bool,
    /// Every rank logs, not only rank 0.
    pub all_ranks: bool,
    /// `[first, last]`: run training steps first..=last (1-based) under libtorch's profiler and
    /// write a Chrome trace per rank to `<run dir>/tb/` (`*.pt.trace.json`, which TensorBoard's
    /// PyTorch profiler plugin and Perfetto read) plus a summary to
    /// `<run dir>/profile-steps-<first>-<last>.json`; empty (the default) = off.
    pub profile_steps: Vec<u64>,
}

impl Default for LoggingConfig {
    fn default() -> Self {
        Self {
            format: LogFormat::Human,
            level: "info".into(),
            tensorboard: true,
            progress: true,
            all_ranks: false,
            profile_steps: Vec::new(),
        }
    }
}

/// `[dist]`: data parallelism across processes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DistConfig {
    /// `auto` (MPI when launched by mpirun, NCCL for CUDA tensors), `none`, `mpi`, `nccl`.
    pub backend: Backend,
    /// Gradient all-reduce bucket size in MiB.
    pub bucket_mb: f64,
    /// ZeRO stage 1: shard the fp32 master weights and Adam moments across ranks.
    pub zero1: bool,
    /// Seconds a collective may wait before every rank fails with a clear error.
    pub timeout_s: f64,
    /// All-reduce each gradient bucket during backward, as soon as its parameters have their
    /// gradients (`dist::overlap`), instead of after it. Bit-identical results; not with
    /// `zero1` (which reduce-scatters the whole buffer after backward). Off by default until it
    /// has been measured on GPUs (docs/ENGINE.md).
    pub overlap_grad_reduce: bool,
}

impl Default for DistConfig {
    fn default() -> Self {
        Self { backend: Backend::Auto, bucket_mb: 64.0, zero1: false, timeout_s: 300.0, overlap_grad_reduce: false }
    }
}
