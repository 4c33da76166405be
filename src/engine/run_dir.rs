//! Taking ownership of a run directory before the first step (rank 0):
//!
//! 1. a directory that is not a pwm run directory but holds files pwm would write is refused,
//!    never overwritten or appended to;
//! 2. the run lock ([`super::run_lock`]) is taken, so a second trainer is refused;
//! 3. what a failed or killed save left behind (`checkpoints/.tmp-step-*`, half-pruned
//!    `checkpoints/.prune-*`, temporary files of atomic writes) is removed — safe only because
//!    this process now owns the directory;
//! 4. the directory is proven writable by writing (and fsyncing) a probe file, so a read-only
//!    or full disk stops the run before the first step rather than at the first save.

use super::run_lock::{RunLock, LOCK_FILE};
use crate::io::durable;
use anyhow::{bail, Context, Result};
use std::fs;
use std::path::Path;
use tracing::{info, warn};

/// Entries pwm writes into a run directory; finding any of them in a directory without the
/// lock file means the directory belongs to something else (or to a pwm older than the lock).
const PWM_ENTRIES: [&str; 5] = ["config.toml", "metrics.jsonl", "eval.jsonl", "checkpoints", "tb"];

/// Bytes written by the writability probe: enough to fail on a full disk's last free blocks.
const PROBE_BYTES: usize = 1 << 16;

/// Claims `run_dir` for this run (see the module docs); the returned lock must live as long as
/// the run.
pub fn claim_run_dir(run_dir: &Path) -> Result<RunLock> {
    refuse_foreign_dir(run_dir)?;
    fs::create_dir_all(run_dir).with_context(|| format!("cannot create run directory {}", run_dir.display()))?;
    let lock = RunLock::acquire(run_dir)?;
    if let Some(h) = &lock.stale {
        let state = if h.is_dead_here() { "is no longer running" } else { "released nothing (killed, or on a host where its state cannot be checked)" };
        warn!(
            "stale run lock in {}: pwm train pid {} on host {} {state}; taking over",
            run_dir.display(),
            h.pid,
            h.host
        );
    }
    remove_stale_temporaries(run_dir)?;
    check_writable(run_dir)?;
    Ok(lock)
}

/// Refuses a non-empty directory that has no pwm lock file but holds entries pwm would write,
/// unless it is a run directory written by a pwm before the lock (its `config.toml` is a pwm
/// config).
pub fn refuse_foreign_dir(run_dir: &Path) -> Result<()> {
    if !run_dir.exists() {
        return Ok(());
    }
    if !run_dir.is_dir() {
        bail!("run directory {} exists and is not a directory", run_dir.display());
    }
    if run_dir.join(LOCK_FILE).is_file() {
        return Ok(());
    }
    let clashes: Vec<&str> = PWM_ENTRIES.iter().copied().filter(|e| run_dir.join(e).exists()).collect();
    if clashes.is_empty() {
        return Ok(());
    }
    let cfg = run_dir.join("config.toml");
    let legacy_pwm = fs::read_to_string(&cfg).is_ok_and(|t| crate::config::Config::from_toml_str(&t, &cfg, &[]).is_ok());
    if legacy_pwm {
        return Ok(());
    }
    bail!(
        "{} is not a pwm run directory (no {LOCK_FILE}, and no pwm config.toml) but holds {}, which pwm would overwrite or append to; choose another --run-dir",
        run_dir.display(),
        clashes.join(", ")
    )
}

/// Removes what torn saves and atomic writes left: `checkpoints/.tmp-step-*`,
/// `checkpoints/.prune-*` and `.<name>.tmp-<pid>` files in the run directory and `checkpoints/`.
pub fn remove_stale_temporaries(run_dir: &Path) -> Result<()> {
    for dir in [run_dir.to_path_buf(), run_dir.join("checkpoints")] {
        let Ok(entries) = fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let stale = name.starts_with(".tmp-step-") || name.starts_with(".prune-") || durable::is_atomic_temp_name(&name);
            if !stale {
                continue;
            }
            let path = e.path();
            let removed = if path.is_dir() { fs::remove_dir_all(&path) } else { fs::remove_file(&path) };
            removed.with_context(|| format!("cannot remove {}, left by an earlier failed or killed save", path.display()))?;
            info!("removed {}, left by an earlier failed or killed save", path.display());
        }
    }
    Ok(())
}

/// Writes, fsyncs and removes a probe file in the run directory and in `checkpoints/`.
pub fn check_writable(run_dir: &Path) -> Result<()> {
    let ckpts = run_dir.join("checkpoints");
    fs::create_dir_all(&ckpts).with_context(|| format!("run directory {} is not writable: cannot create {}", run_dir.display(), ckpts.display()))?;
    for dir in [run_dir, ckpts.as_path()] {
        let probe = dir.join(".pwm-write-probe");
        let written = durable::write_synced(&probe, &[0u8; PROBE_BYTES]);
        let _ = fs::remove_file(&probe);
        written.with_context(|| format!("run directory {} is not writable (checked before the first step)", run_dir.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_foreign_directory_with_pwm_file_names_is_refused_untouched() {
        let d = tempfile::tempdir().unwrap();
        fs::write(d.path().join("config.toml"), "name = 'not pwm'\nanswer = 42\n").unwrap();
        fs::write(d.path().join("metrics.jsonl"), "theirs\n").unwrap();
        let e = claim_run_dir(d.path()).unwrap_err().to_string();
        assert!(e.contains("not a pwm run directory") && e.contains("config.toml") && e.contains("metrics.jsonl"), "{e}");
        assert_eq!(fs::read_to_string(d.path().join("metrics.jsonl")).unwrap(), "theirs\n");
        assert!(!d.path().join(LOCK_FILE).exists(), "refused before anything was written");
        // Unrelated files alone are no clash; nor is a run directory of an older pwm.
        let other = tempfile::tempdir().unwrap();
        fs::write(other.path().join("notes.txt"), "x").unwrap();
        claim_run_dir(other.path()).unwrap();
        let legacy = tempfile::tempdir().unwrap();
        fs::write(legacy.path().join("config.toml"), "[run]\nname = \"old\"\n").unwrap();
        claim_run_dir(legacy.path()).unwrap();
    }

    #[test]
    fn stale_temporaries_are_removed_and_the_rest_kept() {
        let d = tempfile::tempdir().unwrap();
        let ck = d.path().join("checkpoints");
        fs::create_dir_all(ck.join(".tmp-step-00000012")).unwrap();
        fs::create_dir_all(ck.join("step-00000006")).unwrap();
        fs::write(d.path().join(".config.toml.tmp-4242"), "half").unwrap();
        fs::write(d.path().join("config.toml"), "[run]\n").unwrap();
        let _lock = claim_run_dir(d.path()).unwrap();
        assert!(!ck.join(".tmp-step-00000012").exists());
        assert!(!d.path().join(".config.toml.tmp-4242").exists());
        assert!(ck.join("step-00000006").exists() && d.path().join("config.toml").exists());
    }
}
