//! Configuration: TOML files, `--set a.b=value` overrides, typed sections, validation.
//!
//! Loading goes file → TOML table → overrides applied → typed [`Config`]. Every error names the
//! file, the key path and what was expected, in one line (no backtrace). Sections owned by a
//! schedule (`[model]`, `[tokenizer]`, `[data]`, `[schedule]`) stay raw here and are typed with
//! [`Config::section`], which reports errors with the same precision.

pub mod diff;
pub mod limits;
mod choices;
mod overrides;
mod sections;

pub use choices::*;
pub use overrides::{apply_override, command_options};
pub use sections::*;

use anyhow::{anyhow, bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The whole configuration of a run.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub run: RunConfig,
    pub train: TrainConfig,
    pub optim: OptimConfig,
    pub checkpoint: CheckpointConfig,
    pub logging: LoggingConfig,
    pub dist: DistConfig,
    /// Model section, typed by the schedule (transformer sizes, …).
    pub model: toml::Table,
    /// Image tokenizer section, typed by the schedules that use it.
    pub tokenizer: toml::Table,
    /// Data sources, typed by the schedule.
    pub data: toml::Table,
    /// Schedule-specific knobs (task mix, loss weights, …).
    pub schedule: toml::Table,
    /// Where the config came from (file name used in error messages); not part of the schema.
    #[serde(skip)]
    pub source: PathBuf,
}

impl Config {
    /// Reads `path`, applies `overrides` (`a.b=value`) and validates.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config file {}", path.display()))?;
        Self::from_toml_str(&text, path, overrides)
    }

    /// Parses a config from TOML text; `source` names it in errors.
    pub fn from_toml_str(text: &str, source: &Path, overrides: &[String]) -> Result<Self> {
        let name = source.display().to_string();
        let mut table: toml::Table = toml::from_str(text)
            .map_err(|e| anyhow!("config {name}: {}", one_line(&e.to_string())))?;
        if table.is_empty() {
            // An empty file (or one of comments only) would train every default silently.
            bail!("config {name}: the file is empty; a config needs at least a [run] section (see configs/debug/)");
        }
        for item in overrides {
            apply_override(&mut table, item).with_context(|| format!("config {name}: --set {item}"))?;
        }
        let mut config: Config = deserialize_table(table, &name, "")?;
        config.source = source.to_path_buf();
        config.validate()?;
        Ok(config)
    }

    /// Types the raw section `name` (`model`, `tokenizer`, `data`, `schedule`) as `T`, with
    /// errors naming the key path, e.g. `model.hidden_size`.
    pub fn section<T: DeserializeOwned>(&self, name: &str) -> Result<T> {
        let table = match name {
            "model" => &self.model,
            "tokenizer" => &self.tokenizer,
            "data" => &self.data,
            "schedule" => &self.schedule,
            other => bail!("no raw config section named `{other}`"),
        };
        deserialize_table(table.clone(), &self.source.display().to_string(), name)
    }

    /// Replaces a raw section with the resolved (defaults filled in) typed value, so that the
    /// saved `config.toml` shows every value the run used.
    pub fn resolve_section<T: Serialize>(&mut self, name: &str, value: &T) -> Result<()> {
        let table = toml::Table::try_from(value).context("serialising resolved config section")?;
        match name {
            "model" => self.model = table,
            "tokenizer" => self.tokenizer = table,
            "data" => self.data = table,
            "schedule" => self.schedule = table,
            other => bail!("no raw config section named `{other}`"),
        }
        Ok(())
    }

    /// The resolved configuration as TOML text.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string_pretty(self).context("serialising the resolved config")
    }

    /// The warm-up fits in the run (`train.steps`).
    pub fn check_warmup(&self) -> Result<()> {
        let (w, steps) = (self.optim.warmup_steps, self.train.steps);
        if w > steps {
            let how = if self.train.epochs > 0.0 { format!(", from train.epochs = {}", self.train.epochs) } else { String::new() };
            bail!("config {}: key `optim.warmup_steps`: warm-up of {w} steps is longer than the run (train.steps = {steps}{how})", self.source.display());
        }
        Ok(())
    }

    /// Checks values that parse but make no sense, naming the key.
    pub fn validate(&self) -> Result<()> {
        let f = self.source.display();
        let o = &self.optim;
        let err = |key: &str, msg: String| -> Result<()> { bail!("config {f}: key `{key}`: {msg}") };
        if !(o.lr > 0.0 && o.lr.is_finite()) {
            return err("optim.lr", format!("must be a positive number, got {}", o.lr));
        }
        if !(o.min_lr >= 0.0 && o.min_lr <= o.lr) {
            return err("optim.min_lr", format!("must be in [0, optim.lr = {}], got {}", o.lr, o.min_lr));
        }
        if self.train.steps == 0 {
            return err("train.steps", "must be at least 1".into());
        }
        if !(self.train.epochs >= 0.0 && self.train.epochs.is_finite()) {
            return err("train.epochs", format!("must be a non-negative number (0 = use train.steps), got {}", self.train.epochs));
        }
        // With `train.epochs`, the schedule derives `train.steps` and checks the warm-up then.
        if self.train.epochs == 0.0 {
            self.check_warmup()?;
        }
        if !(0.0..1.0).contains(&o.beta1) || !(0.0..1.0).contains(&o.beta2) {
            return err("optim.beta1", format!("betas must lie in [0, 1), got ({}, {})", o.beta1, o.beta2));
        }
        if !(o.eps > 0.0) {
            return err("optim.eps", format!("must be positive, got {}", o.eps));
        }
        if o.weight_decay < 0.0 {
            return err("optim.weight_decay", format!("must be non-negative, got {}", o.weight_decay));
        }
        if o.clip_norm < 0.0 {
            return err("optim.clip_norm", format!("must be non-negative (0 = off), got {}", o.clip_norm));
        }
        if self.train.batch_size == 0 {
            return err("train.batch_size", "must be at least 1".into());
        }
        if self.train.grad_accum == 0 {
            return err("train.grad_accum", "must be at least 1".into());
        }
        if self.checkpoint.keep < 2 {
            return err("checkpoint.keep", format!("must be at least 2 (a crash during a save must leave a valid one), got {}", self.checkpoint.keep));
        }
        if self.dist.bucket_mb <= 0.0 {
            return err("dist.bucket_mb", format!("must be positive, got {}", self.dist.bucket_mb));
        }
        match self.logging.profile_steps.as_slice() {
            [] => {}
            [first, last] if *first >= 1 && first <= last => {}
            other => return err("logging.profile_steps", format!("expected [first, last] with 1 <= first <= last, or [] for off; got {other:?}")),
        }
        if self.dist.timeout_s <= 0.0 {
            return err("dist.timeout_s", format!("must be positive, got {}", self.dist.timeout_s));
        }
        limits::check_shared_limits(self)
    }
}

