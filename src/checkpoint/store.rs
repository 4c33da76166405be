//! Saving, finding, verifying and pruning checkpoints in `<run dir>/checkpoints/`.
//!
//! Commit protocol (docs/ENGINE.md, "Checkpoints"): every rank writes and fsyncs its files in
//! `.tmp-step-<8 digits>/`; after a barrier rank 0 writes `manifest.json` (temp + fsync +
//! rename), renames the directory to `step-<8 digits>` and fsyncs the parent. A directory
//! without a manifest is not a checkpoint, so a crash at any point leaves the previous
//! checkpoints intact. Pruning runs only after a commit. The writing (phase 2 of [`CheckpointStore::save`])
//! may run on a writer thread (see `background.rs`): the protocol is the same.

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

/// What the commit of a save records besides the ranks' files: shared by all ranks.
#[derive(Debug, Clone)]
pub struct Commit {
    pub step: u64,
    pub trainer: serde_json::Value,
    pub config_toml: String,
}

/// Phase 2 of a save (local to a rank, any thread): writes and fsyncs this rank's files in the
/// temporary directory and describes them (size, CRC32C, every tensor's dtype and shape).
pub fn write_rank_files(tmp: &Path, rank: usize, files: &[FilePayload], rank_state: serde_json::Value) -> Result<RankRecord> {
    let mut record = RankRecord { rank, files: BTreeMap::new(), tensors: BTreeMap::new(), state: rank_state };
    for file in files {
        let path = tmp.join(&file.name);
        st::save(&path, &file.tensors, None)?;
        let (crc32c, bytes) = durable::crc32c_file(&path)?;
        record.files.insert(file.name.clone(), FileEntry { bytes, crc32c, rank });
        for (tname, t) in &file.tensors {
            record.tensors.insert(
                tname.clone(),
                TensorEntry { file: file.name.clone(), dtype: format!("{:?}", t.kind()), shape: t.size(), flat_range: file.flat_ranges.get(tname).copied() },
            );
        }
    }
    failpoint("checkpoint.after_shards");
    Ok(record)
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

    /// Writes and commits a checkpoint collectively; returns its directory. A save that fails
    /// on this rank (a full disk) removes what it wrote before the error is returned.
    ///
    /// The three phases are public so that the middle one, the writing, can run on a writer
    /// thread while training goes on ([`super::AsyncSaver`]).
    pub fn save(&self, comm: &dyn Communicator, req: SaveRequest) -> Result<PathBuf> {
        let tmp = self.begin(comm, req.step)?;
        let record = write_rank_files(&tmp, comm.rank(), &req.files, req.rank_state).map_err(|e| format!("{e:#}"));
        let saved = self.commit(comm, &Commit { step: req.step, trainer: req.trainer, config_toml: req.config_toml.to_string() }, record);
        if saved.is_err() {
            let _ = fs::remove_dir_all(&tmp);
        }
        saved
    }

    /// The temporary directory a save of `step` writes into.
    pub fn temp_dir(&self, step: u64) -> PathBuf {
        self.root.join(format!(".tmp-{}", step_dir_name(step)))
    }

    /// Phase 1 (collective): rank 0 makes a fresh, empty temporary directory for `step`.
    pub fn begin(&self, comm: &dyn Communicator, step: u64) -> Result<PathBuf> {
        let tmp = self.temp_dir(step);
        if comm.rank() == 0 {
            fs::create_dir_all(&self.root).with_context(|| format!("cannot create {}", self.root.display()))?;
            if tmp.exists() {
                fs::remove_dir_all(&tmp).with_context(|| format!("cannot clear stale {}", tmp.display()))?;
            }
            fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        }
        comm.barrier()?;
        Ok(tmp)
    }

    /// Phase 3 (collective): gathers every rank's record of phase 2 (or its error, so that all
    /// ranks fail alike rather than some waiting for a rank that gave up), then rank 0 writes the
    /// sealed manifest, renames the directory into place and prunes.
    pub fn commit(&self, comm: &dyn Communicator, c: &Commit, record: std::result::Result<RankRecord, String>) -> Result<PathBuf> {
        let tmp = self.temp_dir(c.step);
        let final_dir = self.root.join(step_dir_name(c.step));
        let gathered = comm.all_gather_bytes(&serde_json::to_vec(&record)?)?;
        let mut records = Vec::with_capacity(gathered.len());
        for (rank, bytes) in gathered.iter().enumerate() {
            let r: std::result::Result<RankRecord, String> =
                serde_json::from_slice(bytes).with_context(|| format!("decoding rank {rank}'s checkpoint record"))?;
            records.push(r.map_err(|e| anyhow!("checkpoint of step {}: rank {rank} could not write its files: {e}", c.step))?);
        }

        if comm.rank() == 0 {
            let mut manifest = Manifest {
                format: FORMAT.into(),
                version: VERSION,
                step: c.step,
                world_size: comm.world_size(),
                code_version: crate::code_version().into(),
                created_unix: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0),
                trainer: c.trainer.clone(),
                config: c.config_toml.clone(),
                files: BTreeMap::new(),
                tensors: BTreeMap::new(),
                ranks: Vec::new(),
                manifest_crc32c: None,
            };
            for r in records {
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
            manifest.seal();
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

    /// Committed checkpoints (directories with a manifest), newest first by the step their
    /// manifest records.
    pub fn list(&self) -> Result<Vec<(u64, PathBuf)>> {
        Ok(self.candidates()?.into_iter().filter(|(_, d)| d.join(MANIFEST).exists()).collect())
    }

    /// Every `step-*` directory, a committed one or one whose manifest is missing or unreadable
    /// (which verification then reports), newest first. The step is the manifest's; the
    /// directory name only stands in when the manifest cannot be read.
    pub fn candidates(&self) -> Result<Vec<(u64, PathBuf)>> {
        let mut out = Vec::new();
        let Ok(entries) = fs::read_dir(&self.root) else { return Ok(out) };
        for e in entries {
            let e = e.with_context(|| format!("cannot list {}", self.root.display()))?;
            let name = e.file_name().to_string_lossy().to_string();
            let Some(named) = name.strip_prefix("step-").and_then(|s| s.parse::<u64>().ok()) else { continue };
            if !e.path().is_dir() {
                continue;
            }
            out.push((recorded_step(&e.path()).unwrap_or(named), e.path()));
        }
        out.sort_by(|a, b| b.cmp(a));
        Ok(out)
    }

    /// Removes all but the newest `keep` committed checkpoints. Each is first renamed to
    /// `.prune-<name>`, so a kill in the middle of the removal never leaves a `step-*` directory
    /// without its manifest (the next start removes the rest).
    pub fn prune(&self) -> Result<()> {
        for (_, dir) in self.list()?.into_iter().skip(self.keep) {
            let name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
            let doomed = self.root.join(format!(".prune-{name}"));
            fs::rename(&dir, &doomed).with_context(|| format!("cannot prune {}", dir.display()))?;
            fs::remove_dir_all(&doomed).with_context(|| format!("cannot prune {}", dir.display()))?;
        }
        Ok(())
    }
}

impl CheckpointStore {
    /// Moves every `step-*` directory newer than `step` into `checkpoints/set-aside-<unix time>/`:
    /// after a rewind (`checkpoint.resume_step`) or a fallback past damaged checkpoints, the
    /// branch being trained is then the newest, the one the next plain start resumes, and pruning
    /// never removes the checkpoint it started from. Returns the folder and the steps moved.
    pub fn set_aside_newer_than(&self, step: u64) -> Result<Option<(PathBuf, Vec<u64>)>> {
        let newer: Vec<(u64, PathBuf)> = self.candidates()?.into_iter().filter(|(s, _)| *s > step).collect();
        if newer.is_empty() {
            return Ok(None);
        }
        let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        let aside = self.root.join(format!("set-aside-{stamp}"));
        fs::create_dir_all(&aside).with_context(|| format!("cannot create {}", aside.display()))?;
        for (_, dir) in &newer {
            let to = aside.join(dir.file_name().expect("a step directory has a name"));
            fs::rename(dir, &to).with_context(|| format!("cannot move {} to {}", dir.display(), to.display()))?;
        }
        durable::sync_dir(&self.root)?;
        Ok(Some((aside, newer.into_iter().map(|(s, _)| s).collect())))
    }
}

/// The step a checkpoint's manifest records, without verifying anything else.
fn recorded_step(dir: &Path) -> Option<u64> {
    #[derive(serde::Deserialize)]
    struct StepOnly {
        step: u64,
    }
    let text = fs::read(dir.join(MANIFEST)).ok()?;
    serde_json::from_slice::<StepOnly>(&text).ok().map(|m| m.step)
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
    if !m.check_seal().map_err(|e| anyhow!("{}: corrupt manifest: {e}", mpath.display()))? {
        tracing::warn!("{} has no checksum of its own (written by an older pwm); its files are verified, the manifest itself cannot be", mpath.display());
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
