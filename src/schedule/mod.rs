//! Schedules: what `pwm train` trains, chosen by `run.schedule`. Each builds its task from its
//! own typed config sections and hands it to the engine.

pub mod finetune;
pub mod pretrain;
pub mod pretrain_streams;
pub mod setup;
pub mod test_lm;
pub mod tokenizer;
pub mod tokenizer_sources;

use crate::config::{Config, Schedule};
use crate::dist::Communicator;
use crate::runtime::{configure_backend, param_kind, preemption_flag, select_device};
use crate::engine::{Engine, RunOutcome, Task};
use setup::Placement;
use anyhow::{Context, Result};
use std::path::Path;
use tracing::info;

/// [`train`] for a stage of a pipeline (`pwm demo`, `pwm study`): an error when the run stopped
/// before its end. A preemption signal (SIGTERM, SIGUSR1) makes a run save a checkpoint and
/// return early; the stages after it must neither go on from the unfinished run nor mark it
/// done, and the caller's process must stop rather than start the next run. Running `rerun`
/// again resumes the stage from its checkpoint.
pub fn train_stage(cfg: Config, run_dir: &Path, comm: &dyn Communicator, rerun: &str) -> Result<RunOutcome> {
    let name = cfg.run.name.clone();
    let outcome = train(cfg, run_dir, comm)?;
    if outcome.stopped_early {
        anyhow::bail!("{name} ({}) stopped at step {} before its end (a preemption signal); run the same `{rerun}` command again to resume it", run_dir.display(), outcome.step);
    }
    Ok(outcome)
}

/// Runs `cfg`'s schedule in `run_dir` on this process's rank of `comm`.
pub fn train(mut cfg: Config, run_dir: &Path, comm: &dyn Communicator) -> Result<RunOutcome> {
    let device = select_device(&cfg.run, comm.local_rank())?;
    configure_backend(&cfg.run, device);
    let at = Placement { device, kind: param_kind(&cfg.run, device), rank: comm.rank(), world: comm.world_size() };
    let file = cfg.source.display().to_string();
    cfg.train.resolve_global_batch(&file, comm.world_size())?;
    let mut task: Box<dyn Task> = match cfg.run.schedule {
        Schedule::TestLm => Box::new(test_lm::TestLmTask::new(&mut cfg, at)?),
        Schedule::Tokenizer => Box::new(tokenizer::TokenizerTask::new(&mut cfg, at)?),
        Schedule::Pretrain => Box::new(pretrain::PretrainTask::new(&mut cfg, at)?),
        Schedule::Finetune => Box::new(finetune::FinetuneTask::new(&mut cfg, at)?),
    };
    if cfg.train.epochs > 0.0 {
        let n = task.samples_per_epoch().with_context(|| format!("config {file}: key `train.epochs`: schedule {:?} has no epochs; set train.steps", cfg.run.schedule))?;
        cfg.train.steps = cfg.train.steps_for_epochs(n, comm.world_size()).unwrap_or(cfg.train.steps);
        info!(epochs = cfg.train.epochs, samples_per_epoch = n, steps = cfg.train.steps, "train.steps from train.epochs");
        cfg.check_warmup()?;
    }
    // Rank 0 owns the run directory for the whole run (the lock goes when `_owner` drops); the
    // task is built first so that a config error leaves no directory behind.
    let _owner = if comm.rank() == 0 { Some(crate::engine::run_dir::claim_run_dir(run_dir)?) } else { None };
    std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create run directory {}", run_dir.display()))?;
    let resolved = cfg.to_toml()?;
    if comm.rank() == 0 {
        crate::io::durable::write_atomic(&run_dir.join(crate::file_names::RUN_CONFIG), resolved.as_bytes())?;
        info!("resolved config:\n{resolved}");
    }
    let preempt = preemption_flag()?;
    let device_name = match device {
        tch::Device::Cuda(_) => crate::runtime::cuda_device_name().unwrap_or_else(|| "cuda".into()),
        _ => "cpu".into(),
    };
    let engine = Engine { cfg: &cfg, run_dir, comm, preempt: &preempt, device_name };
    engine.run(task.as_mut())
}
