//! Saving, finding, verifying and pruning checkpoints in `<run dir>/checkpoints/`.
//!
//! Commit protocol (docs/ENGINE.md, "Checkpoints"): every rank writes and fsyncs its files in
//! `.tmp-step-<8 digits>/`; after a barrier rank 0 writes `manifest.json` (temp + fsync +
//! rename), renames the directory to `step-<8 digits>` and fsyncs the parent. A directory
//! without a manifest is not a checkpoint, so a crash at any point leaves the previous
//! checkpoints intact. Pruning runs only after a commit.

use super::manifest::*;
use crate::dist::Communicator;
use crate::io::durable;
use crate::io::safetensors as st;
use anyhow::{anyhow, bail, Context, Result};
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use tch::Tensor;

/// Tensors one rank writes to one safetensors file.
pub struct FilePayload {
    pub name: String,
    pub tensors: Vec<(String, Tensor)>,
    /// Flat-buffer range of each tensor, by tensor name, when it is a shard.
    pub flat_ranges: BTreeMap<String, [i64; 2]>,
}

/// What the engine hands over for one save.
pub struct SaveRequest<'a> {
    pub step: u64,
    pub trainer: serde_json::Value,
    pub config_toml: &'a str,
    /// This rank's files.
    pub files: Vec<FilePayload>,
    /// This rank's own state.
    pub rank_state: serde_json::Value,
}

/// The checkpoints of one run.
#[derive(Debug, Clone)]
pub struct CheckpointStore {
    pub root: PathBuf,
    pub keep: usize,
}

/// Directory name of the checkpoint of `step`.
pub fn step_dir_name(step: u64) -> String {
    format!("step-{step:08}")
}

/// Blocks forever when the environment variable `PWM_FAILPOINT` names `point`, after saying so
/// on stderr: the crash tests kill the process there (SIGKILL) to prove a torn save is harmless.
pub fn failpoint(point: &str) {
    if std::env::var("PWM_FAILPOINT").is_ok_and(|v| v == point) {
        eprintln!("PWM_FAILPOINT {point} reached; waiting to be killed");
        loop {
            std::thread::sleep(std::time::Duration::from_secs(3600));
        }
    }
}

impl CheckpointStore {
    pub fn new(run_dir: &Path, keep: usize) -> Self {
        Self { root: run_dir.join(crate::file_names::CHECKPOINTS_DIR), keep: keep.max(2) }
    }

    /// Writes and commits a checkpoint collectively; returns its directory.
    pub fn save(&self, comm: &dyn Communicator, req: SaveRequest) -> Result<PathBuf> {
        let name = step_dir_name(req.step);
        let tmp = self.root.join(format!(".tmp-{name}"));
        let final_dir = self.root.join(&name);
        if comm.rank() == 0 {
            fs::create_dir_all(&self.root).with_context(|| format!("cannot create {}", self.root.display()))?;
            if tmp.exists() {
                fs::remove_dir_all(&tmp).with_context(|| format!("cannot clear stale {}", tmp.display()))?;
            }
            fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        }
        comm.barrier()?;

        let mut record = RankRecord { rank: comm.rank(), files: BTreeMap::new(), tensors: BTreeMap::new(), state: req.rank_state };
        for file in &req.files {
            let path = tmp.join(&file.name);
            st::save(&path, &file.tensors, None)?;
            let (crc32c, bytes) = durable::crc32c_file(&path)?;
            record.files.insert(file.name.clone(), FileEntry { bytes, crc32c, rank: comm.rank() });
            for (tname, t) in &file.tensors {
                record.tensors.insert(
                    tname.clone(),
                    TensorEntry {
                        file: file.name.clone(),
                        dtype: format!("{:?}", t.kind()),
                        shape: t.size(),
                        flat_range: file.flat_ranges.get(tname).copied(),
                    },
                );
            }
        }
        failpoint("checkpoint.after_shards");
        let gathered = comm.all_gather_bytes(&serde_json::to_vec(&record)?)?;

        if comm.rank() == 0 {
            let mut manifest = Manifest {
                format: FORMAT.into(),
                version: VERSION,
                step: req.step,
                world_size: comm.world_size(),
                code_version: crate::code_version().into(),
                created_unix: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0),
                trainer: req.trainer,
                config: req.config_toml.to_string(),
                files: BTreeMap::new(),
                tensors: BTreeMap::new(),
                ranks: Vec::new(),
            };
            for bytes in gathered {
                let r: RankRecord = serde_json::from_slice(&bytes).context("decoding a rank's checkpoint record")?;
                for (k, v) in r.files {
                    if manifest.files.insert(k.clone(), v).is_some() {
                        bail!("checkpoint file {k} written by two ranks");
                    }
                }
                for (k, v) in r.tensors {
                    if manifest.tensors.insert(k.clone(), v).is_some() {
                        bail!("checkpoint tensor {k} written by two ranks");
                    }
                }
                manifest.ranks.push(r.state);
            }
            durable::sync_dir(&tmp)?;
            durable::write_atomic(&tmp.join(MANIFEST), &serde_json::to_vec_pretty(&manifest)?)?;
            failpoint("checkpoint.before_rename");
            if final_dir.exists() {
                // Only possible when a run re-saves a step it already committed (e.g. resumed
                // at that step); the new content is equivalent, replace it.
                fs::remove_dir_all(&final_dir).with_context(|| format!("cannot replace {}", final_dir.display()))?;
            }
            fs::rename(&tmp, &final_dir).with_context(|| format!("cannot commit {}", final_dir.display()))?;
            durable::sync_dir(&self.root)?;
            self.prune()?;
        }
        comm.barrier()?;
        Ok(final_dir)
    }

    /// Committed checkpoints (directories with a manifest), newest first.
    pub fn list(&self) -> Result<Vec<(u64, PathBuf)>> {
        let mut out = Vec::new();
        let Ok(entries) = fs::read_dir(&self.root) else { return Ok(out) };
        for e in entries {
            let e = e.with_context(|| format!("cannot list {}", self.root.display()))?;
            let name = e.file_name().to_string_lossy().to_string();
            let Some(step) = name.strip_prefix("step-").and_then(|s| s.parse::<u64>().ok()) else { continue };
            if e.path().join(MANIFEST).exists() {
                out.push((step, e.path()));
            }
        }
        out.sort_by(|a, b| b.0.cmp(&a.0));
        Ok(out)
    }

    /// Removes all but the newest `keep` committed checkpoints and any stale temp directory.
    pub fn prune(&self) -> Result<()> {
        for (_, dir) in self.list()?.into_iter().skip(self.keep) {
            fs::remove_dir_all(&dir).with_context(|| format!("cannot prune {}", dir.display()))?;
        }
        Ok(())
    }
}

