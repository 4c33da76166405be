//! The PWM transformer: Phi-1.5 with Show-o's qk-layernorm (docs/MODEL.md §1), its KV cache, and
//! loading / saving of Hugging Face, Show-o and pwm model directories.
//!
//! Files: [`config`] (sizes, HF `config.json`), [`layers`] (linear, LayerNorm), [`rotary`]
//! (partial RoPE), [`attention`], [`attention_probe`] (diagnostic attention weights), [`prefix`] (spans for mask-free attention), [`block`] (decoder layer + MLP), [`phi`] (the model),
//! [`kv_cache`], [`decode`] (fixed-shape greedy steps, CUDA graphs), [`model_dir`] (layout detection), [`resize`] (vocabulary
//! growth), [`checkpoint`] (load / save), [`logits`] (the `pwm logits` tool).
//!
//! The model knows nothing of ranks, optimizers or training checkpoints: callers build it on a
//! VarStore (whose variable names are the HF keys) and load weights into it. File access goes
//! through [`crate::io::safetensors`].

pub mod attention;
pub mod attention_probe;
pub mod block;
pub mod checkpoint;
pub mod config;
pub mod decode;
pub mod kv_cache;
pub mod layers;
pub mod logits;
pub mod model_dir;
pub mod packing;
pub mod phi;
pub mod prefix;
pub mod qk_norm;
pub mod resize;
pub mod rotary;

pub use checkpoint::{is_phi_variable, load_phi, load_weights, save_hf, LoadOptions, LoadedPhi};
pub use block::PackedGemms;
pub use config::PhiConfig;
pub use decode::{Decoder, StepHead, TokenReadback};
pub use kv_cache::{ChunkAttention, KvCache};
pub use logits::{logits_tool, logits_tool_with};
pub use model_dir::{CheckpointLayout, ModelDir};
pub use phi::{gather_positions, replace_positions, Phi};

#[cfg(test)]
mod tests;
