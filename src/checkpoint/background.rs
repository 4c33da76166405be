//! Checkpoint saves that don't stall training.
//!
//! A synchronous save holds the step loop while every file is serialised, written, fsynced and
//! checksummed: at the paper's size (about 21 GB of bf16 weights, fp32 master weights and two
//! fp32 moments) that is tens of seconds per save. Here the training thread only copies its
//! state into host buffers — pinned when the state lives on a GPU, so the copy runs at full
//! bus bandwidth, and reused from save to save so they are pinned once — and a writer thread
//! does phase 2 of [`CheckpointStore::save`] (write, fsync, CRC32C) from those buffers. The
//! commit (phase 3: gathered records, sealed manifest, rename, prune) is collective, so it
//! runs on the training thread, at the first step boundary at which every rank's writer is
//! done, or when forced: the next save waits for the previous one, and the end of a run (or a
//! preemption) waits for the last. The commit protocol is unchanged, so a crash at any moment
//! still leaves the previous checkpoints intact; what a crash can lose is only the save whose
//! writer had not finished.
//!
//! Why a thread and not tokio: there is one blocking job at a time (safetensors writes and
//! fsync are blocking calls with no asynchronous form on Linux files), so an async runtime
//! would only wrap `spawn_blocking` around the same work and add a dependency and a runtime to
//! every process.

use super::store::{write_rank_files, CheckpointStore, Commit, FilePayload, SaveRequest};
use crate::checkpoint::RankRecord;
use crate::dist::Communicator;
use anyhow::{anyhow, Result};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::thread::JoinHandle;
use std::time::Instant;
use tch::{Device, Tensor};

/// What the writer thread hands back: its result, and the host buffers for the next save.
type WriterResult = (std::result::Result<RankRecord, String>, Vec<FilePayload>);

/// A save whose files are being written.
struct Pending {
    commit: Commit,
    writer: JoinHandle<WriterResult>,
    started: Instant,
}

/// How long one save held the training thread, and how long the whole save took.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SaveTiming {
    /// Seconds the step loop was held: waiting for the previous save, the temporary
    /// directory, and the copy into host memory.
    pub stall_s: f64,
}

/// Host buffers by (file, tensor name).
type Buffers = BTreeMap<(String, String), Tensor>;

/// Saves whose writing runs on a background thread (one at a time).
pub struct AsyncSaver {
    /// The CUDA device whose state is copied into pinned host buffers; `None` on the CPU.
    pin_for: Option<Device>,
    /// Host buffers of the last save by file and tensor name, reused when the shape matches.
    buffers: Buffers,
    /// Buffers being allocated ahead of the first save ([`Self::prepare`]).
    preparing: Option<JoinHandle<Result<Buffers>>>,
    pending: Option<Pending>,
}

impl AsyncSaver {
    /// A saver for state that lives on `device`.
    pub fn new(device: Device) -> Self {
        Self { pin_for: matches!(device, Device::Cuda(_)).then_some(device), buffers: BTreeMap::new(), preparing: None, pending: None }
    }

    /// Allocates (and on a GPU pins) the host buffers for saves of `files`' tensors on a
    /// background thread, while training runs, so the first save's stall is only the copy. At
    /// the paper's size allocating and pinning 20.7 GB made the first save stall 11.9 s against
    /// 0.39 s for every later one (one H100 host, benches/RESULTS.md round 5). Only shapes and
    /// dtypes are read; the first save waits for the thread if it is still running.
    pub fn prepare(&mut self, files: &[FilePayload]) -> Result<()> {
        let wanted: Vec<((String, String), Vec<i64>, tch::Kind)> =
            files.iter().flat_map(|f| f.tensors.iter().map(move |(name, t)| ((f.name.clone(), name.clone()), t.size(), t.kind()))).collect();
        let pin_for = self.pin_for;
        let thread = std::thread::Builder::new()
            .name("pwm-ckpt-prepare".into())
            .spawn(move || wanted.into_iter().map(|(key, size, kind)| Ok((key, host_buffer(pin_for, &size, kind)?))).collect())
            .map_err(|e| anyhow!("cannot start the checkpoint buffer thread: {e}"))?;
        self.preparing = Some(thread);
        Ok(())
    }

    /// Takes over the buffers [`Self::prepare`] made, waiting for them if needed (the first
    /// save does this itself).
    pub fn adopt_prepared(&mut self) -> Result<()> {
        if let Some(thread) = self.preparing.take() {
            let prepared = thread.join().map_err(|_| anyhow!("the checkpoint buffer thread panicked"))?.map_err(|e| e.context("preparing the checkpoint's host buffers"))?;
            for (key, buffer) in prepared {
                self.buffers.entry(key).or_insert(buffer);
            }
        }
        Ok(())
    }

