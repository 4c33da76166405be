//! The set-up every schedule shares: where its task runs ([`Placement`]), the token shards it
//! reads with the checks every reader makes ([`ClipShards`]), the model's vocabulary and
//! positions against them, and seeded initial weights in a `VarStore` of the run's dtype.
//! Each check fails with one line naming the config file and key, in the same words for every
//! schedule.

use crate::data::clips::ClipTokens;
use crate::data::shards::ShardDataset;
use crate::model::PhiConfig;
use crate::text_tokenizer::TextTokenizer;
use anyhow::{bail, Context, Result};
use std::path::Path;
use std::sync::Arc;
use tch::{nn, Device, Kind, Tensor};

/// Where a schedule's task runs: the device, the parameter dtype (`run.precision` resolved for
/// the device), and this process's rank among `world`.
#[derive(Debug, Clone, Copy)]
pub struct Placement {
    pub device: Device,
    pub kind: Kind,
    pub rank: usize,
    pub world: usize,
}

/// `data.shards` of a schedule: `video_clips` token shards with their token facts, their text
/// tokenizer (checked against the vocabulary layout), and the split of the clips into training
/// clips and the held-out last `data.eval_clips`.
pub struct ClipShards {
    pub dataset: Arc<ShardDataset>,
    pub tokens: ClipTokens,
    pub text: Arc<TextTokenizer>,
    /// Clips `0..n_train` train; the rest are held out.
    pub n_train: u64,
}

impl ClipShards {
    /// Opens `shards` (`data.shards` of config `file`) holding out the last `eval_clips` clips.
    pub fn open(file: &str, shards: &Path, eval_clips: usize) -> Result<Self> {
        let dataset = Arc::new(ShardDataset::open(shards, true).with_context(|| format!("config {file}: data.shards"))?);
        let tokens = ClipTokens::of(&dataset).with_context(|| format!("config {file}: data.shards"))?;
        let text_path = shards.join(crate::file_names::TEXT_TOKENIZER);
        let text = Arc::new(TextTokenizer::load(&text_path)?);
        crate::text_tokenizer::check_fits(&text, tokens.layout.text_vocab_size(), tokens.layout.sot(), &text_path)?;
        let n_train = dataset.len().saturating_sub(eval_clips as u64);
        if n_train == 0 {
            bail!("config {file}: data.eval_clips = {eval_clips} leaves no training clip of {}", dataset.len());
        }
        Ok(Self { dataset, tokens, text, n_train })
    }
}

/// Fits `model.vocab_size` to the shards' vocabulary of `vocab_total` ids: 0 takes it; a
/// smaller value cannot embed every id and is an error.
pub fn fit_vocab(file: &str, model: &mut PhiConfig, vocab_total: u32) -> Result<()> {
    if model.vocab_size == 0 {
        model.vocab_size = vocab_total as i64;
    } else if model.vocab_size < vocab_total as i64 {
        bail!("config {file}: key `model.vocab_size` = {} is smaller than the shards' vocabulary ({vocab_total} ids)", model.vocab_size);
    }
    Ok(())
}

/// Checks that `what` samples of `tokens` tokens fit `model.max_position_embeddings`.
pub fn check_positions(file: &str, what: &str, tokens: usize, model: &PhiConfig) -> Result<()> {
    if tokens as i64 > model.max_position_embeddings {
        bail!("config {file}: {what} samples are {tokens} tokens, more than model.max_position_embeddings = {}", model.max_position_embeddings);
    }
    Ok(())
}

/// Seeds libtorch's generator with `run.seed` so that the initial weights are a function of
/// the seed alone (every rank builds the same model; rank 0's copy is broadcast anyway).
pub fn seed_initial_weights(seed: u64) {
    tch::manual_seed(seed as i64);
}

/// Builds a model with `build` in a fresh `VarStore` on `at.device`, from seeded initial weights,
/// and casts its parameters to `at.kind`.
pub fn seeded_var_store<M>(seed: u64, at: Placement, build: impl FnOnce(&nn::Path) -> Result<M>) -> Result<(nn::VarStore, M)> {
    seed_initial_weights(seed);
    let mut vs = nn::VarStore::new(at.device);
    let model = build(&vs.root())?;
    if at.kind != Kind::Float {
        vs.set_kind(at.kind);
    }
    Ok((vs, model))
}

/// Every variable of `vs`, named by its path (what [`crate::engine::Task::named_parameters`]
/// hands the engine for a model that trains whole).
pub fn parameters_of(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    vs.variables().into_iter().collect()
}

/// Training FLOPs per token of a dense transformer in `vs`: 6 · parameters (forward 2N,
/// backward 4N; attention's quadratic term left out, as the usual MFU convention does).
pub fn dense_flops_per_token(vs: &nn::VarStore) -> f64 {
    let n: i64 = vs.trainable_variables().iter().map(|t| t.numel() as i64).sum();
    6.0 * n as f64
}
