//! Configuration of the Phi-1.5 / Show-o transformer (docs/MODEL.md §1) and its conversion to and from
//! the Hugging Face `config.json` of `PhiForCausalLM`.

use crate::config::AttentionKernel;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::path::Path;

/// Transformer sizes (TOML section `[model]`). Defaults are the paper's (Show-o / PWM) values.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PhiConfig {
    /// Rows of the embedding and of lm_head (66690 for PWM, 58498 for Show-o, 51200 for Phi-1.5).
    pub vocab_size: i64,
    /// Model width D (2048).
    pub hidden_size: i64,
    /// Number of decoder blocks (24).
    pub num_layers: i64,
    /// Attention heads H; head dim = hidden_size / num_heads (32 heads of 64).
    pub num_heads: i64,
    /// Width of the MLP's hidden layer (8192).
    pub intermediate_size: i64,
    /// Leading head dims that get rotary embeddings (32 of 64 = partial_rotary_factor 0.5); even.
    pub rotary_dim: i64,
    /// RoPE base theta (10000).
    pub rope_theta: f64,
    /// Epsilon of every LayerNorm (1e-5).
    pub layer_norm_eps: f64,
    /// Longest sequence (positions) the model accepts; NAVSIM sequences need 3000.
    pub max_position_embeddings: i64,
    /// Per-head LayerNorm on q and k before RoPE (Show-o / PWM: true; Phi-1.5: false).
    pub qk_layernorm: bool,
    /// Std of the normal init of linear and embedding weights for fresh models (0.02).
    pub initializer_range: f64,
    /// Use the fused CUDA kernels (qk-LayerNorm + rotary, the blocks' residual sum) where they exist: on a
    /// CUDA device, in a build that compiled them. The CPU always runs the unfused ops. Not a
    /// model property: never written to, and defaulted when read from, a `config.json`.
    pub fused_kernels: bool,
    /// How attention applies the PWM mask: `"bounded"` (the flash kernel with a per-row key
    /// bound, CUDA bf16; the default), `"mask"` (SDPA with the block mask) or `"prefix"` (causal
    /// flash + span lookahead), docs/ATTENTION.md. Not a model property, like `fused_kernels`.
    pub attention: AttentionKernel,
}

/// Default of `model.fused_kernels`: on. On one H100 (2026-12-23, benches/RESULTS.md) the
/// kernels matched the composition they replace, output and gradients, fp32 and bf16, up to
/// the paper's shapes (`tests/fused_ops.rs`, `pwm bench fused`), and made the paper-size
/// fine-tuning step 1.28× faster (334 → 262 ms). Where they are not compiled in (no nvcc at
/// build time) or on the CPU, the model runs the composition whatever this says.
pub const FUSED_KERNELS_DEFAULT: bool = true;

impl Default for PhiConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl PhiConfig {
    /// The PWM paper's transformer: 2048 wide, 24 layers, 32 heads, MLP 8192, vocab 66690,
    /// positions 3000 (enough for NAVSIM sequences), qk-layernorm on.
    pub fn paper() -> Self {
        Self {
            vocab_size: 66690,
            hidden_size: 2048,
            num_layers: 24,
            num_heads: 32,
            intermediate_size: 8192,
            rotary_dim: 32,
            rope_theta: 10000.0,
            layer_norm_eps: 1e-5,
            max_position_embeddings: 3000,
            qk_layernorm: true,
            initializer_range: 0.02,
            fused_kernels: FUSED_KERNELS_DEFAULT,
            attention: AttentionKernel::default(),
        }
    }

    /// Head dimension hidden_size / num_heads.
    pub fn head_dim(&self) -> i64 {
        self.hidden_size / self.num_heads.max(1)
    }