    /// Whether a save is being written.
    pub fn is_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Starts a save (collective): commits the previous one first, then copies `req`'s
    /// tensors into host buffers and hands them to a writer thread. Returns the directory of
    /// the previous save if this call committed it, and this save's stall.
    pub fn start(&mut self, store: &CheckpointStore, comm: &dyn Communicator, req: SaveRequest) -> Result<(Option<PathBuf>, SaveTiming)> {
        let t0 = Instant::now();
        let previous = self.finish(store, comm)?;
        let tmp = store.begin(comm, req.step)?;
        let files = self.snapshot(req.files)?;
        let (rank, state) = (comm.rank(), req.rank_state);
        let writer = std::thread::Builder::new()
            .name(format!("pwm-ckpt-{}", req.step))
            .spawn(move || {
                let record = write_rank_files(&tmp, rank, &files, state).map_err(|e| format!("{e:#}"));
                (record, files)
            })
            .map_err(|e| anyhow!("cannot start the checkpoint writer thread: {e}"))?;
        let commit = Commit { step: req.step, trainer: req.trainer, config_toml: req.config_toml.to_string() };
        self.pending = Some(Pending { commit, writer, started: Instant::now() });
        Ok((previous, SaveTiming { stall_s: t0.elapsed().as_secs_f64() }))
    }

    /// Commits the pending save if every rank's writer has finished (collective while a save
    /// is pending, free otherwise). Returns the committed directory.
    pub fn poll(&mut self, store: &CheckpointStore, comm: &dyn Communicator) -> Result<Option<PathBuf>> {
        let Some(p) = &self.pending else { return Ok(None) };
        let done = if p.writer.is_finished() { 1.0 } else { 0.0 };
        let all_done = if comm.world_size() == 1 { done > 0.0 } else { comm.all_reduce_f64(&[done])?[0] >= comm.world_size() as f64 };
        if all_done {
            self.finish(store, comm)
        } else {
            Ok(None)
        }
    }

    /// Waits for the pending save's writer and commits it (collective). Returns its directory.
    pub fn finish(&mut self, store: &CheckpointStore, comm: &dyn Communicator) -> Result<Option<PathBuf>> {
        let Some(p) = self.pending.take() else { return Ok(None) };
        let step = p.commit.step;
        let (record, files) = p.writer.join().unwrap_or_else(|_| (Err("the checkpoint writer thread panicked".into()), Vec::new()));
        self.keep_buffers(files);
        let committed = store.commit(comm, &p.commit, record);
        if committed.is_err() {
            let _ = std::fs::remove_dir_all(store.temp_dir(step));
        }
        let dir = committed?;
        tracing::info!("checkpoint {} committed, {:.2}s after its snapshot", dir.display(), p.started.elapsed().as_secs_f64());
        Ok(Some(dir))
    }

    /// Host copies of every tensor of `files` (the training step changes the originals in
    /// place). One synchronous copy each: into pinned memory it runs at bus speed.
    fn snapshot(&mut self, files: Vec<FilePayload>) -> Result<Vec<FilePayload>> {
        self.adopt_prepared()?;
        tch::no_grad(|| {
            files
                .into_iter()
                .map(|f| {
                    let tensors = f
                        .tensors
                        .into_iter()
                        .map(|(name, t)| {
                            let key = (f.name.clone(), name.clone());
                            let mut host = match self.buffers.remove(&key) {
                                Some(b) if b.size() == t.size() && b.kind() == t.kind() => b,
                                _ => host_buffer(self.pin_for, &t.size(), t.kind())?,
                            };
                            host.f_copy_(&t).map_err(|e| anyhow!("checkpoint snapshot of {name}: {e}"))?;
                            Ok((name, host))
                        })
                        .collect::<Result<Vec<_>>>()?;
                    Ok(FilePayload { name: f.name, tensors, flat_ranges: f.flat_ranges })
                })
                .collect()
        })
    }

    fn keep_buffers(&mut self, files: Vec<FilePayload>) {
        for f in files {
            for (name, t) in f.tensors {
                self.buffers.insert((f.name.clone(), name), t);
            }
        }
    }
}

