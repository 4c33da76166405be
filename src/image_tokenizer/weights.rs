//! Loading tokenizer weights from PyTorch-layout safetensors files into a VarStore.
//!
//! Why not `VarStore::load`: it silently changes a variable's dtype to the file's (a bf16
//! checkpoint would turn fp32 training weights into bf16) and does not check shapes. Here every
//! variable must be present with exactly its shape; values are copied in place (so the variable
//! tensors, which the engine may have re-pointed into a flat buffer, keep their storage and
//! dtype), converting dtype as needed. Keys of the file under `prefix` that match no variable
//! (e.g. Show-o's `quantize.embedding` buffer) are reported, not an error.
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use tch::{nn, Tensor};

/// What a load did.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadReport {
    /// Variables filled from the file.
    pub loaded: usize,
    /// File keys under the prefix that match no variable (sorted).
    pub ignored: Vec<String>,
}

/// Fills every variable of `vs` from `path` (keys = `prefix` + variable name).
pub fn load_safetensors(vs: &nn::VarStore, path: &Path, prefix: &str) -> Result<LoadReport> {
    if !path.is_file() {
        bail!("tokenizer weights file {} does not exist", path.display());
    }
    let named: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .with_context(|| format!("reading safetensors {}", path.display()))?
        .into_iter()
        .collect();
    let vars = vs.variables();
    let mut missing: Vec<String> = vars.keys().filter(|n| !named.contains_key(&format!("{prefix}{n}"))).cloned().collect();
    if !missing.is_empty() {
        missing.sort();
        let shown = missing.iter().take(8).map(|m| format!("{prefix}{m}")).collect::<Vec<_>>().join(", ");
        bail!("{}: {} of {} tensors missing (first: {shown})", path.display(), missing.len(), vars.len());
    }
    for (name, var) in &vars {
        let key = format!("{prefix}{name}");
        let src = &named[&key];
        if src.size() != var.size() {
            bail!("{}: {key} has shape {:?}, the model expects {:?}", path.display(), src.size(), var.size());
        }
        let mut dst = var.shallow_clone();
        tch::no_grad(|| dst.f_copy_(&src.f_to_device(var.device())?))
            .with_context(|| format!("copying {key} from {}", path.display()))?;
    }
    let mut ignored: Vec<String> = named
        .keys()
        .filter(|k| k.starts_with(prefix) && !vars.contains_key(&k[prefix.len()..]))
        .cloned()
        .collect();
    ignored.sort();
    if !ignored.is_empty() {
        tracing::info!(file = %path.display(), count = ignored.len(), first = %ignored[0], "tokenizer weights: keys without a variable ignored");
    }
    Ok(LoadReport { loaded: vars.len(), ignored })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn load_checks_presence_and_shape_and_keeps_dtype() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0]).to_kind(Kind::BFloat16);
        let extra = Tensor::zeros([2], (Kind::Float, Device::Cpu));
        Tensor::write_safetensors(&[("m.a", &a), ("m.buf", &extra), ("other", &extra)], &path).unwrap();

        let vs = nn::VarStore::new(Device::Cpu);
        let v = vs.root().sub("a").zeros("x", &[3]);
        drop(v);
        let vs2 = nn::VarStore::new(Device::Cpu);
        let var = vs2.root().zeros("a", &[3]);
        let rep = load_safetensors(&vs2, &path, "m.").unwrap();
        assert_eq!(rep, LoadReport { loaded: 1, ignored: vec!["m.buf".into()] });
        assert_eq!(var.kind(), Kind::Float);
        assert_eq!(Vec::<f32>::try_from(&var).unwrap(), vec![1.0, 2.0, 3.0]);

        // Missing key, wrong shape, missing file: clear errors.
        let e = load_safetensors(&vs, &path, "m.").unwrap_err().to_string();
        assert!(e.contains("m.a.x"), "{e}");
        let vs3 = nn::VarStore::new(Device::Cpu);
        let _ = vs3.root().zeros("a", &[4]);
        assert!(load_safetensors(&vs3, &path, "m.").unwrap_err().to_string().contains("shape"));
        assert!(load_safetensors(&vs3, &dir.path().join("nope.safetensors"), "").unwrap_err().to_string().contains("does not exist"));
    }
}