/// Deserialises `table` into `T`, reporting the failing key as a dotted path under `prefix`.
fn deserialize_table<T: DeserializeOwned>(table: toml::Table, file: &str, prefix: &str) -> Result<T> {
    let value = toml::Value::Table(table);
    serde_path_to_error::deserialize(value).map_err(|e| {
        let inner = e.path().to_string();
        let path = match (prefix.is_empty(), inner == ".") {
            (true, _) => inner,
            (false, true) => prefix.to_string(),
            (false, false) => format!("{prefix}.{inner}"),
        };
        anyhow!("config {file}: key `{path}`: {}", one_line(&e.into_inner().to_string()))
    })
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str, sets: &[&str]) -> Result<Config> {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Config::from_toml_str(text, Path::new("test.toml"), &sets)
    }

    #[test]
    fn unknown_key_names_file_and_path() {
        let e = parse("[optim]\nlrr = 1.0\n", &[]).unwrap_err().to_string();
        assert!(e.contains("test.toml") && e.contains("optim") && e.contains("lrr"), "{e}");
    }

    #[test]
    fn wrong_type_names_path_and_expected_type() {
        let e = parse("[optim]\nlr = \"fast\"\n", &[]).unwrap_err().to_string();
        assert!(e.contains("optim.lr") && e.contains("f64"), "{e}");
    }

    #[test]
    fn overrides_apply_and_are_typed() {
        let c = parse("[optim]\nlr = 1.0\n", &["optim.lr=0.5", "train.steps=7", "run.name=abc"]).unwrap();
        assert_eq!(c.optim.lr, 0.5);
        assert_eq!(c.train.steps, 7);
        assert_eq!(c.run.name, "abc");
    }

    #[test]
    fn global_batch_sets_the_per_rank_batch_and_epochs_the_steps() {
        let mut c = parse("[train]\nglobal_batch = 8\ngrad_accum = 1\nepochs = 16.0\n[optim]\nwarmup_steps = 1000\n", &[]).unwrap();
        c.train.resolve_global_batch("t.toml", 2).unwrap();
        assert_eq!((c.train.batch_size, c.train.samples_per_step(2)), (4, 8), "the paper's batch 8 on 2 GPUs");
        // 1000 samples × 16 epochs / 8 per step.
        assert_eq!(c.train.steps_for_epochs(1000, 2), Some(2000));
        assert_eq!(c.train.steps_for_epochs(1001, 2), Some(2002), "a partial last step counts");
        c.train.steps = 2000;
        assert!(c.check_warmup().is_ok());
        c.train.steps = 500;
        let e = c.check_warmup().unwrap_err().to_string();
        assert!(e.contains("optim.warmup_steps") && e.contains("train.epochs = 16"), "{e}");
        let e = c.train.resolve_global_batch("t.toml", 3).unwrap_err().to_string();
        assert!(e.contains("train.global_batch") && e.contains("multiple of 3"), "{e}");
        let mut plain = parse("[train]\nbatch_size = 5\n", &[]).unwrap();
        plain.train.resolve_global_batch("t.toml", 4).unwrap();
        assert_eq!((plain.train.batch_size, plain.train.steps_for_epochs(10, 4)), (5, None), "unset: nothing derived");
        assert!(parse("[train]\nepochs = -1.0\n", &[]).unwrap_err().to_string().contains("train.epochs"));
    }

    #[test]
    fn bad_values_are_rejected() {
        assert!(parse("[optim]\nlr = -1.0\n", &[]).unwrap_err().to_string().contains("optim.lr"));
        let e = parse("[train]\nsteps = 10\n[optim]\nwarmup_steps = 20\n", &[]).unwrap_err().to_string();
        assert!(e.contains("optim.warmup_steps"), "{e}");
        assert!(parse("[run]\ndevice = \"tpu\"\n", &[]).unwrap_err().to_string().contains("run.device"));
    }

    #[test]
    fn an_empty_config_file_is_refused() {
        for text in ["", "  \n# only a comment\n"] {
            let e = parse(text, &[]).unwrap_err().to_string();
            assert!(e.contains("test.toml") && e.contains("empty"), "{e}");
        }
    }

    #[test]
    fn a_bad_choice_names_the_key_and_lists_the_allowed_values() {
        // Before the settings were typed, an unknown decay name ran as `constant`.
        let e = parse("[optim]\ndecay = \"cosin\"\n", &[]).unwrap_err().to_string();
        assert!(e.contains("test.toml") && e.contains("optim.decay") && e.contains("`cosin`"), "{e}");
        assert!(["constant", "cosine", "linear"].iter().all(|v| e.contains(&format!("`{v}`"))), "{e}");
        let e = parse("[run]\n", &["dist.backend=gloo"]).unwrap_err().to_string();
        assert!(e.contains("dist.backend") && e.contains("`none`") && e.contains("`nccl`"), "{e}");
        let e = parse("[run]\n", &["run.device=cuda:one"]).unwrap_err().to_string();
        assert!(e.contains("run.device") && e.contains("`cuda:N`"), "{e}");
    }

    #[test]
    fn choices_keep_their_toml_spelling() {
        let c = parse("[run]\nschedule = \"engine\"\ndevice = \"cuda:1\"\n[dist]\nbackend = \"none\"\n", &["optim.nonfinite=skip"]).unwrap();
        assert_eq!((c.run.schedule, c.run.device, c.dist.backend, c.optim.nonfinite), (Schedule::TestLm, DeviceSetting::CudaOrdinal(1), Backend::Single, NonFinite::Skip));
        let text = c.to_toml().unwrap();
        assert!(text.contains("schedule = \"engine\"") && text.contains("device = \"cuda:1\"") && text.contains("backend = \"none\""), "{text}");
    }

    #[test]
    fn raw_sections_are_typed_with_paths() {
        #[derive(Deserialize, Debug)]
        #[serde(deny_unknown_fields)]
        struct M {
            #[allow(dead_code)]
            hidden: usize,
        }
        let c = parse("[model]\nhidden = \"x\"\n", &[]).unwrap();
        let e = c.section::<M>("model").unwrap_err().to_string();
        assert!(e.contains("model.hidden"), "{e}");
    }

    #[test]
    fn resolved_config_round_trips() {
        let c = parse("[optim]\nlr = 0.25\n", &[]).unwrap();
        let back = Config::from_toml_str(&c.to_toml().unwrap(), Path::new("x"), &[]).unwrap();
        assert_eq!(back.optim, c.optim);
        assert_eq!(back.train, c.train);
    }
}
