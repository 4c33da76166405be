//! Durable file operations: write + fsync, atomic replace by rename, directory fsync, CRC32C.
//!
//! A crash (even SIGKILL) between any two of these calls leaves either the old or the new
//! content visible under the final name, never a half-written file.

use anyhow::{Context, Result};
use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::Path;

/// Writes `bytes` to `path` and fsyncs the file.
pub fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    f.write_all(bytes).with_context(|| format!("cannot write {}", path.display()))?;
    f.sync_all().with_context(|| format!("cannot fsync {}", path.display()))
}

/// Fsyncs an existing file.
pub fn sync_file(path: &Path) -> Result<()> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("cannot fsync {}", path.display()))
}

/// Fsyncs a directory, making renames and creations inside it durable.
pub fn sync_dir(path: &Path) -> Result<()> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("cannot fsync directory {}", path.display()))
}

/// The directory holding `path` (`.` for a bare file name, whose parent is "").
fn parent_dir(path: &Path) -> &Path {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// The temporary name [`write_atomic`] writes `path` under before renaming it into place.
pub fn atomic_temp_path(path: &Path) -> std::path::PathBuf {
    let dir = parent_dir(path);
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    dir.join(format!(".{name}.tmp-{}", std::process::id()))
}

/// Whether a file name is one of [`atomic_temp_path`]'s (`.<name>.tmp-<pid>`): what a process
/// killed inside [`write_atomic`] leaves behind.
pub fn is_atomic_temp_name(name: &str) -> bool {
    name.starts_with('.')
        && name.rsplit_once(".tmp-").is_some_and(|(head, pid)| head.len() > 1 && !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

/// Replaces `path` atomically: temp file in the same directory, fsync, rename, fsync directory.
/// A failed write (a full disk) removes its temporary file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    replace_atomic_with(path, |tmp| write_synced(tmp, bytes))
}

/// As [`write_atomic`], with the content written by `write` into the temporary file (for
/// content streamed to disk rather than held in memory whole); this fsyncs it afterwards.
pub fn replace_atomic_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let dir = parent_dir(path);
    let tmp = atomic_temp_path(path);
    let placed = write(&tmp)
        .and_then(|()| sync_file(&tmp))
        .and_then(|()| fs::rename(&tmp, path).with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display())));
    if placed.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    placed?;
    sync_dir(dir)
}

/// CRC32C (Castagnoli, hardware-accelerated) and length of a file's bytes.
pub fn crc32c_file(path: &Path) -> Result<(u32, u64)> {
    let mut f = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut buf = vec![0u8; 1 << 20];
    let (mut crc, mut len) = (0u32, 0u64);
    loop {
        let n = f.read(&mut buf).with_context(|| format!("cannot read {}", path.display()))?;
        if n == 0 {
            return Ok((crc, len));
        }
        crc = crc32c::crc32c_append(crc, &buf[..n]);
        len += n as u64;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_checksums_change() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"one").unwrap();
        let (c1, l1) = crc32c_file(&p).unwrap();
        write_atomic(&p, b"two!").unwrap();
        let (c2, l2) = crc32c_file(&p).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two!");
        assert_eq!((l1, l2), (3, 4));
        assert_ne!(c1, c2);
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1, "no temp file left behind");
    }

    #[test]
    fn temp_names_are_recognised() {
        let name = atomic_temp_path(Path::new("/x/config.toml")).file_name().unwrap().to_string_lossy().to_string();
        assert!(is_atomic_temp_name(&name), "{name}");
        for other in ["config.toml", ".tmp-step-00000001", ".hidden", "a.tmp-12", ".x.tmp-", ".x.tmp-12a"] {
            assert!(!is_atomic_temp_name(other), "{other}");
        }
    }
}
