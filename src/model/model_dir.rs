//! Finding the weights and the model config in a model directory, whatever its layout:
//!
//! | layout | detected by | weights | model config |
//! |---|---|---|---|
//! | pwm checkpoint | `manifest.json` present | `model.safetensors` (HF key names) | `model_config.json` (pwm [`PhiConfig`] JSON), else `config.json` (HF), else the run config stored in the manifest (`config`, TOML): table `[model.transformer]` or `[model]` as a [`PhiConfig`] |
//! | Show-o | `pytorch_model.safetensors[.index.json]`, or keys prefixed `showo.` | same | `config.json` if it is a Phi config, else inferred from the weights |
//! | Hugging Face | otherwise | `model.safetensors` or sharded `model.safetensors.index.json` | `config.json` (Phi) |
//!
//! Key prefixes (`showo.`, or any other wrapper) are found as whatever precedes
//! `model.embed_tokens.weight` and stripped, so callers always see HF names.
//!
//! Inferring a Show-o config from the weights (Show-o's own `config.json` describes its wrapper,
//! not the Phi inside): vocab and width from the embedding, layers from the key count, MLP width
//! from `fc1`, heads from the qk-layernorm width (= head dim); the rest takes Phi-1.5's values
//! (partial rotary 0.5, theta 10000, eps 1e-5, 2048 positions). A Show-o directory whose Phi differs
//! in those must carry a Phi `config.json`.

use crate::model::config::PhiConfig;
use crate::io::safetensors::SafetensorsFile;
use anyhow::{bail, Context, Result};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use tch::Tensor;

/// The suffix every supported layout has; what precedes it is the key prefix.
const EMBED_KEY: &str = "model.embed_tokens.weight";

/// On-disk layout of a model directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointLayout {
    /// Hugging Face `PhiForCausalLM` (`config.json` + `model.safetensors`, maybe sharded).
    HuggingFace,
    /// Show-o (`showo.` key prefix, `pytorch_model.safetensors`).
    ShowO,
    /// A pwm checkpoint step directory (`manifest.json` + `model.safetensors`).
    Pwm,
}

/// An opened model directory: its layout, config and (memory-mapped) weight files.
pub struct ModelDir {
    /// The directory.
    pub dir: PathBuf,
    /// Detected layout.
    pub layout: CheckpointLayout,
    /// Model config (read or inferred).
    pub config: PhiConfig,
    /// Key prefix stripped from every tensor name ("" or "showo.").
    pub prefix: String,
    files: Vec<SafetensorsFile>,
    paths: Vec<PathBuf>,
    /// HF name → (file index, full key in that file).
    index: BTreeMap<String, (usize, String)>,
}