    /// Checks the sizes are consistent; errors name the offending field.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("vocab_size", self.vocab_size),
            ("hidden_size", self.hidden_size),
            ("num_layers", self.num_layers),
            ("num_heads", self.num_heads),
            ("intermediate_size", self.intermediate_size),
            ("max_position_embeddings", self.max_position_embeddings),
        ];
        for (name, v) in positive {
            if v <= 0 {
                bail!("model.{name} = {v} must be > 0");
            }
        }
        if self.hidden_size % self.num_heads != 0 {
            bail!("model.hidden_size = {} is not divisible by model.num_heads = {}", self.hidden_size, self.num_heads);
        }
        let hd = self.head_dim();
        if self.rotary_dim < 0 || self.rotary_dim > hd || self.rotary_dim % 2 != 0 {
            bail!("model.rotary_dim = {} must be even and within 0..={hd} (the head dim)", self.rotary_dim);
        }
        if self.rope_theta.is_nan() || self.rope_theta <= 0.0 || self.layer_norm_eps.is_nan() || self.layer_norm_eps <= 0.0 {
            bail!("model.rope_theta ({}) and model.layer_norm_eps ({}) must be > 0", self.rope_theta, self.layer_norm_eps);
        }
        Ok(())
    }

    /// Parses a Hugging Face Phi `config.json` (transformers 4.x or 5.x style).
    ///
    /// Reads `rope_theta` / `partial_rotary_factor` from `rope_parameters` (5.x) or the top level
    /// (4.x). Rejects what this implementation does not do: grouped-query attention, an activation
    /// other than tanh-GELU, tied embeddings.
    pub fn from_hf_json(v: &Value, file: &Path) -> Result<Self> {
        let at = |k: &str| format!("{}: field {k:?}", file.display());
        let int = |k: &str| -> Result<i64> { v.get(k).and_then(Value::as_i64).with_context(|| format!("{} missing or not an integer", at(k))) };
        let rope = v.get("rope_parameters").filter(|r| r.is_object());
        let float_or = |k: &str, default: f64| -> Result<f64> {
            let found = rope.and_then(|r| r.get(k)).or_else(|| v.get(k));
            match found {
                None | Some(Value::Null) => Ok(default),
                Some(x) => x.as_f64().with_context(|| format!("{} is not a number", at(k))),
            }
        };
        if let Some(mt) = v.get("model_type").and_then(Value::as_str) {
            if mt != "phi" {
                bail!("{}: model_type {mt:?} is not \"phi\"", file.display());
            }
        }
        let hidden = int("hidden_size")?;
        let heads = int("num_attention_heads")?;
        if let Some(kv) = v.get("num_key_value_heads").and_then(Value::as_i64) {
            if kv != heads {
                bail!("{}: num_key_value_heads = {kv} != num_attention_heads = {heads} (GQA is not supported)", file.display());
            }
        }
        if let Some(act) = v.get("hidden_act").and_then(Value::as_str) {
            if !matches!(act, "gelu_new" | "gelu_pytorch_tanh" | "gelu_fast") {
                bail!("{}: hidden_act {act:?} is not a tanh-approximated GELU", file.display());
            }
        }
        if v.get("tie_word_embeddings").and_then(Value::as_bool) == Some(true) {
            bail!("{}: tie_word_embeddings = true is not supported (Phi's lm_head is untied)", file.display());
        }
        if heads <= 0 || hidden % heads != 0 {
            bail!("{}: hidden_size {hidden} not divisible by num_attention_heads {heads}", file.display());
        }
        let head_dim = hidden / heads;
        let factor = float_or("partial_rotary_factor", 0.5)?;
        let cfg = Self {
            vocab_size: int("vocab_size")?,
            hidden_size: hidden,
            num_layers: int("num_hidden_layers")?,
            num_heads: heads,
            intermediate_size: int("intermediate_size")?,
            // transformers truncates with int(); do the same so odd factors give the same dims.
            rotary_dim: (head_dim as f64 * factor) as i64,
            rope_theta: float_or("rope_theta", 10000.0)?,
            layer_norm_eps: v.get("layer_norm_eps").and_then(Value::as_f64).unwrap_or(1e-5),
            max_position_embeddings: v.get("max_position_embeddings").and_then(Value::as_i64).unwrap_or(2048),
            qk_layernorm: v.get("qk_layernorm").and_then(Value::as_bool).unwrap_or(false),
            initializer_range: v.get("initializer_range").and_then(Value::as_f64).unwrap_or(0.02),
            fused_kernels: FUSED_KERNELS_DEFAULT,
            attention: AttentionKernel::default(),
        };
        cfg.validate().with_context(|| format!("invalid model config in {}", file.display()))?;
        Ok(cfg)
    }

    /// Whether a JSON object looks like a Hugging Face Phi config (has the size fields).
    pub fn is_hf_json(v: &Value) -> bool {
        ["hidden_size", "num_attention_heads", "num_hidden_layers", "intermediate_size", "vocab_size"]
            .iter()
            .all(|k| v.get(*k).is_some())
    }

    /// The Hugging Face `config.json` of this model (readable by transformers 4.x and 5.x).
    pub fn to_hf_json(&self) -> Value {
        let factor = self.rotary_dim as f64 / self.head_dim() as f64;
        json!({
            "architectures": ["PhiForCausalLM"],
            "model_type": "phi",
            "vocab_size": self.vocab_size,
            "hidden_size": self.hidden_size,
            "intermediate_size": self.intermediate_size,
            "num_hidden_layers": self.num_layers,
            "num_attention_heads": self.num_heads,
            "num_key_value_heads": self.num_heads,
            "hidden_act": "gelu_new",
            "max_position_embeddings": self.max_position_embeddings,
            "layer_norm_eps": self.layer_norm_eps,
            "initializer_range": self.initializer_range,
            "qk_layernorm": self.qk_layernorm,
            "tie_word_embeddings": false,
            "partial_rotary_factor": factor,
            "rope_theta": self.rope_theta,
            "rope_parameters": {"rope_type": "default", "rope_theta": self.rope_theta, "partial_rotary_factor": factor},
            "resid_pdrop": 0.0,
            "embd_pdrop": 0.0,
            "attention_dropout": 0.0,
            "torch_dtype": "float32",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_values() {
        let c = PhiConfig::paper();
        assert_eq!((c.hidden_size, c.num_layers, c.num_heads, c.intermediate_size), (2048, 24, 32, 8192));
        assert_eq!((c.vocab_size, c.head_dim(), c.rotary_dim), (66690, 64, 32));
        c.validate().unwrap();
    }

    #[test]
    fn hf_json_round_trip_and_errors() {
        let c = PhiConfig { vocab_size: 300, hidden_size: 64, num_layers: 2, num_heads: 4, intermediate_size: 128, rotary_dim: 8, ..PhiConfig::paper() };
        let j = c.to_hf_json();
        assert!(PhiConfig::is_hf_json(&j));
        let back = PhiConfig::from_hf_json(&j, Path::new("config.json")).unwrap();
        assert_eq!(back, c);
        let mut bad = j.clone();
        bad["num_key_value_heads"] = json!(2);
        let e = PhiConfig::from_hf_json(&bad, Path::new("x/config.json")).unwrap_err().to_string();
        assert!(e.contains("x/config.json") && e.contains("GQA"), "{e}");
        let mut missing = j;
        missing.as_object_mut().unwrap().remove("hidden_size");
        let e = PhiConfig::from_hf_json(&missing, Path::new("c.json")).unwrap_err().to_string();
        assert!(e.contains("hidden_size"), "{e}");
        let toml_err = toml::from_str::<PhiConfig>("hidden_sise = 3").unwrap_err().to_string();
        assert!(toml_err.contains("hidden_sise"), "{toml_err}");
    }
}
