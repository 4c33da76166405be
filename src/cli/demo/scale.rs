//! The demo's two scales: which embedded config each stage reads, and the overrides the scale
//! and the command line put on it.
//!
//! - `cpu` (`pwm demo`): the debug configs with the overrides the demo has always used, sized
//!   for two CPU cores (about 16 minutes there); it fine-tunes with forecasting, with it off, with
//!   cross-entropy and from scratch, so that all three of the paper's claims are tested, every
//!   run scored on the last 48 clips of the training shards.
//! - `gpu` (`pwm demo --scale gpu`): configs/small (the small GPU study grid's model on the study
//!   world's 64 × 112 frames at 4 Hz), sized for one 10-minute call on one H100; the same four
//!   fine-tunings, every run scored on the study's held-out anticipation split (510 scenes).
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
    /// The configs' run-name suffix (`debug`, `small`), kept by the ablation runs' names.
    pub run_suffix: &'static str,
    /// The scale's overrides of each stage (before the command line's).
    scale_sets: Vec<(&'static str, Vec<String>)>,
    /// The command line's `--set STAGE:KEY=VALUE`, split.
    user_sets: Vec<(String, String)>,
}

/// Scenes of the CPU demo's world and fine-tuning steps. Each fine-tuning step takes about
/// 0.14 s on two CPU cores, so the four fine-tunings make the demo about 16 minutes there
/// (measured 2026-12-17). 750 steps would fit in ten minutes, but then the planner fell behind
/// constant velocity (L2 1.12 against 0.99 m on the 48 held-out scenes), so the steps stay.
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
                // The CE and from-scratch fine-tunings make the report test all three claims.
                all_claims: true,
                eval_batch_size: 1,
                run_suffix: "debug",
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
                run_suffix: "small",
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::image_tokenizer::TokenizerConfig;
    use crate::planner::config::FinetuneData;
    use crate::schedule::pretrain::{PretrainData, PretrainSchedule};
    use crate::tokenize::TokenizeConfig;
    use std::path::Path;

    fn parsed(plan: &Plan, e: Embedded, stage: &str) -> Config {
        Config::from_toml_str(e.text, Path::new(e.path), &plan.sets(stage, &[])).unwrap_or_else(|err| panic!("{}: {err:#}", e.path))
    }

    fn model_key(cfg: &Config, key: &str) -> toml::Value {
        cfg.model.get(key).cloned().unwrap_or_else(|| panic!("[model] has no `{key}`"))
    }

    #[test]
    fn the_gpu_scale_configs_parse_and_fit_together() {
        let plan = Plan::new(Scale::Gpu, None, &[]).unwrap();
        assert_eq!(plan.device, DeviceSetting::Cuda);
        let (high_cfg, low_cfg) = (parsed(&plan, plan.tokenizer_high, "tokenizer-high"), parsed(&plan, plan.tokenizer_low, "tokenizer"));
        let (high, low): (TokenizerConfig, TokenizerConfig) = (high_cfg.section("tokenizer").unwrap(), low_cfg.section("tokenizer").unwrap());
        high.validate().unwrap();
        low.validate().unwrap();
        // Stage 2 loads stage 1's Q_h: the same network in both files.
        assert_eq!((high.high.clone(), high.low.clone()), (low.high.clone(), low.low.clone()));
        assert!(high.train_high && !low.train_high);

        // The shards are made at the tokenizer's frame sizes, with the study codec's grid and
        // codebook (configs/study/tokenize.toml), so pedestrians survive as the study says.
        let tok: TokenizeConfig = parsed(&plan, plan.tokenize, "tokenize").section("data").unwrap();
        let size = |s: [i64; 2]| [s[0] as u32, s[1] as u32];
        assert_eq!([tok.context_resolution, tok.dynamic_resolution], [size(low.high.image_size), size(low.low.arch.image_size)]);
        assert_eq!((tok.codec.kind.as_str(), tok.codec.device), ("learned", DeviceSetting::Cuda));
        let study: TokenizeConfig = Config::from_toml_str(include_str!("../../../configs/study/tokenize.toml"), Path::new("configs/study/tokenize.toml"), &[]).unwrap().section("data").unwrap();
        let grid = study.codec.patch.dynamic_grid;
        assert_eq!(low.low.code_grid(), [grid[0] as i64, grid[1] as i64]);
        assert_eq!(low.high.latent_grid(), low.low.code_grid(), "context and dynamic frames: the same code grid");
        assert_eq!(low.low.arch.codebook_size(), 1 << study.codec.patch.bits);
        assert_eq!(low.high.codebook_size(), 1 << study.codec.patch.bits);
        assert_eq!((tok.synth.fps, tok.synth.frames_per_scene, tok.synth.scenes), (study.synth.fps, study.synth.frames_per_scene, study.synth.scenes));

        // The held-out split: the study's anticipation scenes, the training world's rate and
        // scene length, another seed, >= 500 scenes, all of them scored.
        let held_out = plan.held_out.expect("the GPU scale has a held-out split");
        let split: TokenizeConfig = parsed(&plan, held_out, "held-out").section("data").unwrap();
        assert_eq!(split.synth.scenario, crate::world::ScenarioMode::Anticipation);
        assert_eq!((split.synth.fps, split.synth.frames_per_scene), (tok.synth.fps, tok.synth.frames_per_scene));
        assert!(split.synth.seed != tok.synth.seed && split.synth.scenes >= 500, "{:?}", split.synth);
        assert_eq!(split.codec.device, DeviceSetting::Cuda);

        // Pretraining and fine-tuning: the small GPU study grid's model (its overrides of the
        // debug configs), the same in both, and sequences within the positions.
        let (pre, ft) = (parsed(&plan, plan.pretrain, "pretrain"), parsed(&plan, plan.finetune, "finetune"));
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let grid = crate::study::grid::StudyConfig::load(&root.join("configs/study/grids/gpu.toml"), &[]).unwrap();
        let grid_pre = Config::load(&root.join(&grid.study.pretrain_config), &grid.study.pretrain_set).unwrap();
        for key in ["hidden_size", "num_layers", "num_heads", "intermediate_size", "rotary_dim", "max_position_embeddings", "qk_layernorm"] {
            assert_eq!(model_key(&pre, key), model_key(&ft, key), "model.{key}: pretraining and fine-tuning differ");
            assert_eq!(model_key(&pre, key), model_key(&grid_pre, key), "model.{key}: not the GPU study grid's");
        }
        assert_eq!((pre.train.batch_size, ft.train.steps), (grid_pre.train.batch_size, grid.study.finetune_steps));
        assert_eq!((pre.run.device, ft.run.device), (DeviceSetting::Cuda, DeviceSetting::Cuda));
        let max_pos = model_key(&pre, "max_position_embeddings").as_integer().unwrap() as usize;
        // A frame is its codes between a start and an end token.
        let (ctx, dynamic) = (low.high.latent_grid().iter().product::<i64>() as usize + 2, low.low.codes_per_frame() as usize + 2);
        let pd: PretrainData = pre.section("data").unwrap();
        pre.section::<PretrainSchedule>("schedule").unwrap().validate(plan.pretrain.path).unwrap();
        assert!(pd.clip_frames <= tok.synth.frames_per_scene && pd.context_every == tok.context_every, "{pd:?}");
        let video = pd.clip_frames * dynamic + pd.clip_frames.div_ceil(pd.context_every) * ctx;
        assert!(video <= max_pos, "pretraining clips of {video} tokens exceed {max_pos} positions");
        let fd: FinetuneData = ft.section("data").unwrap();
        fd.validate(plan.finetune.path, tok.synth.frames_per_scene, fd.waypoints).unwrap();
        assert_eq!(fd.eval_clips, split.synth.scenes, "data.eval_clips must score every held-out scene");
        // Two context frames, the history, the seed and forecast frames, and 100 tokens for
        // the prompt, command, ego status, answer and actions.
        let planning = 2 * ctx + (fd.history_frames + 1 + fd.future_frames) * dynamic + 100;
        assert!(planning <= max_pos, "planning sequences of about {planning} tokens exceed {max_pos} positions");
        assert!(fd.future_frames > 0 && plan.all_claims);
    }

    #[test]
    fn the_cpu_scale_is_the_demo_of_before_and_stage_sets_are_checked() {
        let plan = Plan::new(Scale::Cpu, None, &["pretrain:train.steps=30".into()]).unwrap();
        assert_eq!((plan.device, plan.held_out.is_none(), plan.all_claims), (DeviceSetting::Cpu, true, true));
        let pre = parsed(&plan, plan.pretrain, "pretrain");
        // The command line's override comes after the scale's 100 steps.
        assert_eq!(pre.train.steps, 30);
        assert_eq!(parsed(&plan, plan.finetune, "finetune").train.steps, CPU_FINETUNE_STEPS as u64);
        let tok: TokenizeConfig = parsed(&plan, plan.tokenize, "tokenize").section("data").unwrap();
        assert_eq!((tok.synth.scenes, tok.synth.fps, tok.dynamic_resolution), (CPU_SCENES, 12, [16, 32]));
        for bad in ["pretrain-train.steps=3", "pretraining:train.steps=3", "pretrain:train.steps"] {
            let e = Plan::new(Scale::Cpu, None, &[bad.into()]).unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("STAGE:KEY=VALUE") && e.contains("held-out"), "{e}");
        }
    }
}
