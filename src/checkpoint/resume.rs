//! The resume rule: when the run directory holds a valid checkpoint, the same command line
//! resumes from the newest one (initial-weight options are then ignored). Never start fresh
//! silently: the caller logs which checkpoint was loaded, and a requested step that is not
//! there is refused.

use super::store::{verify, CheckpointStore};
use super::Manifest;
use crate::config::{CheckpointConfig, OnCorrupt, ResumePolicy};
use anyhow::{bail, Result};
use std::path::PathBuf;

/// A verified checkpoint to resume from.
#[derive(Debug, Clone)]
pub struct ResumePoint {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// Newer checkpoints that were damaged and skipped (for the log).
    pub skipped: Vec<(PathBuf, String)>,
}

/// Applies the resume rule to `store`; `Ok(None)` means a fresh start.
pub fn find_resume_point(store: &CheckpointStore, cfg: &CheckpointConfig) -> Result<Option<ResumePoint>> {
    // Every step directory, the damaged ones included: a checkpoint whose manifest went missing
    // is reported (or refused), never silently passed over.
    let list = store.candidates()?;
    if list.is_empty() {
        if cfg.resume_step != 0 {
            bail!("checkpoint.resume_step = {} was asked for, but {} holds no checkpoint", cfg.resume_step, store.root.display());
        }
        return Ok(None);
    }
    if cfg.resume == ResumePolicy::Never {
        bail!(
            "{} already holds checkpoints (newest: step {}) and checkpoint.resume = \"never\"; choose another run directory",
            store.root.display(),
            list[0].0
        );
    }
    if cfg.resume_step != 0 {
        let Some((_, dir)) = list.iter().find(|(s, _)| *s == cfg.resume_step) else {
            let have: Vec<u64> = list.iter().map(|(s, _)| *s).collect();
            bail!("checkpoint.resume_step = {} is not in {} (have steps {have:?})", cfg.resume_step, store.root.display());
        };
        let manifest = verify(dir)?;
        return Ok(Some(ResumePoint { dir: dir.clone(), manifest, skipped: vec![] }));
    }
    let mut skipped = Vec::new();
    for (_, dir) in &list {
        match verify(dir) {
            Ok(manifest) => return Ok(Some(ResumePoint { dir: dir.clone(), manifest, skipped })),
            Err(e) if cfg.on_corrupt == OnCorrupt::Fallback => skipped.push((dir.clone(), format!("{e:#}"))),
            Err(e) => bail!("{e:#} (checkpoint.on_corrupt = \"refuse\"; set it to \"fallback\" to resume from an older one)"),
        }
    }
    let reasons: Vec<String> = skipped.iter().map(|(_, e)| e.clone()).collect();
    bail!("no valid checkpoint in {}: {}", store.root.display(), reasons.join("; "))
}