impl ModelDir {
    /// Opens `dir`, detecting its layout (see the module docs).
    pub fn open(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            bail!("model directory {} does not exist or is not a directory", dir.display());
        }
        let is_pwm = dir.join(crate::file_names::MANIFEST).is_file();
        if is_pwm {
            // Every read of a pwm checkpoint goes through its checksums (`checkpoint.init_from`,
            // forecasting, planning): a changed weight is refused here as `pwm ckpt inspect`
            // would call it corrupt.
            crate::checkpoint::verify(dir)?;
        }
        let (paths, showo_file) = weight_files(dir)?;
        let files = paths.iter().map(|p| SafetensorsFile::open(p)).collect::<Result<Vec<_>>>()?;
        let names: Vec<Vec<String>> = files.iter().map(SafetensorsFile::names).collect();
        let prefix = find_prefix(dir, &names)?;
        let mut index = BTreeMap::new();
        for (fi, keys) in names.iter().enumerate() {
            for key in keys {
                if let Some(name) = key.strip_prefix(prefix.as_str()) {
                    if let Some((prev, _)) = index.insert(name.to_string(), (fi, key.clone())) {
                        bail!("tensor {key:?} appears in both {} and {}", paths[prev].display(), paths[fi].display());
                    }
                }
            }
        }
        let layout = if is_pwm {
            CheckpointLayout::Pwm
        } else if showo_file || prefix == "showo." {
            CheckpointLayout::ShowO
        } else {
            CheckpointLayout::HuggingFace
        };
        let mut me = Self { dir: dir.to_path_buf(), layout, config: PhiConfig::paper(), prefix, files, paths, index };
        me.config = me.read_config()?;
        Ok(me)
    }

    /// HF names of every tensor in the directory.
    pub fn names(&self) -> Vec<String> {
        self.index.keys().cloned().collect()
    }

    /// File holding tensor `name` (for error messages).
    pub fn file_of(&self, name: &str) -> Option<&Path> {
        self.index.get(name).map(|(fi, _)| self.paths[*fi].as_path())
    }

    /// Shape of tensor `name`, if present.
    pub fn shape(&self, name: &str) -> Option<Vec<i64>> {
        self.index.get(name).and_then(|(fi, key)| self.files[*fi].info(key).ok()).map(|(shape, _)| shape)
    }

    /// Reads tensor `name` (HF name) as a CPU tensor of its stored dtype; `None` if absent.
    pub fn tensor(&self, name: &str) -> Result<Option<Tensor>> {
        match self.index.get(name) {
            None => Ok(None),
            Some((fi, key)) => Ok(Some(self.files[*fi].tensor(key)?)),
        }
    }

    /// Like [`Self::tensor`], but a missing tensor is an error naming the directory and key.
    pub fn require(&self, name: &str) -> Result<Tensor> {
        self.tensor(name)?.with_context(|| {
            let files: Vec<String> = self.paths.iter().map(|p| p.display().to_string()).collect();
            format!("missing tensor {:?} (key {:?}) in {}", name, format!("{}{name}", self.prefix), files.join(", "))
        })
    }

    fn read_config(&self) -> Result<PhiConfig> {
        let pwm_cfg = self.dir.join("model_config.json");
        if self.layout == CheckpointLayout::Pwm && pwm_cfg.is_file() {
            let text = std::fs::read_to_string(&pwm_cfg).with_context(|| format!("reading {}", pwm_cfg.display()))?;
            let de = &mut serde_json::Deserializer::from_str(&text);
            let cfg: PhiConfig = serde_path_to_error::deserialize(de).with_context(|| format!("parsing {}", pwm_cfg.display()))?;
            cfg.validate().with_context(|| format!("invalid model config in {}", pwm_cfg.display()))?;
            return Ok(cfg);
        }
        let hf_cfg = self.dir.join("config.json");
        if self.layout == CheckpointLayout::Pwm && !hf_cfg.is_file() {
            return config_from_manifest(&self.dir.join(crate::file_names::MANIFEST));
        }
        let json: Option<Value> = if hf_cfg.is_file() {
            let text = std::fs::read_to_string(&hf_cfg).with_context(|| format!("reading {}", hf_cfg.display()))?;
            Some(serde_json::from_str(&text).with_context(|| format!("parsing {} as JSON", hf_cfg.display()))?)
        } else {
            None
        };
        match json {
            Some(v) if PhiConfig::is_hf_json(&v) => PhiConfig::from_hf_json(&v, &hf_cfg),
            _ if self.layout == CheckpointLayout::ShowO => self.infer_config(),
            Some(_) => bail!("{} is not a Phi config (needs hidden_size, num_attention_heads, …)", hf_cfg.display()),
            None => bail!("{}: no config.json (or model_config.json for a pwm checkpoint)", self.dir.display()),
        }
    }

    fn infer_config(&self) -> Result<PhiConfig> {
        let shape = |n: &str| self.shape(n).with_context(|| format!("{}: cannot infer the config, missing tensor {n:?}", self.dir.display()));
        let embed = shape(EMBED_KEY)?;
        let fc1 = shape("model.layers.0.mlp.fc1.weight")?;
        let layers: BTreeSet<i64> = self
            .index
            .keys()
            .filter_map(|k| k.strip_prefix("model.layers.")?.split('.').next()?.parse().ok())
            .collect();
        let head_dim = match self.shape("model.layers.0.self_attn.q_layernorm.weight") {
            Some(s) => s[0],
            None => bail!("{}: no Phi config.json and no qk-layernorm weights to infer the head count from", self.dir.display()),
        };
        let cfg = PhiConfig {
            vocab_size: embed[0],
            hidden_size: embed[1],
            num_layers: layers.len() as i64,
            num_heads: embed[1] / head_dim,
            intermediate_size: fc1[0],
            rotary_dim: head_dim / 2,
            rope_theta: 10000.0,
            layer_norm_eps: 1e-5,
            max_position_embeddings: 2048,
            qk_layernorm: true,
            initializer_range: 0.02,
            fused_kernels: crate::model::config::FUSED_KERNELS_DEFAULT,
            attention: crate::config::AttentionKernel::default(),
        };
        tracing::info!(dir = %self.dir.display(), ?cfg, "Show-o directory without a Phi config.json: config inferred from the weights");
        cfg.validate().with_context(|| format!("config inferred from the weights of {}", self.dir.display()))?;
        Ok(cfg)
    }
}

