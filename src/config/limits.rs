//! Bounds on values that parse but cannot run: each is a one-line config error naming the file
//! and key, never a panic, an allocation abort or a silent default.
//!
//! The shared sections are checked here from [`super::Config::validate`]; the schedules check
//! their own sections (model sizes, dropout, loss weights) with the helpers below, so every
//! message has the same form.

use super::Config;
use anyhow::{bail, Result};

/// Largest per-rank micro-batch accepted. Far above any batch that fits a device at these model
/// sizes; a larger one is a typo that would abort in an allocation instead of failing cleanly.
pub const MAX_BATCH_SIZE: usize = 65_536;

/// Most intra-op threads accepted (`run.threads`); beyond any machine pwm runs on.
pub const MAX_THREADS: usize = 1024;

/// The levels `logging.level` accepts (an unknown one would filter out every log line).
pub const LOG_LEVELS: [&str; 6] = ["off", "error", "warn", "info", "debug", "trace"];

/// Checks the bounds of the shared sections.
pub(super) fn check_shared_limits(cfg: &Config) -> Result<()> {
    let f = cfg.source.display().to_string();
    if cfg.train.batch_size > MAX_BATCH_SIZE {
        bail!("config {f}: key `train.batch_size`: {} samples per rank cannot be allocated sensibly; expected at most {MAX_BATCH_SIZE}", cfg.train.batch_size);
    }
    if cfg.train.grad_accum > MAX_BATCH_SIZE {
        bail!("config {f}: key `train.grad_accum`: expected at most {MAX_BATCH_SIZE}, got {}", cfg.train.grad_accum);
    }
    if cfg.run.threads > MAX_THREADS {
        bail!("config {f}: key `run.threads`: expected 0 (libtorch's default) to {MAX_THREADS}, got {}", cfg.run.threads);
    }
    if !LOG_LEVELS.contains(&cfg.logging.level.as_str()) {
        bail!("config {f}: key `logging.level`: expected one of {LOG_LEVELS:?}, got {:?}", cfg.logging.level);
    }
    if let [first, last] = cfg.logging.profile_steps.as_slice() {
        if *last > cfg.train.steps {
            bail!("config {f}: key `logging.profile_steps`: the window [{first}, {last}] ends after the run (train.steps = {})", cfg.train.steps);
        }
    }
    Ok(())
}

/// A size that must be at least 1.
pub fn check_positive(file: &str, key: &str, value: i64) -> Result<()> {
    if value < 1 {
        bail!("config {file}: key `{key}`: must be at least 1, got {value}");
    }
    Ok(())
}

/// A dropout probability: in [0, 1).
pub fn check_dropout(file: &str, key: &str, p: f64) -> Result<()> {
    if !(0.0..1.0).contains(&p) {
        bail!("config {file}: key `{key}`: a dropout probability must be in [0, 1), got {p}");
    }
    Ok(())
}

/// A loss weight (or focal-loss weight): finite and not negative.
pub fn check_weight(file: &str, key: &str, w: f64) -> Result<()> {
    if !(w.is_finite() && w >= 0.0) {
        bail!("config {file}: key `{key}`: a loss weight must be a finite number >= 0, got {w}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn err(text: &str) -> String {
        Config::from_toml_str(text, Path::new("t.toml"), &[]).unwrap_err().to_string()
    }

    #[test]
    fn shared_values_beyond_reason_are_one_line_errors() {
        for (text, key) in [
            ("[train]\nbatch_size = 100000000\n", "train.batch_size"),
            ("[run]\nthreads = 100000\n", "run.threads"),
            ("[logging]\nlevel = \"verbose\"\n", "logging.level"),
            ("[train]\nsteps = 10\n[logging]\nprofile_steps = [5, 20]\n", "logging.profile_steps"),
        ] {
            let e = err(text);
            assert!(e.contains("t.toml") && e.contains(key) && !e.contains('\n'), "{text}: {e}");
        }
        assert!(check_dropout("f", "model.dropout", 1.0).is_err() && check_dropout("f", "model.dropout", 0.0).is_ok());
        assert!(check_weight("f", "w", -0.5).is_err() && check_weight("f", "w", f64::NAN).is_err() && check_weight("f", "w", 0.0).is_ok());
        assert!(check_positive("f", "model.num_heads", 0).unwrap_err().to_string().contains("model.num_heads"));
    }
}
