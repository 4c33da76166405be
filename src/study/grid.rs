//! The study file (`pwm study CONFIG.toml`): which stages to run and the grid of cells.
//!
//! A cell is one fine-tuning run: a forecast horizon, a frame loss (CE, or DFL with its β), a
//! pretraining level, a text task, ego status on or off, and a seed. `design = "one_at_a_time"`
//! (the paper's ablations) varies one axis at a time around the base cell (each axis's first
//! value); `design = "product"` runs every combination.

use crate::config::apply_override;
use crate::planner::config::TextTask;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `[study]`: the stages and their configs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StudySection {
    /// Token shards every cell trains and is evaluated on.
    pub shards: PathBuf,
    /// A `pwm tokenize` config that makes `shards` when they are missing (empty = must exist).
    pub tokenize_config: String,
    pub tokenize_set: Vec<String>,
    /// Token shards of a held-out split every cell is evaluated on instead of the last clips of
    /// `shards` (the anticipation split, say; tokenised with the same codec). Empty = none.
    pub eval_shards: PathBuf,
    /// A `pwm tokenize` config that makes `eval_shards` when they are missing.
    pub eval_tokenize_config: String,
    pub eval_tokenize_set: Vec<String>,
    /// The pretraining config (its steps come from `pretrain_steps`).
    pub pretrain_config: PathBuf,
    pub pretrain_set: Vec<String>,
    /// Pretraining steps of each level named on the `pretrain` axis (`none` = no pretraining).
    pub pretrain_steps: BTreeMap<String, u64>,
    /// The fine-tuning config every cell starts from.
    pub finetune_config: PathBuf,
    pub finetune_set: Vec<String>,
    pub finetune_steps: u64,
    /// Seeds per cell (`run.seed` = 0, 1, …).
    pub seeds: u64,
    /// Held-out scenes (the shards' last clips), the same for every cell.
    pub eval_clips: usize,
    /// Bootstrap resamples of the 95 % intervals.
    pub bootstrap: usize,
    /// `one_at_a_time` or `product`.
    pub design: Design,
    /// Stop after this many cells were run in this invocation (0 = run them all): what an
    /// interrupted study looks like, for tests.
    pub stop_after_cells: usize,
    /// Where every pretraining, fine-tuning and evaluation runs (`cpu`, `cuda`, `cuda:N`): set
    /// as `run.device` of the runs and as the evaluation's device.
    pub device: crate::config::DeviceSetting,
    /// Held-out clips planned at once in the evaluation (`eval.batch_size`; 1 = the batch-1
    /// loop, with CUDA graphs on a GPU).
    pub eval_batch_size: usize,
    /// Held-out clips on which each cell also measures where its action queries attend
    /// (`eval.attention_clips`, `planner::attention_share`); 0 = not measured.
    pub attention_clips: usize,
}

impl Default for StudySection {
    fn default() -> Self {
        Self {
            shards: PathBuf::from("checkpoints/shards/study"),
            tokenize_config: String::new(),
            tokenize_set: Vec::new(),
            eval_shards: PathBuf::new(),
            eval_tokenize_config: String::new(),
            eval_tokenize_set: Vec::new(),
            pretrain_config: PathBuf::from("configs/debug/pretrain.toml"),
            pretrain_set: Vec::new(),
            pretrain_steps: BTreeMap::from([("short".into(), 50), ("full".into(), 200)]),
            finetune_config: PathBuf::from("configs/debug/finetune_nuscenes.toml"),
            finetune_set: Vec::new(),
            finetune_steps: 300,
            seeds: 1,
            eval_clips: 500,
            bootstrap: 1000,
            design: Design::OneAtATime,
            stop_after_cells: 0,
            device: crate::config::DeviceSetting::Cpu,
            eval_batch_size: 1,
            attention_clips: 32,
        }
    }
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Design {
    OneAtATime,
    Product,
}

/// The frame loss of a cell.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum FrameLoss {
    Ce,
    Dfl,
}

/// `[grid]`: the values of each axis; the first is the base cell's.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Grid {
    /// Forecast frames (`data.future_frames`; 0 = forecasting off).
    pub horizon: Vec<usize>,
    pub frame_loss: Vec<FrameLoss>,
    /// β of the DFL (`schedule.dfl_weights.beta_static`; CE cells ignore it).
    pub beta: Vec<f64>,
    /// Pretraining levels: `none` or a key of `study.pretrain_steps`.
    pub pretrain: Vec<String>,
    pub text_task: Vec<TextTask>,
    pub ego_status: Vec<bool>,
}

