//! The command line: one binary, a subcommand per job (docs/ENGINE.md, "Command-line and layout
//! contract").

pub mod ckpt;
pub mod data;
pub mod decode;
pub mod demo;
pub mod env;
pub mod eval;
pub mod forecast;
pub mod plan;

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
    /// Data generation and conversion.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
    /// Run a transformer on token ids and write its logits (checks a port against a reference).
    Logits {
        /// A Hugging Face, Show-o or pwm model directory.
        #[arg(long)]
        model: PathBuf,
        /// safetensors file with an int64 tensor `ids` [B, L].
        #[arg(long)]
        ids: PathBuf,
        /// Output safetensors file; gets the float32 tensor `logits` [B, L, V].
        #[arg(long)]
        out: PathBuf,
        /// Optional safetensors file with a bool or additive `mask` [B, 1, L, L].
        #[arg(long)]
        mask: Option<PathBuf>,
    },
    /// Encode a dataset into token shards (the `[data]` section says which and where).
    Tokenize {
        /// TOML config file.
        #[arg(long)]
        config: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// Plan held-out clips with a fine-tuning checkpoint: waypoints, answer text, forecast
    /// frames (PNG) and a BEV plot per clip.
    Plan {
        /// A run directory or one checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// `plan.clips`, `plan.device`, `plan.out`, `plan.shards`, `plan.bev.*`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// Forecast future frames of held-out clips from a pretraining checkpoint (PNG + codes).
    Forecast {
        /// A run directory or one checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// `forecast.history`, `forecast.frames`, `forecast.clips`, `forecast.temperature`,
        /// `forecast.out`, `forecast.device`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// Decode token codes to PNG frames with a trained tokenizer.
    Decode {
        /// A stage-2 tokenizer run or checkpoint directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// JSON file `{"context": [[...]], "dynamic": [[...]]}`.
        #[arg(long)]
        codes: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Planning metrics (Markdown + JSON): of a fine-tuned checkpoint (`--checkpoint`), or of
    /// another planner's predictions on a nuScenes-layout dataset (`--dataset --predictions`).
    Eval(eval::EvalArgs),
    /// Checkpoint tools.
    Ckpt {
        #[command(subcommand)]
        command: CkptCommand,
    },
    /// Benchmarks, printed as JSON lines.
    Bench(crate::bench::BenchArgs),
    /// A grid of fine-tuning runs (the paper's ablations) from a study file, resumable, with a
    /// table of bootstrap intervals and plots (src/study/).
    Study {
        /// Study TOML file (`[study]`, `[grid]`).
        config: PathBuf,
        /// Output directory; running again into it resumes the study.
        #[arg(long, default_value = "checkpoints/study")]
        out: PathBuf,
        /// Override a study value: `--set study.seeds=3`, `--set grid.horizon=[0, 2]`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// The whole pipeline on the embedded default (the synthetic world).
    Demo {
        /// Output directory of the demo run.
        #[arg(long, default_value = "checkpoints/demo")]
        out: PathBuf,
        /// `cpu`: the debug configs on a CPU (minutes on two cores), the claims tested on 48
        /// held-out scenes. `gpu`: configs/small on one GPU within one 10-minute call, the
        /// claims tested on a 510-scene held-out split.
        #[arg(long, value_enum, default_value = "cpu")]
        scale: demo::scale::Scale,
        /// Where every stage runs (`cpu`, `cuda`, `cuda:N`; default: `cpu` at the CPU scale,
        /// `cuda` at the GPU scale).
        #[arg(long, value_parser = crate::config::DeviceSetting::parse)]
        device: Option<crate::config::DeviceSetting>,
        /// `STAGE:KEY=VALUE`: override one stage's config (timing a few steps, say).
        #[arg(long = "set", value_name = "STAGE:KEY=VALUE", hide = true)]
        set: Vec<String>,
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
pub enum DataCommand {
    /// Generate the synthetic driving world.
    Synth {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 8)]
        scenes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// native (PNG + JSON ground truth), nuscenes (v1.0 tables + JPEG), opendv or navsim
        /// (log pickles + CAM_F0 JPEG + scene filter), pwm-nuscenes (the PWM release's
        /// CAM_FRONT frame lists + planning JSON), pwm-navsim (the navsim export + the release's
        /// 10 Hz frame lists and blobs).
        #[arg(long, default_value = "native")]
        format: String,
        /// Optional TOML file with a `SynthConfig` (sizes, rates, densities) for everything else.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override a SynthConfig value: `--set fps=12` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// A text corpus (FineWeb-style Parquet, JSONL, .jsonl.zst) → packed `text` token shards
    /// for pretraining's text task (docs/data/text.md).
    Text(data::TextArgs),
    /// An image-caption corpus (img2dataset webdataset tars, a folder with captions.jsonl, or a
    /// Hugging Face save_to_disk folder) → `captions` token shards for pretraining's captioning task (docs/data/captions.md).
    Captions(data::CaptionArgs),
    /// Print the planning scenes a dataset reader builds, one JSON object per line (NAVSIM:
    /// token, waypoints, command, ego vector, agents, CAM_F0 paths).
    Scenes {
        /// Dataset layout (navsim).
        #[arg(long, default_value = "navsim")]
        format: String,
        /// Dataset root (NAVSIM: holds navsim_logs/ and sensor_blobs/).
        #[arg(long)]
        root: PathBuf,
        /// Split folder (NAVSIM: under navsim_logs/ and sensor_blobs/).
        #[arg(long)]
        split: String,
        /// Scene filter YAML (NAVSIM's navtrain.yaml, navtest.yaml, …).
        #[arg(long)]
        filter: Option<PathBuf>,
        /// A NAVSIM metric cache whose tokens select the scenes (as the PWM release selects them).
        #[arg(long)]
        metric_cache: Option<PathBuf>,
    },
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
    let run_dir = args.run_dir.clone().unwrap_or_else(|| PathBuf::from(crate::file_names::RUNS_HOME).join(&cfg.run.name));
    Ok((cfg, run_dir))
}

/// Writes `text` to stdout; a reader that closed the pipe early (`pwm ckpt inspect | head`)
/// ends the output quietly instead of panicking as `println!` does.
pub fn emit(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

/// Executes a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Env { json } => env::run(json),
        Command::Train(args) => {
            let (cfg, run_dir) = load_config(&args)?;
            let device = crate::runtime::select_device(&cfg.run, crate::dist::launcher_local_rank())?;
            let comm = crate::dist::from_environment_on(&cfg.dist, device)?;
            crate::observe::init_logging(&cfg.logging, comm.rank());
            let outcome = match crate::schedule::train(cfg, &run_dir, comm.as_ref()) {
                Ok(o) => o,
                // One rank's error must end the whole job now, not after the collective timeout.
                Err(e) if comm.world_size() > 1 => crate::dist::fail_job(comm.as_ref(), &e),
                Err(e) => return Err(e),
            };
            if comm.rank() == 0 && outcome.already_complete {
                println!("nothing to train: {} already finished at step {} (train.steps); raise train.steps to train on", run_dir.display(), outcome.step);
            } else if comm.rank() == 0 {
                println!("finished at step {} (loss {:.4}){}", outcome.step, outcome.last_loss, if outcome.stopped_early { ", stopped early with a checkpoint" } else { "" });
            }
            Ok(())
        }
        Command::Ckpt { command: CkptCommand::Inspect { dir, json } } => ckpt::inspect(&dir, json),
        Command::Data { command: DataCommand::Synth { out, scenes, seed, format, config, set } } => data::synth(&out, scenes, seed, &format, config.as_deref(), &set),
        Command::Data { command: DataCommand::Scenes { format, root, split, filter, metric_cache } } => data::scenes(&format, &root, &split, filter.as_deref(), metric_cache.as_deref()),
        Command::Data { command: DataCommand::Text(args) } => {
            crate::observe::init_logging(&Default::default(), 0);
            data::text(&args)
        }
        Command::Data { command: DataCommand::Captions(args) } => {
            crate::observe::init_logging(&Default::default(), 0);
            data::captions(&args)
        }
        Command::Tokenize { config, set } => {
            let cfg = Config::load(&config, &set)?;
            crate::observe::init_logging(&cfg.logging, 0);
            let out = crate::tokenize::run(&cfg)?;
            println!("token shards in {}", out.display());
            Ok(())
        }
        Command::Decode { checkpoint, codes, out } => decode::run(&checkpoint, &codes, &out),
        Command::Forecast { checkpoint, set } => forecast::run(&checkpoint, &set),
        Command::Plan { checkpoint, set } => plan::run(&checkpoint, &set),
        Command::Eval(args) => eval::run(&args),
        Command::Logits { model, ids, out, mask } => crate::model::logits_tool(&model, &ids, &out, mask.as_deref()),
        Command::Demo { out, scale, device, set } => demo::run(&out, scale, device, &set),
        Command::Study { config, out, set } => {
            crate::observe::init_logging(&crate::config::LoggingConfig { level: "warn".into(), ..Default::default() }, 0);
            let o = crate::study::run(&config, &set, &out)?;
            match o.table {
                Some(t) => println!("study: {} run(s) trained, {} reused; table {}", o.ran, o.reused, t.display()),
                None => println!("study: {} run(s) trained, {} reused; stopped before the end", o.ran, o.reused),
            }
            Ok(())
        }
        Command::Bench(args) => crate::bench::run(&args),
    }
}
