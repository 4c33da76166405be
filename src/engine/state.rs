//! What the engine itself puts into a checkpoint and takes back out: model weights, optimizer
//! state (sharded by flat-buffer range), counters, scaler, and the task's own state.

use crate::checkpoint::{load_tensor, FilePayload, Manifest};
use crate::file_names::{optimizer_shard, EXTRA_FILE, MODEL_FILE};
use crate::optim::{AdamW, FlatParams, LossScaler};
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::Path;
use tch::{Kind, Tensor};

const MOMENTS: [&str; 3] = ["master", "exp_avg", "exp_avg_sq"];

/// Counters and scaler shared by all ranks.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct TrainerState {
    /// Optimizer steps completed.
    pub step: u64,
    pub samples_seen: u64,
    pub tokens_seen: u64,
    pub skipped_steps: u64,
    /// AdamW's own step counter (differs from `step` when steps were skipped).
    pub adam_step: u64,
    pub scaler: Option<LossScaler>,
    /// Digest of the flat-buffer layout (names, offsets, sizes): optimizer shards only make
    /// sense for the same layout.
    pub layout_digest: String,
    pub param_dtype: String,
}

/// Digest of the parameter layout of the flat buffer.
pub fn layout_digest(flat: &FlatParams) -> String {
    let mut h = Sha256::new();
    for s in &flat.slots {
        h.update(format!("{}:{}:{}:{:?};", s.name, s.offset, s.numel, s.shape));
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The files this rank writes: the model and the task's extra tensors (rank 0), and the
/// optimizer state: its own shard under ZeRO-1, else (replicated state) rank 0 alone.
pub fn payload(rank: usize, flat: &FlatParams, opt: &AdamW, extra: Vec<(String, Tensor)>, zero1: bool) -> Vec<FilePayload> {
    let mut files = Vec::new();
    if rank == 0 {
        let tensors = flat.named().map(|(n, t)| (n.to_string(), t.detach())).collect();
        files.push(FilePayload { name: MODEL_FILE.into(), tensors, flat_ranges: BTreeMap::new() });
        if !extra.is_empty() {
            files.push(FilePayload { name: EXTRA_FILE.into(), tensors: extra, flat_ranges: BTreeMap::new() });
        }
    }
    if !zero1 && rank != 0 {
        return files;
    }
    let range = [opt.shard.start, opt.shard.end];
    let mut tensors = Vec::new();
    let mut flat_ranges = BTreeMap::new();
    let mut add = |what: &str, t: &Tensor| {
        let name = format!("optim.{what}.rank{rank:05}");
        flat_ranges.insert(name.clone(), range);
        tensors.push((name, t.detach()));
    };
    if let Some(m) = &opt.master {
        add("master", m);
    }
    add("exp_avg", &opt.exp_avg);
    add("exp_avg_sq", &opt.exp_avg_sq);
    files.push(FilePayload { name: optimizer_shard(rank), tensors, flat_ranges });
    files
}

/// Copies the checkpoint's model weights into the flat buffer (by parameter name).
pub fn load_model(dir: &Path, m: &Manifest, flat: &FlatParams) -> Result<()> {
    let file = crate::io::safetensors::SafetensorsFile::open(&dir.join(MODEL_FILE))?;
    tch::no_grad(|| -> Result<()> {
        for s in &flat.slots {
            let t = file.tensor(&s.name).with_context(|| format!("{}: model weights", dir.display()))?;
            if t.size() != s.shape {
                bail!("{}: `{}` has shape {:?}, the model expects {:?} (wrong config for this checkpoint?)", dir.display(), s.name, t.size(), s.shape);
            }
            s.var.shallow_clone().copy_(&t);
        }
        Ok(())
    })?;
    let _ = m;
    Ok(())
}

/// Reassembles one optimizer buffer (`master`, `exp_avg`, `exp_avg_sq`) over the whole flat
/// range from every rank's shard, whatever the world size that saved it.
fn assemble(dir: &Path, m: &Manifest, what: &str, numel: i64) -> Result<Option<Tensor>> {
    let prefix = format!("optim.{what}.");
    let mut parts: Vec<([i64; 2], String)> = m
        .tensors
        .iter()
        .filter(|(k, _)| k.starts_with(&prefix))
        .map(|(k, e)| e.flat_range.map(|r| (r, k.clone())).ok_or_else(|| anyhow!("{}: `{k}` has no flat range", dir.display())))
        .collect::<Result<_>>()?;
    if parts.is_empty() {
        return Ok(None);
    }
    parts.sort();
    let mut expect = 0;
    let mut pieces = Vec::new();
    for (r, name) in &parts {
        if r[0] != expect {
            bail!("{}: optimizer `{what}` shards do not tile the buffer (gap at {expect})", dir.display());
        }
        pieces.push(load_tensor(dir, m, name)?.to_kind(Kind::Float));
        expect = r[1];
    }
    // Shards of a ZeRO-1 run cover the padded buffer, so they may end past the last parameter.
    if expect < numel {
        bail!("{}: optimizer `{what}` covers {expect} elements, the model has {numel}", dir.display());
    }
    Ok(Some(Tensor::cat(&pieces, 0).narrow(0, 0, numel)))
}

/// Restores the optimizer's shard from a checkpoint saved with any world size.
pub fn load_optimizer(dir: &Path, m: &Manifest, flat: &FlatParams, opt: &mut AdamW, adam_step: u64) -> Result<()> {
    let n = flat.numel();
    let len = opt.shard.end - opt.shard.start;
    let device = flat.device();
    for what in MOMENTS {
        let full = assemble(dir, m, what, n)?;
        let target = match what {
            "master" => match &opt.master {
                Some(t) => t.shallow_clone(),
                None => continue,
            },
            "exp_avg" => opt.exp_avg.shallow_clone(),
            _ => opt.exp_avg_sq.shallow_clone(),
        };
        let src = match full {
            // Re-pad to this run's buffer so any shard of any world size can be cut from it.
            Some(t) => t.constant_pad_nd([0, flat.padded_len() - n]).narrow(0, opt.shard.start, len).to_device(device),
            // No separate master saved (fp32 run): the parameters are the master.
            None if what == "master" => flat.data.narrow(0, opt.shard.start, len).to_kind(Kind::Float),
            None => bail!("{}: checkpoint has no optimizer `{what}`", dir.display()),
        };
        tch::no_grad(|| target.shallow_clone().copy_(&src));
    }
    opt.step = adam_step;
    Ok(())
}