impl Default for Grid {
    fn default() -> Self {
        Self { horizon: vec![2], frame_loss: vec![FrameLoss::Dfl], beta: vec![0.4], pretrain: vec!["full".into()], text_task: vec![TextTask::Scene], ego_status: vec![true] }
    }
}

/// A parsed study file.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct StudyConfig {
    pub study: StudySection,
    pub grid: Grid,
}

/// One cell's settings, without the seed.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CellSpec {
    pub horizon: usize,
    pub frame_loss: FrameLoss,
    pub beta: f64,
    pub pretrain: String,
    pub text_task: TextTask,
    pub ego_status: bool,
}

impl CellSpec {
    /// A directory-safe name that says every setting.
    pub fn id(&self) -> String {
        let loss = match self.frame_loss {
            FrameLoss::Ce => "ce".to_string(),
            FrameLoss::Dfl => format!("dfl{}", self.beta),
        };
        let text = format!("{:?}", self.text_task).to_lowercase();
        format!("h{}-{loss}-pre_{}-text_{text}-ego_{}", self.horizon, self.pretrain, if self.ego_status { "on" } else { "off" })
    }

    /// The fine-tuning overrides of this cell.
    pub fn finetune_sets(&self) -> Vec<String> {
        let text = format!("{:?}", self.text_task).to_lowercase();
        vec![
            format!("data.future_frames={}", self.horizon),
            format!("schedule.dfl={}", self.frame_loss == FrameLoss::Dfl),
            format!("schedule.dfl_weights.beta_static={}", self.beta),
            format!("schedule.text_task=\"{text}\""),
            format!("schedule.ego_status={}", self.ego_status),
        ]
    }
}