/// The model config inside a pwm checkpoint's manifest: its `config` field holds the run's
/// resolved TOML; the transformer is `[model.transformer]` or the whole `[model]` table.
fn config_from_manifest(manifest: &Path) -> Result<PhiConfig> {
    let text = std::fs::read_to_string(manifest).with_context(|| format!("reading {}", manifest.display()))?;
    let v: Value = serde_json::from_str(&text).with_context(|| format!("parsing {}", manifest.display()))?;
    let run_toml = v.get("config").and_then(Value::as_str).with_context(|| {
        format!("{}: no model_config.json or config.json beside it and no \"config\" string inside it", manifest.display())
    })?;
    let run: toml::Table = toml::from_str(run_toml).with_context(|| format!("{}: the stored run config is not TOML", manifest.display()))?;
    let model = run.get("model").and_then(toml::Value::as_table);
    let candidates = [("model.transformer", model.and_then(|m| m.get("transformer")).and_then(toml::Value::as_table)), ("model", model)];
    let mut errors = Vec::new();
    for (name, table) in candidates {
        let Some(table) = table else { continue };
        match toml::Value::Table(table.clone()).try_into::<PhiConfig>() {
            Ok(cfg) => {
                cfg.validate().with_context(|| format!("{}: [{name}]", manifest.display()))?;
                return Ok(cfg);
            }
            Err(e) => errors.push(format!("[{name}]: {e}")),
        }
    }
    bail!("{}: the stored run config has no transformer config ({})", manifest.display(), if errors.is_empty() { "no [model] table".to_string() } else { errors.join("; ") })
}

/// The weight files of `dir` and whether they carry Show-o's file name.
fn weight_files(dir: &Path) -> Result<(Vec<PathBuf>, bool)> {
    for (stem, showo) in [("model", false), ("pytorch_model", true)] {
        let index = dir.join(format!("{stem}.safetensors.index.json"));
        if index.is_file() {
            return Ok((shards_of(&index)?, showo));
        }
        let single = dir.join(format!("{stem}.safetensors"));
        if single.is_file() {
            return Ok((vec![single], showo));
        }
    }
    bail!(
        "{}: no weights found (looked for model.safetensors[.index.json] and pytorch_model.safetensors[.index.json])",
        dir.display()
    )
}

/// Shard files named by a `*.safetensors.index.json` (`{"weight_map": {key: file}}`).
fn shards_of(index: &Path) -> Result<Vec<PathBuf>> {
    let text = std::fs::read_to_string(index).with_context(|| format!("reading {}", index.display()))?;
    let v: Value = serde_json::from_str(&text).with_context(|| format!("parsing {}", index.display()))?;
    let map = v.get("weight_map").and_then(Value::as_object).with_context(|| format!("{}: no \"weight_map\" object", index.display()))?;
    let dir = index.parent().unwrap_or(Path::new("."));
    let mut files = BTreeSet::new();
    for (key, file) in map {
        let f = file.as_str().with_context(|| format!("{}: weight_map[{key:?}] is not a file name", index.display()))?;
        files.insert(dir.join(f));
    }
    for f in &files {
        if !f.is_file() {
            bail!("{}: shard {} is missing", index.display(), f.display());
        }
    }
    Ok(files.into_iter().collect())
}

/// The prefix before `model.embed_tokens.weight` (must be unique across files).
fn find_prefix(dir: &Path, names: &[Vec<String>]) -> Result<String> {
    let prefixes: BTreeSet<String> = names
        .iter()
        .flatten()
        .filter_map(|k| k.strip_suffix(EMBED_KEY).map(str::to_string))
        .collect();
    match prefixes.len() {
        1 => Ok(prefixes.into_iter().next().unwrap_or_default()),
        0 => bail!("{}: no tensor named {EMBED_KEY:?} (with any prefix): not a Phi checkpoint", dir.display()),
        _ => bail!("{}: several key prefixes hold {EMBED_KEY:?}: {prefixes:?}", dir.display()),
    }
}
