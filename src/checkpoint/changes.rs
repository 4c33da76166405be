//! What a resume changes: the resolved config of the checkpoint against this run's, key by key.
//! Every change is logged (key, old, new); the changes that make the resume meaningless are
//! refused unless `checkpoint.allow_changes` lists them:
//! - any model or tokenizer size (`model.*`, `tokenizer.*`, dropout, `model.fused_kernels` and
//!   `model.attention`, which pick kernels for the same maths, excepted): the weights and
//!   optimizer state belong to another network, even where the shapes happen to match (a head
//!   count);
//! - `run.precision` and `run.schedule`;
//! - a different global batch when resharding (`global_batch`): the saved data position is a
//!   count of samples of the old batch.

use crate::config::diff::{changes, flat_keys, Change};
use crate::config::Config;
use anyhow::{bail, Result};
use tracing::info;

/// The pseudo-key `checkpoint.allow_changes` names to allow a global-batch change on resharding.
pub const GLOBAL_BATCH: &str = "global_batch";

/// Whether changing `key` on resume makes the resume meaningless.
fn is_meaningless(key: &str) -> bool {
    let shape = (key.starts_with("model.") || key.starts_with("tokenizer.")) && !key.rsplit('.').next().is_some_and(|leaf| leaf.contains("dropout"));
    let shape = shape && key != "model.fused_kernels" && key != "model.attention";
    shape || key == "run.precision" || key == "run.schedule"
}

/// Global batch per optimizer step of a config on `world` ranks.
fn global_batch(batch: usize, accum: usize, world: usize) -> usize {
    batch * accum * world
}

/// Logs what changed since the checkpoint (`saved_toml`, saved on `saved_world` ranks) and
/// refuses what may not change; returns the changes.
pub fn check_resume_changes(saved_toml: &str, saved_world: usize, cfg: &Config, world: usize) -> Result<Vec<Change>> {
    let old = flat_keys(saved_toml)?;
    let new = flat_keys(&cfg.to_toml()?)?;
    let found = changes(&old, &new);
    for c in &found {
        info!("resume: config changed since the checkpoint: {c}");
    }
    let allowed = |key: &str| cfg.checkpoint.allow_changes.iter().any(|a| a == key);
    let refused: Vec<&Change> = found.iter().filter(|c| is_meaningless(&c.key) && !allowed(&c.key)).collect();
    if let Some(first) = refused.first() {
        bail!(
            "the checkpoint cannot resume with {first}{}: it changes what the saved weights and optimizer state mean; list the key in checkpoint.allow_changes to resume anyway, or start a new run directory",
            if refused.len() > 1 { format!(" (and {} more)", refused.len() - 1) } else { String::new() }
        );
    }
    if saved_world != world {
        let saved: Config = toml::from_str(saved_toml).unwrap_or_default();
        let (before, after) = (
            global_batch(saved.train.batch_size, saved.train.grad_accum, saved_world),
            global_batch(cfg.train.batch_size, cfg.train.grad_accum, world),
        );
        if before != after && !allowed(GLOBAL_BATCH) {
            bail!(
                "resharding from {saved_world} to {world} ranks changes the global batch from {before} to {after} samples (train.batch_size x train.grad_accum x ranks); set train.batch_size so it stays {before}, or list \"{GLOBAL_BATCH}\" in checkpoint.allow_changes"
            );
        }
    }
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn cfg(extra: &str) -> Config {
        Config::from_toml_str(&format!("[train]\nbatch_size = 4\n[model]\nnum_heads = 2\ndropout = 0.1\n{extra}"), Path::new("t.toml"), &[]).unwrap()
    }

    #[test]
    fn shape_changes_are_refused_unless_allowed_and_others_pass() {
        let saved = cfg("").to_toml().unwrap();
        let mut heads = cfg("");
        heads.model.insert("num_heads".into(), 4.into());
        let e = check_resume_changes(&saved, 1, &heads, 1).unwrap_err().to_string();
        assert!(e.contains("`model.num_heads` 2 -> 4") && e.contains("allow_changes"), "{e}");
        heads.checkpoint.allow_changes = vec!["model.num_heads".into()];
        assert_eq!(check_resume_changes(&saved, 1, &heads, 1).unwrap().len(), 2, "the key and allow_changes itself");
        let mut lr = cfg("");
        lr.optim.lr = 0.5;
        lr.model.insert("dropout".into(), 0.2.into());
        lr.model.insert("fused_kernels".into(), false.into());
        lr.model.insert("attention".into(), "prefix".into());
        assert_eq!(check_resume_changes(&saved, 1, &lr, 1).unwrap().len(), 4, "lr, dropout, fused_kernels and attention pass");
        // Resharding 1 -> 2 ranks at batch 4 doubles the global batch; batch 2 keeps it.
        let e = check_resume_changes(&saved, 1, &cfg(""), 2).unwrap_err().to_string();
        assert!(e.contains("global batch from 4 to 8"), "{e}");
        let mut half = cfg("");
        half.train.batch_size = 2;
        check_resume_changes(&saved, 1, &half, 2).unwrap();
    }
}