impl StudyConfig {
    /// Reads `path` and applies `--set study.…` / `--set grid.…` overrides.
    pub fn load(path: &Path, sets: &[String]) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read study file {}", path.display()))?;
        let mut table: toml::Table = toml::from_str(&text).map_err(|e| anyhow!("study file {}: {}", path.display(), e.message()))?;
        for s in sets {
            apply_override(&mut table, s).with_context(|| format!("--set {s}"))?;
        }
        let cfg: Self = serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| anyhow!("study file {}: key `{}`: {}", path.display(), e.path(), e.inner()))?;
        cfg.validate(&path.display().to_string())?;
        Ok(cfg)
    }

    fn validate(&self, file: &str) -> Result<()> {
        let g = &self.grid;
        for (key, n) in [("horizon", g.horizon.len()), ("frame_loss", g.frame_loss.len()), ("beta", g.beta.len()), ("pretrain", g.pretrain.len()), ("text_task", g.text_task.len()), ("ego_status", g.ego_status.len())] {
            if n == 0 {
                bail!("study file {file}: key `grid.{key}` is empty: expected at least one value");
            }
        }
        if let Some(level) = g.pretrain.iter().find(|l| l.as_str() != "none" && !self.study.pretrain_steps.contains_key(*l)) {
            bail!("study file {file}: key `grid.pretrain` names `{level}`, which `study.pretrain_steps` does not define (it has {:?}; `none` = no pretraining)", self.study.pretrain_steps.keys().collect::<Vec<_>>());
        }
        if let Some(b) = g.beta.iter().find(|b| !(b.is_finite() && **b >= 0.0)) {
            bail!("study file {file}: key `grid.beta` holds {b}: expected a non-negative number");
        }
        let s = &self.study;
        if s.seeds == 0 || s.eval_clips == 0 || s.finetune_steps == 0 || s.bootstrap < 100 {
            bail!("study file {file}: keys `study.seeds`, `study.eval_clips`, `study.finetune_steps` must be ≥ 1 and `study.bootstrap` ≥ 100 (got {}, {}, {}, {})", s.seeds, s.eval_clips, s.finetune_steps, s.bootstrap);
        }
        Ok(())
    }

    /// The base cell: every axis at its first value.
    pub fn base(&self) -> CellSpec {
        let g = &self.grid;
        CellSpec { horizon: g.horizon[0], frame_loss: g.frame_loss[0], beta: g.beta[0], pretrain: g.pretrain[0].clone(), text_task: g.text_task[0], ego_status: g.ego_status[0] }
    }

    /// The cells of the design, base first, without duplicates (a CE cell ignores β, so CE
    /// cells that differ only in β are one).
    pub fn cells(&self) -> Vec<CellSpec> {
        let g = &self.grid;
        let base = self.base();
        let mut out: Vec<CellSpec> = Vec::new();
        let mut push = |mut c: CellSpec| {
            if c.frame_loss == FrameLoss::Ce {
                c.beta = base.beta;
            }
            if !out.iter().any(|o| o.id() == c.id()) {
                out.push(c);
            }
        };
        match self.study.design {
            Design::OneAtATime => {
                push(base.clone());
                g.horizon.iter().for_each(|&horizon| push(CellSpec { horizon, ..base.clone() }));
                g.frame_loss.iter().for_each(|&frame_loss| push(CellSpec { frame_loss, ..base.clone() }));
                // β is a DFL knob: its cells use the DFL whatever the base loss.
                g.beta.iter().for_each(|&beta| push(CellSpec { beta, frame_loss: FrameLoss::Dfl, ..base.clone() }));
                g.pretrain.iter().for_each(|p| push(CellSpec { pretrain: p.clone(), ..base.clone() }));
                g.text_task.iter().for_each(|&text_task| push(CellSpec { text_task, ..base.clone() }));
                g.ego_status.iter().for_each(|&ego_status| push(CellSpec { ego_status, ..base.clone() }));
            }
            Design::Product => {
                for &horizon in &g.horizon {
                    for &frame_loss in &g.frame_loss {
                        for &beta in &g.beta {
                            for pretrain in &g.pretrain {
                                for &text_task in &g.text_task {
                                    for &ego_status in &g.ego_status {
                                        push(CellSpec { horizon, frame_loss, beta, pretrain: pretrain.clone(), text_task, ego_status });
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str, sets: &[&str]) -> Result<StudyConfig> {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("s.toml");
        std::fs::write(&p, text).unwrap();
        StudyConfig::load(&p, &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>())
    }

    #[test]
    fn one_at_a_time_varies_each_axis_around_the_base() {
        let c = parse("[grid]\nhorizon = [2, 0, 4]\nframe_loss = [\"dfl\", \"ce\"]\nbeta = [0.4, 0.1, 1.0]\npretrain = [\"full\", \"none\"]\n", &[]).unwrap();
        let cells = c.cells();
        // base + 2 horizons + CE + 2 β + no pretraining.
        assert_eq!(cells.len(), 7, "{:?}", cells.iter().map(CellSpec::id).collect::<Vec<_>>());
        assert_eq!(cells[0], c.base());
        assert_eq!(cells[0].id(), "h2-dfl0.4-pre_full-text_scene-ego_on");
        assert!(cells.iter().all(|x| [x.horizon != 2, x.frame_loss != FrameLoss::Dfl, x.beta != 0.4, x.pretrain != "full"].iter().filter(|&&d| d).count() <= 1));
        assert!(cells[0].finetune_sets().contains(&"schedule.text_task=\"scene\"".to_string()));
        let product = parse("[study]\ndesign = \"product\"\n[grid]\nhorizon = [2, 0]\nframe_loss = [\"dfl\", \"ce\"]\nbeta = [0.4, 0.7]\n", &[]).unwrap();
        // 2 horizons × (DFL at 2 β + one CE) = 6.
        assert_eq!(product.cells().len(), 6);
    }

    #[test]
    fn bad_study_files_name_the_key() {
        let e = parse("[grid]\npretrain = [\"long\"]\n", &[]).unwrap_err().to_string();
        assert!(e.contains("grid.pretrain") && e.contains("long"), "{e}");
        let e = parse("[grid]\nhorizon = []\n", &[]).unwrap_err().to_string();
        assert!(e.contains("grid.horizon"), "{e}");
        let e = parse("[study]\nseedz = 2\n", &[]).unwrap_err().to_string();
        assert!(e.contains("seedz"), "{e}");
        let c = parse("", &["study.seeds=3", "grid.horizon=[0, 5]"]).unwrap();
        assert_eq!((c.study.seeds, c.grid.horizon.clone()), (3, vec![0, 5]));
    }
}
