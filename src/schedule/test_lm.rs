//! The test-LM schedule (`run.schedule = "engine"`, the spelling configs keep): a small causal
//! transformer language model on generated text. It exercises everything the engine does (flat
//! buffers, AdamW, accumulation, clipping, checkpoints, exact resume, data-parallel slicing) in
//! seconds on a CPU, and stays as the engine's fixture beside the real PWM schedules.
//!
//! The text comes from a small stochastic grammar of driving sentences, generated per sample
//! index from the run seed, so any sample can be produced on any rank without coordination.
//! Shapes: B batch, L sequence length, D model width, H heads, K head dim, V vocabulary.

use super::setup::{self, Placement};
use crate::config::Config;
use crate::runtime::splitmix64;
use crate::engine::{MicroBatch, Task};
use crate::observe::MetricsSink;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// `[model]` of the test-LM schedule.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TestLmConfig {
    /// Model width D.
    pub hidden_size: i64,
    /// Transformer blocks.
    pub num_layers: i64,
    /// Attention heads H (D must be divisible by H).
    pub num_heads: i64,
    /// Training sequence length L in characters.
    pub seq_len: i64,
    /// Dropout probability on attention output and MLP output.
    pub dropout: f64,
}

impl Default for TestLmConfig {
    fn default() -> Self {
        Self { hidden_size: 64, num_layers: 2, num_heads: 4, seq_len: 64, dropout: 0.0 }
    }
}

impl TestLmConfig {
    /// Sizes at least 1, a width the head count divides, dropout in [0, 1).
    pub fn validate(&self, file: &str) -> Result<()> {
        use crate::config::limits::{check_dropout, check_positive};
        for (key, v) in [("model.hidden_size", self.hidden_size), ("model.num_layers", self.num_layers), ("model.num_heads", self.num_heads), ("model.seq_len", self.seq_len)] {
            check_positive(file, key, v)?;
        }
        if self.hidden_size % self.num_heads != 0 {
            anyhow::bail!("config {file}: key `model.hidden_size` ({}) must be divisible by `model.num_heads` ({})", self.hidden_size, self.num_heads);
        }
        check_dropout(file, "model.dropout", self.dropout)
    }
}

/// `[data]` of the test-LM schedule.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TestTextConfig {
    /// Held-out samples used by the evaluation.
    pub eval_samples: usize,
}

impl Default for TestTextConfig {
    fn default() -> Self {
        Self { eval_samples: 32 }
    }
}

const ALPHABET: &str = " abcdefghijklmnopqrstuvwxyz.,";

/// Vocabulary size of the generated text.
pub fn vocab_size() -> i64 {
    ALPHABET.len() as i64
}

/// Sentence `index` of the generated corpus for `seed`, long enough for `len + 1` characters.
pub fn sample_text(seed: u64, index: u64, len: usize) -> String {
    const SUBJ: &[&str] = &["the car", "a truck", "the ego vehicle", "a bus", "the cyclist"];
    const VERB: &[&str] = &["turns left", "turns right", "keeps straight", "slows down", "speeds up", "stops"];
    const PLACE: &[&str] = &["at the junction", "on the bridge", "near the park", "in the rain", "behind the van"];
    let mut state = splitmix64(seed ^ splitmix64(index));
    let mut pick = |n: usize| {
        state = splitmix64(state);
        (state % n as u64) as usize
    };
    let mut text = String::new();
    while text.len() <= len {
        text.push_str(SUBJ[pick(SUBJ.len())]);
        text.push(' ');
        text.push_str(VERB[pick(VERB.len())]);
        text.push(' ');
        text.push_str(PLACE[pick(PLACE.len())]);
        text.push_str(". ");
    }
    text
}

fn encode(text: &str, len: usize) -> Vec<i64> {
    text.bytes().take(len).map(|b| ALPHABET.bytes().position(|a| a == b).unwrap_or(0) as i64).collect()
}

/// One pre-LN transformer block with causal self-attention.
#[derive(Debug)]
struct Block {
    ln1: nn::LayerNorm,
    qkv: nn::Linear,
    proj: nn::Linear,
    ln2: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    heads: i64,
    dropout: f64,
}

impl Block {
    fn new(p: nn::Path, d: i64, heads: i64, dropout: f64) -> Self {
        Self {
            ln1: nn::layer_norm(&p / "ln1", vec![d], Default::default()),
            qkv: nn::linear(&p / "qkv", d, 3 * d, Default::default()),
            proj: nn::linear(&p / "proj", d, d, Default::default()),
            ln2: nn::layer_norm(&p / "ln2", vec![d], Default::default()),
            fc1: nn::linear(&p / "fc1", d, 4 * d, Default::default()),
            fc2: nn::linear(&p / "fc2", 4 * d, d, Default::default()),
            heads,
            dropout,
        }
    }

    fn forward(&self, x_BLD: &Tensor, train: bool) -> Tensor {
        let (b, l, d) = x_BLD.size3().expect("[B, L, D]");
        let k = d / self.heads;
        let qkv = self.qkv.forward(&self.ln1.forward(x_BLD)).view([b, l, 3, self.heads, k]).permute([2, 0, 3, 1, 4]);
        let (q_BHLK, k_BHLK, v_BHLK) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let a_BHLK = Tensor::scaled_dot_product_attention(&q_BHLK, &k_BHLK, &v_BHLK, None::<Tensor>, 0.0, true, None, false);
        let a_BLD = a_BHLK.transpose(1, 2).contiguous().view([b, l, d]);
        let x = x_BLD + self.proj.forward(&a_BLD).dropout(self.dropout, train);
        let h = self.fc2.forward(&self.fc1.forward(&self.ln2.forward(&x)).gelu("tanh"));
        &x + h.dropout(self.dropout, train)
    }
}