/// A host buffer of `size` and `kind`, pinned for `pin_for`'s transfers when it is a GPU.
fn host_buffer(pin_for: Option<Device>, size: &[i64], kind: tch::Kind) -> Result<Tensor> {
    let host = Tensor::f_empty(size, (kind, Device::Cpu))?;
    Ok(match pin_for {
        // `_pin_memory`, not `pin_memory`: tch always passes the device argument, which
        // libtorch 2.11's `pin_memory` / `is_pinned` warn about once per tensor (hundreds of
        // lines per save); the buffer is freshly allocated, so its is-pinned check is moot.
        Some(dev) => host.f_internal_pin_memory(dev)?,
        None => host,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::verify;
    use crate::dist::SingleProcess;
    use tch::Kind;

    fn request(step: u64, weights: &Tensor) -> SaveRequest<'static> {
        let files = vec![FilePayload { name: "model.safetensors".into(), tensors: vec![("w".into(), weights.shallow_clone())], flat_ranges: BTreeMap::new() }];
        SaveRequest { step, trainer: serde_json::json!({ "step": step }), config_toml: "", files, rank_state: serde_json::json!({}) }
    }

    /// The checkpoint holds the state at the moment of the save, although training changed the
    /// tensor while the writer ran; the next save reuses the host buffer.
    #[test]
    fn snapshot_is_taken_at_the_save_and_committed_later() {
        let dir = tempfile::tempdir().unwrap();
        let store = CheckpointStore::new(dir.path(), 3);
        let comm = SingleProcess;
        let mut w = Tensor::arange(1000, (Kind::Float, Device::Cpu));
        let mut saver = AsyncSaver::new(Device::Cpu);
        let (prev, timing) = saver.start(&store, &comm, request(1, &w)).unwrap();
        assert!(prev.is_none() && timing.stall_s >= 0.0);
        assert!(saver.is_pending());
        let _ = w.g_add_scalar_(1.0); // the next step changes the weights in place
        let first = saver.finish(&store, &comm).unwrap().expect("the pending save commits");
        assert!(!saver.is_pending());
        let m = verify(&first).unwrap();
        let saved = crate::checkpoint::load_tensor(&first, &m, "w").unwrap();
        assert!(saved.equal(&Tensor::arange(1000, (Kind::Float, Device::Cpu))), "the save holds the state at step 1");
        // A second save commits the first's successor and reuses its buffer.
        let _ = saver.start(&store, &comm, request(2, &w)).unwrap();
        let second = saver.finish(&store, &comm).unwrap().unwrap();
        let m2 = verify(&second).unwrap();
        assert!(crate::checkpoint::load_tensor(&second, &m2, "w").unwrap().equal(&w));
        assert_eq!(store.list().unwrap().len(), 2);
    }

    /// Buffers made ahead by `prepare` are the ones the first save copies into, and the save
    /// holds the state of its step.
    #[test]
    fn the_first_save_uses_the_prepared_buffers() {
        let dir = tempfile::tempdir().unwrap();
        let store = CheckpointStore::new(dir.path(), 3);
        let w = Tensor::arange(64, (Kind::Float, Device::Cpu));
        let mut saver = AsyncSaver::new(Device::Cpu);
        saver.prepare(&request(1, &w).files).unwrap();
        saver.adopt_prepared().unwrap();
        let key = ("model.safetensors".to_string(), "w".to_string());
        let prepared = saver.buffers[&key].data_ptr();
        saver.start(&store, &SingleProcess, request(1, &w)).unwrap();
        assert!(!saver.buffers.contains_key(&key), "the snapshot took the prepared buffer");
        let first = saver.finish(&store, &SingleProcess).unwrap().unwrap();
        assert_eq!(saver.buffers[&key].data_ptr(), prepared, "and hands it back for the next save");
        let m = verify(&first).unwrap();
        assert!(crate::checkpoint::load_tensor(&first, &m, "w").unwrap().equal(&w));
    }

    /// A writer that fails (its directory is gone) makes the commit fail with the writer's
    /// reason, and leaves no temporary directory behind; earlier checkpoints stay.
    #[test]
    fn a_failed_write_is_reported_at_the_commit() {
        let dir = tempfile::tempdir().unwrap();
        let store = CheckpointStore::new(dir.path(), 3);
        let comm = SingleProcess;
        let w = Tensor::ones([10], (Kind::Float, Device::Cpu));
        let mut saver = AsyncSaver::new(Device::Cpu);
        saver.start(&store, &comm, request(1, &w)).unwrap();
        saver.finish(&store, &comm).unwrap();
        // Starting removes nothing; then the temporary directory is replaced by a file, so the
        // writer cannot create its files there.
        let mut bad = request(2, &w);
        bad.files[0].name = "missing-dir/model.safetensors".into();
        saver.start(&store, &comm, bad).unwrap();
        let err = saver.finish(&store, &comm).unwrap_err().to_string();
        assert!(err.contains("rank 0 could not write its files"), "{err}");
        assert!(!store.temp_dir(2).exists());
        assert_eq!(store.list().unwrap().len(), 1, "the previous checkpoint stays");
    }
}