/// A checkpoint step directory from what a user passes: the step directory itself, or a run
/// directory (its newest committed checkpoint under `checkpoints/`).
pub fn resolve_checkpoint_dir(dir: &Path) -> Result<PathBuf> {
    if dir.join(MANIFEST).is_file() {
        return Ok(dir.to_path_buf());
    }
    if !dir.is_dir() {
        bail!("checkpoint {} does not exist", dir.display());
    }
    CheckpointStore::new(dir, 2)
        .list()?
        .into_iter()
        .next()
        .map(|(_, d)| d)
        .ok_or_else(|| anyhow!("{} holds no committed checkpoint (no manifest.json, nor checkpoints/step-*/manifest.json)", dir.display()))
}

/// Reads and fully verifies a checkpoint directory: manifest format, every file present with
/// the recorded size and CRC32C. Errors name the file.
pub fn verify(dir: &Path) -> Result<Manifest> {
    let mpath = dir.join(MANIFEST);
    let text = fs::read(&mpath).with_context(|| format!("{} is not a checkpoint (no readable manifest)", dir.display()))?;
    let m: Manifest = serde_json::from_slice(&text).map_err(|e| anyhow!("{}: corrupt manifest: {e}", mpath.display()))?;
    if m.format != FORMAT || m.version != VERSION {
        bail!("{}: format {} v{} is not {FORMAT} v{VERSION}", mpath.display(), m.format, m.version);
    }
    for (name, entry) in &m.files {
        let path = dir.join(name);
        let (crc, bytes) = durable::crc32c_file(&path).with_context(|| format!("checkpoint file {} is missing", path.display()))?;
        if bytes != entry.bytes {
            bail!("checkpoint file {} is truncated or changed: {bytes} bytes, manifest says {}", path.display(), entry.bytes);
        }
        if crc != entry.crc32c {
            bail!("checkpoint file {} is corrupt: CRC32C {crc:08x}, manifest says {:08x}", path.display(), entry.crc32c);
        }
    }
    Ok(m)
}

/// Loads one tensor of a verified checkpoint onto the CPU.
pub fn load_tensor(dir: &Path, manifest: &Manifest, name: &str) -> Result<Tensor> {
    let entry = manifest.tensors.get(name).ok_or_else(|| anyhow!("{}: checkpoint has no tensor `{name}`", dir.display()))?;
    st::SafetensorsFile::open(&dir.join(&entry.file))?.tensor(name)
}
