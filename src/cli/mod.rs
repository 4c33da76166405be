//! The command line: one binary, a subcommand per job (ENGINE.md, "Command-line and layout
//! contract").

pub mod ckpt;
pub mod env;

use crate::config::Config;
use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(name = "pwm", version, about = "Policy World Model: train driving world models that plan")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// libtorch version, CUDA, devices, MPI, threads.
    Env {
        #[arg(long)]
        json: bool,
    },
    /// Train a schedule (engine test model, tokenizer, pretraining, fine-tuning).
    Train(TrainArgs),
    /// Checkpoint tools.
    Ckpt {
        #[command(subcommand)]
        command: CkptCommand,
    },
    /// Benchmarks, printed as JSON lines.
    Bench {
        /// data, tokenizer, pretrain, train, forecast, plan, comm
        which: String,
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// The whole pipeline on the embedded default (the synthetic world).
    Demo {
        /// Output directory of the demo run.
        #[arg(long, default_value = "checkpoints/demo")]
        out: PathBuf,
    },
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// TOML config file.
    #[arg(long)]
    pub config: PathBuf,
    /// Run directory (default `checkpoints/<run.name>`).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Override a config value: `--set optim.lr=3e-4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

#[derive(Subcommand, Debug)]
pub enum CkptCommand {
    /// List what a checkpoint (or a run directory's newest checkpoint) holds, verifying it.
    Inspect {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

/// Loads the config of `pwm train`-like commands and picks the run directory.
pub fn load_config(args: &TrainArgs) -> Result<(Config, PathBuf)> {
    let cfg = Config::load(&args.config, &args.set)?;
    let run_dir = args.run_dir.clone().unwrap_or_else(|| PathBuf::from("checkpoints").join(&cfg.run.name));
    Ok((cfg, run_dir))
}

/// Executes a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Env { json } => env::run(json),
        Command::Train(args) => {
            let (cfg, run_dir) = load_config(&args)?;
            let comm = crate::dist::from_environment(&cfg.dist)?;
            crate::observe::init_logging(&cfg.logging, comm.rank());
            let outcome = crate::schedule::train(cfg, &run_dir, comm.as_ref())?;
            if comm.rank() == 0 {
                println!("finished at step {} (loss {:.4}){}", outcome.step, outcome.last_loss, if outcome.stopped_early { ", stopped early with a checkpoint" } else { "" });
            }
            Ok(())
        }
        Command::Ckpt { command: CkptCommand::Inspect { dir, json } } => ckpt::inspect(&dir, json),
        Command::Demo { out } => crate::demo::run(&out),
        Command::Bench { which, device } => crate::bench::run(&which, &device),
    }
}
