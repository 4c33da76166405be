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
    digest_of(flat, flat.slots.iter().map(|s| s.offset))
}

/// How a checkpoint's optimizer buffers are laid out relative to this run's flat buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SavedLayout {
    /// The same slots at the same offsets.
    Same,
    /// The same slots packed end to end: a checkpoint written before the slots were aligned
    /// (`optim::flat::SLOT_ALIGN`); its buffers are moved into the aligned layout on load.
    Packed,
}

/// Which layout a checkpoint whose trainer state records `saved_digest` has, or None when its
/// parameters are not this model's.
pub fn saved_layout(flat: &FlatParams, saved_digest: &str) -> Option<SavedLayout> {
    if saved_digest == layout_digest(flat) {
        Some(SavedLayout::Same)
    } else if saved_digest == digest_of(flat, flat.packed_offsets().into_iter()) {
        Some(SavedLayout::Packed)
    } else {
        None
    }
}

fn digest_of(flat: &FlatParams, offsets: impl Iterator<Item = i64>) -> String {
    let mut h = Sha256::new();
    for (s, offset) in flat.slots.iter().zip(offsets) {
        h.update(format!("{}:{}:{}:{:?};", s.name, offset, s.numel, s.shape));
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

/// Restores the optimizer's shard from a checkpoint saved with any world size, in `layout`.
pub fn load_optimizer(dir: &Path, m: &Manifest, flat: &FlatParams, opt: &mut AdamW, adam_step: u64, layout: SavedLayout) -> Result<()> {
    let n = flat.used_len();
    let len = opt.shard.end - opt.shard.start;
    let device = flat.device();
    for what in MOMENTS {
        let full = match layout {
            SavedLayout::Same => assemble(dir, m, what, n)?,
            SavedLayout::Packed => assemble(dir, m, what, flat.param_count())?.map(|t| flat.from_packed(&t)).transpose()?,
        };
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::{verify, CheckpointStore, SaveRequest};
    use crate::dist::SingleProcess;
    use crate::optim::{default_decay_rule, AdamWParams};
    use tch::{nn, Device};

    /// Three parameters of 15, 3 and 7 elements: packed at 0 / 15 / 18, aligned to 8 at 0 / 16 / 24.
    fn model() -> Vec<(String, Tensor)> {
        let vs = nn::VarStore::new(Device::Cpu);
        let root = vs.root();
        let _ = (&root / "a").var("weight", &[3, 5], nn::Init::Const(1.0));
        let _ = (&root / "a").var("bias", &[3], nn::Init::Const(2.0));
        let _ = (&root / "b").var("bias", &[7], nn::Init::Const(3.0));
        vs.variables().into_iter().collect()
    }

    fn adamw(flat: &FlatParams) -> AdamW {
        let hp = AdamWParams { beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 };
        AdamW::new(hp, &flat.data, flat.decay_len, 0..flat.used_len(), false)
    }

    #[test]
    fn a_checkpoint_of_the_packed_layout_resumes_into_the_aligned_one() {
        // Written before the slots were aligned: every buffer packed end to end.
        let old = FlatParams::adopt(model(), default_decay_rule).unwrap();
        let old_opt = adamw(&old);
        tch::no_grad(|| {
            old_opt.exp_avg.shallow_clone().copy_(&Tensor::arange(25, (Kind::Float, Device::Cpu)));
            old_opt.exp_avg_sq.shallow_clone().copy_(&(Tensor::arange(25, (Kind::Float, Device::Cpu)) * 2.0));
        });
        let run = tempfile::tempdir().unwrap();
        let store = CheckpointStore::new(run.path(), 2);
        let request = SaveRequest { step: 1, trainer: serde_json::json!({}), config_toml: "", files: payload(0, &old, &old_opt, Vec::new(), false), rank_state: serde_json::json!({}) };
        let dir = store.save(&SingleProcess, request).unwrap();
        let manifest = verify(&dir).unwrap();

        let new = FlatParams::adopt_padded(model(), default_decay_rule, 1, 8).unwrap();
        assert_eq!(saved_layout(&new, &layout_digest(&new)), Some(SavedLayout::Same));
        assert_eq!(saved_layout(&new, &layout_digest(&old)), Some(SavedLayout::Packed));
        assert_eq!(saved_layout(&new, "not this model"), None);
        let mut opt = adamw(&new);
        load_optimizer(&dir, &manifest, &new, &mut opt, 7, SavedLayout::Packed).unwrap();
        assert_eq!(opt.step, 7);
        let m: Vec<f32> = Vec::try_from(&opt.exp_avg).unwrap();
        let v: Vec<f32> = Vec::try_from(&opt.exp_avg_sq).unwrap();
        // Each parameter's moments moved from its packed offset to its aligned one.
        for (slot, from) in new.slots.iter().zip([0, 15, 18]) {
            for i in 0..slot.numel {
                let (to, want) = ((slot.offset + i) as usize, (from + i) as f32);
                assert_eq!((m[to], v[to]), (want, 2.0 * want), "{} element {i}", slot.name);
            }
        }
        assert_eq!(m[15] + m[19] + m[23] + v[15] + v[23], 0.0, "the holes stay zero");
        // Read as the same layout, the packed buffers are too short for the aligned one.
        let err = load_optimizer(&dir, &manifest, &new, &mut adamw(&new), 7, SavedLayout::Same).unwrap_err();
        assert!(format!("{err:#}").contains("covers 25 elements, the model has 31"), "{err:#}");
    }
}
