//! Loading a [`Phi`] from a model directory (HF, Show-o or pwm layout, see
//! [`crate::model::model_dir`]) and saving one in the Hugging Face layout.
//!
//! Loading copies each tensor from its memory-mapped file straight into the matching VarStore
//! variable (cast to the variable's dtype, moved to its device), one tensor at a time. Every
//! variable must be found with the right shape; the only accepted mismatch is a checkpoint with
//! fewer vocabulary rows than the model when a [`VocabLayout`] is given, in which case the missing
//! rows are filled per docs/MODEL.md §2 ([`extend_vocab_rows`]).

use crate::model::config::PhiConfig;
use crate::model::model_dir::{CheckpointLayout, ModelDir};
use crate::model::phi::Phi;
use crate::model::resize::{extend_vocab_rows, VOCAB_TENSORS};
use crate::io::{durable, safetensors as st};
use crate::vocab::VocabLayout;
use anyhow::{bail, Context, Result};
use std::collections::BTreeSet;
use std::path::Path;
use tch::{nn::VarStore, Device, Kind};

/// How to load a model directory.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Device of the parameters.
    pub device: Device,
    /// Parameter dtype (fp32 for CPU debugging, bf16 for training on GPUs).
    pub kind: Kind,
    /// Grow the vocabulary to this layout's total, filling new rows from the context-code rows.
    pub vocab: Option<VocabLayout>,
    /// Override the config's maximum number of positions (e.g. 3000 for NAVSIM).
    pub max_position_embeddings: Option<i64>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { device: Device::Cpu, kind: Kind::Float, vocab: None, max_position_embeddings: None }
    }
}

/// A model loaded from disk with the VarStore that owns its parameters.
pub struct LoadedPhi {
    /// Owner of every parameter (names = HF keys).
    pub vs: VarStore,
    /// The model.
    pub model: Phi,
    /// Its config (vocab_size after any resize).
    pub config: PhiConfig,
    /// Layout the weights came from.
    pub layout: CheckpointLayout,
}

/// Opens `dir`, builds a [`Phi`] of its config and loads its weights.
pub fn load_phi(dir: &Path, opts: &LoadOptions) -> Result<LoadedPhi> {
    let src = ModelDir::open(dir)?;
    let mut config = src.config.clone();
    if let Some(n) = opts.max_position_embeddings {
        config.max_position_embeddings = n;
    }
    if let Some(v) = &opts.vocab {
        let total = v.total() as i64;
        if config.vocab_size > total {
            bail!("{}: checkpoint vocab {} is larger than the layout's {total}", dir.display(), config.vocab_size);
        }
        config.vocab_size = total;
    }
    let mut vs = VarStore::new(opts.device);
    let model = Phi::new(&vs.root(), &config)?;
    // Converting the (fresh) variables first keeps one copy in memory; set_data keeps the model's
    // handles valid.
    match opts.kind {
        Kind::Float | Kind::BFloat16 | Kind::Half | Kind::Double => vs.set_kind(opts.kind),
        k => bail!("unsupported parameter kind {k:?}"),
    }
    load_weights(&vs, &src, opts.vocab.as_ref())?;
    // Loaded models only run inference (forecasting, logits): one q/k/v GEMM per layer.
    model.pack_for_inference()?;
    Ok(LoadedPhi { vs, model, config, layout: src.layout })
}

/// Whether a VarStore variable belongs to a [`Phi`] built at the root (`model.*`, `lm_head.*`).
/// Other modules sharing the VarStore (command embedding, ego MLP, action head) must live under
/// other top-level names; loading and saving leave them alone.
pub fn is_phi_variable(name: &str) -> bool {
    name.starts_with("model.") || name.starts_with("lm_head.")
}

/// The [`Phi`] variables of `vs` by name.
fn phi_variables(vs: &VarStore) -> std::collections::HashMap<String, tch::Tensor> {
    vs.variables().into_iter().filter(|(k, _)| is_phi_variable(k)).collect()
}

/// Copies every [`Phi`] variable of `vs` from `src` (see the module docs for the rules).
pub fn load_weights(vs: &VarStore, src: &ModelDir, vocab: Option<&VocabLayout>) -> Result<()> {
    let vars = phi_variables(vs);
    if vars.is_empty() {
        bail!("load_weights: the VarStore holds no model.* / lm_head.* variables (build the Phi at the root path)");
    }
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    let _guard = tch::no_grad_guard();
    for name in names {
        let mut var = vars[name].shallow_clone();
        let file = src.file_of(name).map(|p| p.display().to_string()).unwrap_or_default();
        let mut t = src.require(name)?;
        let (want, got) = (var.size(), t.size());
        if want != got {
            let resizable = VOCAB_TENSORS.contains(&name.as_str()) && want[1..] == got[1..] && want[0] > got[0];
            match (resizable, vocab) {
                (true, Some(layout)) => t = extend_vocab_rows(&t, want[0], layout, name)?,
                (true, None) => bail!(
                    "{file}: tensor {name:?} has {} vocabulary rows but the model has {}; pass a vocab layout to grow it",
                    got[0], want[0]
                ),
                _ => bail!("{file}: tensor {name:?} has shape {got:?}, the model expects {want:?}"),
            }
        }
        let t = t
            .f_to_kind(var.kind())
            .and_then(|t| t.f_to_device(var.device()))
            .with_context(|| format!("{file}: converting tensor {name:?}"))?;
        var.f_copy_(&t).with_context(|| format!("{file}: copying tensor {name:?}"))?;
    }
    let used: BTreeSet<&str> = vars.keys().map(String::as_str).collect();
    // Other modules' tensors (planning heads) are loaded by their owners.
    let unused: Vec<String> = src.names().into_iter().filter(|n| is_phi_variable(n) && !used.contains(n.as_str())).collect();
    if !unused.is_empty() {
        // e.g. rotary `inv_freq` buffers of old checkpoints, or heads of a wrapper model.
        tracing::warn!(dir = %src.dir.display(), count = unused.len(), first = ?unused.first(), "checkpoint tensors not used by the model");
    }
    Ok(())
}

/// Saves the [`Phi`] variables of `vs` (built at its root) and `config` as a Hugging Face
/// directory: `config.json` + `model.safetensors`, readable by
/// `transformers.PhiForCausalLM.from_pretrained`.
pub fn save_hf(dir: &Path, config: &PhiConfig, vs: &VarStore) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let vars = phi_variables(vs);
    let mut tensors: Vec<(String, tch::Tensor)> = vars.iter().map(|(k, v)| (k.clone(), v.detach())).collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    // st::save writes a temp file and renames it, so a crash never leaves a half-written
    // model.safetensors; the "format" metadata is what transformers' save_pretrained writes
    // (older versions insist on it).
    let path = dir.join("model.safetensors");
    st::save(&path, &tensors, Some(std::collections::HashMap::from([("format".to_string(), "pt".to_string())])))?;
    let cfg_path = dir.join("config.json");
    let mut json = config.to_hf_json();
    let kind = vars.get("model.embed_tokens.weight").map_or(Kind::Float, |t| t.kind());
    json["torch_dtype"] = serde_json::json!(match kind {
        Kind::BFloat16 => "bfloat16",
        Kind::Half => "float16",
        _ => "float32",
    });
    durable::write_atomic(&cfg_path, serde_json::to_string_pretty(&json)?.as_bytes())
}
