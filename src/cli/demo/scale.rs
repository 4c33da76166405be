//! The demo's two scales: which embedded config each stage reads, and the overrides the scale
//! and the command line put on it.
//!
//! - `cpu` (`pwm demo`): the debug configs with the overrides the demo has always used, sized
//!   for two CPU cores within ten minutes; forecasting is its one ablation, scored on the last
//!   48 clips of the training shards.
//! - `gpu` (`pwm demo --scale gpu`): configs/small (the small GPU study grid's model on the study
//!   world's 64 × 112 frames at 4 Hz), sized for one 10-minute call on one H100; it also
//!   fine-tunes with cross-entropy and from scratch, so that all three of the paper's claims are
//!   tested, every run scored on the study's held-out anticipation split (510 scenes).
//!
//! `--set STAGE:KEY=VALUE` (hidden) overrides one stage's config after the scale's overrides:
//! `--set pretrain:train.steps=5` times a few steps of a stage on the CPU.

use crate::config::DeviceSetting;
use anyhow::{bail, Result};

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scale {
    Cpu,
    Gpu,
}

impl Scale {
    pub fn name(self) -> &'static str {
        match self {
            Self::Cpu => "cpu",
            Self::Gpu => "gpu",
        }
    }
}

/// An embedded config: its text and the repository path it was read from (named in errors).
#[derive(Debug, Clone, Copy)]
pub struct Embedded {
    pub text: &'static str,
    pub path: &'static str,
}

macro_rules! embedded {
    ($path:literal) => {
        Embedded { text: include_str!(concat!("../../../", $path)), path: $path }
    };
}

/// The stages `--set STAGE:KEY=VALUE` may name. `finetune` applies to every fine-tuning run.
pub const STAGES: [&str; 7] = ["tokenizer-high", "tokenizer", "tokenize", "held-out", "pretrain", "forecast", "finetune"];

/// What one scale runs.
#[derive(Debug, Clone)]
pub struct Plan {
    pub scale: Scale,
    pub device: DeviceSetting,
    pub tokenizer_high: Embedded,
    pub tokenizer_low: Embedded,
    pub tokenize: Embedded,
    pub pretrain: Embedded,
    pub finetune: Embedded,
    /// A held-out split every fine-tuning is scored on (`gpu`); None: the training shards' last
    /// `data.eval_clips` clips.
    pub held_out: Option<Embedded>,
    /// Also fine-tune with cross-entropy and from scratch (the DFL and pretraining claims).
    pub all_claims: bool,
    /// Held-out clips planned at once in the evaluation.
    pub eval_batch_size: usize,
    /// The scale's overrides of each stage (before the command line's).
    scale_sets: Vec<(&'static str, Vec<String>)>,
    /// The command line's `--set STAGE:KEY=VALUE`, split.
    user_sets: Vec<(String, String)>,
}

/// Scenes of the CPU demo's world and fine-tuning steps: sized so that the whole demo stays well
/// inside ten minutes on two CPU cores.
const CPU_SCENES: usize = 600;
const CPU_FINETUNE_STEPS: usize = 1500;

impl Plan {
    /// The plan of `scale` on `device` (default: `cpu` for the CPU scale, `cuda` for the GPU
    /// scale) with the command line's stage overrides.
    pub fn new(scale: Scale, device: Option<DeviceSetting>, sets: &[String]) -> Result<Self> {
        let user_sets = sets.iter().map(|s| split_stage_set(s)).collect::<Result<Vec<_>>>()?;
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        Ok(match scale {
            Scale::Cpu => Self {
                scale,
                device: device.unwrap_or(DeviceSetting::Cpu),
                tokenizer_high: embedded!("configs/debug/tokenizer_high.toml"),
                tokenizer_low: embedded!("configs/debug/tokenizer.toml"),
                tokenize: embedded!("configs/debug/tokenize.toml"),
                pretrain: embedded!("configs/debug/pretrain.toml"),
                finetune: embedded!("configs/debug/finetune_nuscenes.toml"),
                held_out: None,
                all_claims: false,
                eval_batch_size: 1,
                scale_sets: vec![
                    (
                        "tokenize",
                        vec![
                            // The world is tokenised at the tokenizer's frame sizes.
                            "data.context_resolution=[32, 64]".into(),
                            "data.dynamic_resolution=[16, 32]".into(),
                            // More scenes and longer clips than the test config: the planner
                            // needs the variety.
                            format!("data.synth.scenes={CPU_SCENES}"),
                            "data.synth.frames_per_scene=24".into(),
                            // The cameras' rate (the test config samples at 2 Hz for
                            // pretraining's sake): the fine-tuning strides are set for 12 Hz.
                            "data.synth.fps=12".into(),
                        ],
                    ),
                    // 100 steps: the pretraining is only the fine-tuning's starting point here,
                    // and the demo stays within its time budget.
                    ("pretrain", s(&["train.steps=100"])),
                    ("forecast", s(&["forecast.frames=6", "forecast.clips=3"])),
                    ("finetune", vec![format!("train.steps={CPU_FINETUNE_STEPS}"), "train.eval_every=200".into(), "data.eval_clips=48".into()]),
                ],
                user_sets,
            },
            Scale::Gpu => Self {
                scale,
                device: device.unwrap_or(DeviceSetting::Cuda),
                tokenizer_high: embedded!("configs/small/tokenizer_high.toml"),
                tokenizer_low: embedded!("configs/small/tokenizer.toml"),
                tokenize: embedded!("configs/small/tokenize.toml"),
                pretrain: embedded!("configs/small/pretrain.toml"),
                finetune: embedded!("configs/small/finetune.toml"),
                held_out: Some(embedded!("configs/study/tokenize_anticipation.toml")),
                all_claims: true,
                // As the small GPU study grid (configs/study/grids/gpu.toml).
                eval_batch_size: 64,
                scale_sets: vec![("forecast", s(&["forecast.frames=6", "forecast.clips=3"]))],
                user_sets,
            },
        })
    }

    /// The overrides of `stage`: `first` (the demo's paths), the scale's, the device, then the
    /// command line's.
    pub fn sets(&self, stage: &str, first: &[String]) -> Vec<String> {
        let mut out = first.to_vec();
        out.extend(self.scale_sets.iter().filter(|(s, _)| *s == stage).flat_map(|(_, v)| v.iter().cloned()));
        let device = String::from(self.device);
        match stage {
            "tokenize" | "held-out" => out.push(format!("data.codec.device={device}")),
            "forecast" => out.push(format!("forecast.device={device}")),
            _ => out.push(format!("run.device={device}")),
        }
        out.extend(self.user_sets.iter().filter(|(s, _)| s == stage).map(|(_, kv)| kv.clone()));
        out
    }
}

/// `STAGE:KEY=VALUE` → (stage, `KEY=VALUE`).
fn split_stage_set(text: &str) -> Result<(String, String)> {
    match text.split_once(':') {
        Some((stage, kv)) if STAGES.contains(&stage) && kv.contains('=') => Ok((stage.to_string(), kv.to_string())),
        _ => bail!("pwm demo --set {text:?}: expected STAGE:KEY=VALUE with STAGE one of {}", STAGES.join(", ")),
    }
}
