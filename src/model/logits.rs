//! `pwm logits --model DIR --ids FILE.safetensors --out FILE.safetensors [--mask FILE.safetensors]`:
//! runs the transformer on given token ids and writes the logits, so that any checkpoint can be
//! compared with another implementation (transformers, the public PWM code) tensor for tensor.
//!
//! Input: int64 (or int32) tensor `ids` `[B, L]`; optional `mask` `[B|1, 1, L, L]`, bool
//! (true = attend) or additive float (0 / large negative). Without a mask the model is causal.
//! Output: float32 tensor `logits` `[B, L, V]`. `--model` is any directory [`ModelDir`] accepts:
//! Hugging Face, Show-o or a pwm checkpoint. Runs in fp32 (on the CPU by default) for a faithful
//! reference.
//!
//! [`ModelDir`]: crate::model::model_dir::ModelDir

use crate::model::checkpoint::{load_phi, LoadOptions};
use crate::io::safetensors as st;
use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{Kind, Tensor};

/// Runs `pwm logits` with the default options (fp32, CPU).
pub fn logits_tool(model_dir: &Path, ids_file: &Path, out: &Path, mask: Option<&Path>) -> Result<()> {
    logits_tool_with(model_dir, ids_file, out, mask, &LoadOptions::default())
}

/// Runs `pwm logits` with explicit load options (device, dtype).
pub fn logits_tool_with(model_dir: &Path, ids_file: &Path, out: &Path, mask: Option<&Path>, opts: &LoadOptions) -> Result<()> {
    let ids = read_one(ids_file, "ids")?;
    if ids.dim() != 2 || !matches!(ids.kind(), Kind::Int64 | Kind::Int) {
        bail!("{}: \"ids\" must be an int64 [B, L] tensor, got {:?} {:?}", ids_file.display(), ids.kind(), ids.size());
    }
    let ids = ids.f_to_kind(Kind::Int64)?;
    let mask = match mask {
        Some(p) => Some(read_one(p, "mask")?),
        None => None,
    };
    let loaded = load_phi(model_dir, opts).with_context(|| format!("loading model from {}", model_dir.display()))?;
    let vocab = loaded.config.vocab_size;
    let (lo, hi) = (ids.f_min()?.int64_value(&[]), ids.f_max()?.int64_value(&[]));
    if lo < 0 || hi >= vocab {
        bail!("{}: ids range {lo}..={hi} is outside the model's vocabulary 0..{vocab}", ids_file.display());
    }
    let logits = tch::no_grad(|| -> Result<Tensor> {
        let ids = ids.f_to_device(opts.device)?;
        let logits = loaded.model.forward(&ids, mask.as_ref())?;
        Ok(logits.f_to_kind(Kind::Float)?)
    })
    .with_context(|| format!("running the model of {} on {}", model_dir.display(), ids_file.display()))?;
    st::save(out, &[("logits".to_string(), logits)], None)
}

/// Reads tensor `key` from a safetensors file, with an error naming both when absent.
fn read_one(path: &Path, key: &str) -> Result<Tensor> {
    let all = st::load_all(path)?;
    let found: Vec<String> = all.iter().map(|(k, _)| k.clone()).collect();
    all.into_iter()
        .find(|(k, _)| k == key)
        .map(|(_, t)| t)
        .with_context(|| format!("{}: no tensor named {key:?} (found {found:?})", path.display()))
}
