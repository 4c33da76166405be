//! One owner per run directory: an exclusive advisory lock on `<run dir>/pwm.lock`.
//!
//! Rank 0 takes the lock before it writes anything into the run directory and holds it for the
//! whole run. The kernel releases an advisory lock (`flock`) when its holder exits in any way,
//! SIGKILL included, so a crashed run never blocks the next one. The file also records the
//! holder's pid and host, for the message a second trainer gets, and is emptied on a clean
//! exit: a file that still names a holder when the lock is free was left by a process that was
//! killed, which the next start reports as a stale lock.
//!
//! The lock is std's `File::try_lock` (`flock(2)` on Linux); the pid / host record is
//! hand-written because no crate adds anything to a few lines of JSON.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Name of the lock file inside a run directory; its presence also marks a pwm run directory.
pub const LOCK_FILE: &str = "pwm.lock";

/// Who holds (or last held) a run directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LockHolder {
    pub pid: u32,
    pub host: String,
    /// Seconds since the Unix epoch when the lock was taken.
    pub since_unix: u64,
}

impl LockHolder {
    fn me() -> Self {
        let since_unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        Self { pid: std::process::id(), host: host_name(), since_unix }
    }

    /// Whether the recorded process is known to be gone: it ran on this host and its pid is not
    /// alive. On another host nothing can be known.
    pub fn is_dead_here(&self) -> bool {
        self.host == host_name() && !Path::new("/proc").join(self.pid.to_string()).exists()
    }
}

/// This machine's host name (Linux: `/proc/sys/kernel/hostname`).
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown-host".into())
}

/// The held lock of a run directory; dropping it marks the release and lets the lock go.
#[derive(Debug)]
pub struct RunLock {
    file: File,
    path: PathBuf,
    /// The holder recorded by a previous process that did not release the lock (it was killed).
    pub stale: Option<LockHolder>,
}

impl RunLock {
    /// Takes the lock of `run_dir` (which must exist), or fails with a one-line error naming
    /// the process that holds it.
    pub fn acquire(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open the run lock {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let who = match read_holder(&mut file) {
                    Some(h) => format!("pwm train pid {} on host {} (since unix time {})", h.pid, h.host, h.since_unix),
                    None => "another process".into(),
                };
                bail!(
                    "run directory {} is in use: {who} holds {}; wait for it to end or choose another --run-dir",
                    run_dir.display(),
                    path.display()
                );
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(e).with_context(|| format!("cannot lock {}", path.display())),
        }
        let stale = read_holder(&mut file);
        write_holder(&mut file, Some(&LockHolder::me()))
            .with_context(|| format!("run directory {} is not writable (checked before the first step): cannot write the run lock {}", run_dir.display(), path.display()))?;
        Ok(Self { file, path, stale })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Empty = released cleanly; the lock itself goes with the file handle.
        let _ = write_holder(&mut self.file, None);
    }
}

fn read_holder(file: &mut File) -> Option<LockHolder> {
    let mut text = String::new();
    file.seek(SeekFrom::Start(0)).ok()?;
    file.read_to_string(&mut text).ok()?;
    serde_json::from_str(text.trim()).ok()
}

fn write_holder(file: &mut File, holder: Option<&LockHolder>) -> std::io::Result<()> {
    file.set_len(0)?;
    file.seek(SeekFrom::Start(0))?;
    if let Some(h) = holder {
        file.write_all(serde_json::to_string(h).expect("plain struct").as_bytes())?;
        file.write_all(b"\n")?;
    }
    file.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_lock_is_refused_and_release_empties_the_record() {
        let d = tempfile::tempdir().unwrap();
        let first = RunLock::acquire(d.path()).unwrap();
        assert!(first.stale.is_none());
        let e = RunLock::acquire(d.path()).unwrap_err().to_string();
        assert!(e.contains("in use") && e.contains(&format!("pid {}", std::process::id())) && e.contains(&host_name()), "{e}");
        drop(first);
        assert_eq!(std::fs::read_to_string(d.path().join(LOCK_FILE)).unwrap(), "");
        let again = RunLock::acquire(d.path()).unwrap();
        assert!(again.stale.is_none(), "a clean release is not stale");
    }

    #[test]
    fn a_record_left_by_a_dead_process_is_reported_stale() {
        let d = tempfile::tempdir().unwrap();
        // pid 0 is never a user process: /proc/0 does not exist.
        let dead = LockHolder { pid: 0, host: host_name(), since_unix: 1 };
        std::fs::write(d.path().join(LOCK_FILE), serde_json::to_string(&dead).unwrap()).unwrap();
        let lock = RunLock::acquire(d.path()).unwrap();
        let stale = lock.stale.clone().expect("stale record");
        assert_eq!(stale, dead);
        assert!(stale.is_dead_here());
    }
}