/// A tiny GPT-style character model.
#[derive(Debug)]
pub struct TestLm {
    tok: nn::Embedding,
    pos: nn::Embedding,
    blocks: Vec<Block>,
    ln_f: nn::LayerNorm,
    head: nn::Linear,
}

impl TestLm {
    pub fn new(p: &nn::Path, cfg: &TestLmConfig) -> Self {
        let d = cfg.hidden_size;
        Self {
            tok: nn::embedding(p / "tok", vocab_size(), d, Default::default()),
            pos: nn::embedding(p / "pos", cfg.seq_len, d, Default::default()),
            blocks: (0..cfg.num_layers).map(|i| Block::new(p / "blocks" / i, d, cfg.num_heads, cfg.dropout)).collect(),
            ln_f: nn::layer_norm(p / "ln_f", vec![d], Default::default()),
            head: nn::linear(p / "head", d, vocab_size(), Default::default()),
        }
    }

    /// Logits [B, L, V] for ids [B, L].
    pub fn forward(&self, ids_BL: &Tensor, train: bool) -> Tensor {
        let l = ids_BL.size()[1];
        let pos = Tensor::arange(l, (Kind::Int64, ids_BL.device()));
        let mut x = self.tok.forward(ids_BL) + self.pos.forward(&pos);
        for b in &self.blocks {
            x = b.forward(&x, train);
        }
        self.head.forward(&self.ln_f.forward(&x))
    }
}

/// The test-LM schedule: model, data cursor and evaluation.
pub struct TestLmTask {
    vs: nn::VarStore,
    model: TestLm,
    model_cfg: TestLmConfig,
    data_cfg: TestTextConfig,
    seed: u64,
    batch_size: usize,
    rank: usize,
    world: usize,
    device: Device,
    /// Next sample index of the global stream (same on every rank).
    cursor: u64,
}

impl TestLmTask {
    pub fn new(cfg: &mut Config, at: Placement) -> Result<Self> {
        let model_cfg: TestLmConfig = cfg.section("model")?;
        let data_cfg: TestTextConfig = cfg.section("data")?;
        model_cfg.validate(&cfg.source.display().to_string())?;
        cfg.resolve_section("model", &model_cfg)?;
        cfg.resolve_section("data", &data_cfg)?;
        let (vs, model) = setup::seeded_var_store(cfg.run.seed, at, |root| Ok(TestLm::new(root, &model_cfg)))?;
        let Placement { rank, world, device, .. } = at;
        Ok(Self { vs, model, model_cfg, data_cfg, seed: cfg.run.seed, batch_size: cfg.train.batch_size, rank, world, device, cursor: 0 })
    }

    fn batch(&self, first: u64, n: usize) -> (Tensor, Tensor) {
        let l = self.model_cfg.seq_len as usize;
        let mut ids = Vec::with_capacity(n * (l + 1));
        for i in 0..n as u64 {
            ids.extend(encode(&sample_text(self.seed, first + i, l + 1), l + 1));
        }
        let t = Tensor::from_slice(&ids).view([n as i64, l as i64 + 1]).to_device(self.device);
        (t.narrow(1, 0, l as i64), t.narrow(1, 1, l as i64))
    }

    fn loss(&self, x: &Tensor, y: &Tensor, train: bool) -> Tensor {
        let logits = self.model.forward(x, train).to_kind(Kind::Float);
        logits.view([-1, vocab_size()]).cross_entropy_for_logits(&y.reshape([-1]))
    }
}

impl Task for TestLmTask {
    fn named_parameters(&self) -> Vec<(String, Tensor)> {
        setup::parameters_of(&self.vs)
    }

    fn micro_batch(&mut self, _step: u64, _micro: usize) -> Result<MicroBatch> {
        let t0 = std::time::Instant::now();
        let b = self.batch_size;
        let (x, y) = self.batch(self.cursor + (self.rank * b) as u64, b);
        self.cursor += (self.world * b) as u64;
        let data_wait_s = t0.elapsed().as_secs_f64();
        let loss = self.loss(&x, &y, true);
        let tokens = (b as i64 * self.model_cfg.seq_len) as u64;
        Ok(MicroBatch { parts: vec![("lm".into(), loss.detach())], loss, tokens, samples: b as u64, data_wait_s })
    }

    fn flops_per_token(&self) -> f64 {
        setup::dense_flops_per_token(&self.vs)
    }

    fn evaluate(&mut self, step: u64, sink: Option<&mut MetricsSink>) -> Result<BTreeMap<String, f64>> {
        // Held-out samples live far beyond any training cursor.
        let (x, y) = self.batch(u64::MAX / 2, self.data_cfg.eval_samples);
        let loss = tch::no_grad(|| self.loss(&x, &y, false)).double_value(&[]);
        if let Some(s) = sink {
            s.scalar("eval/lm_loss", step, loss)?;
        }
        Ok(BTreeMap::from([("eval_loss".to_string(), loss)]))
    }

    fn state(&self) -> serde_json::Value {
        serde_json::json!({ "cursor": self.cursor })
    }

    fn load_state(&mut self, state: &serde_json::Value) -> Result<()> {
        self.cursor = state.get("cursor").and_then(|c| c.as_u64()).context("engine task state has no `cursor`")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_text_is_deterministic_and_in_alphabet() {
        let a = sample_text(1, 7, 100);
        assert_eq!(a, sample_text(1, 7, 100));
        assert_ne!(a, sample_text(2, 7, 100));
        assert!(a.bytes().all(|b| ALPHABET.as_bytes().contains(&b)));
    }
}
