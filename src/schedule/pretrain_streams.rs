//! The three data streams of pretraining and where each task's samples come from
//! (docs/MODEL.md §6):
//!
//! - video: windows of the `video_clips` shards (`data.shards`);
//! - captioning: `captions` shards (`data.caption_shards`, from `pwm data captions`), or, when
//!   that is not set, a random frame's context codes and caption of a clip;
//! - text: `text` shards (`data.text_shards`, from `pwm data text`), or a clip's caption.
//!
//! Each stream has its own shard set, its own held-out tail and its own position (cursor and
//! epoch) in the checkpoint. Shards of the language tasks must share the video shards'
//! vocabulary: the same text tokenizer (every token the same id) and, for captions, the same
//! image codec's context codes; a mismatch is refused at start with the file and what differs.
//! Shapes: Nc context codes, Nd dynamic codes per frame.

use super::pretrain::Objective;
use super::setup::{self, ClipShards};
use crate::data::language_shards::{unpad_caption, LanguageTokens, CAPTIONS, TEXT};
use crate::data::shards::{Record, ShardDataset};
use crate::model::PhiConfig;
use crate::runtime::splitmix64;
use crate::sequence::{build_caption_sample, build_text_sample, build_video_sample, Sample, VideoFrame, VideoSeqConfig};
use crate::text_tokenizer::TextTokenizer;
use crate::vocab::VocabLayout;
use anyhow::{bail, Context, Result};
use std::path::Path;
use std::sync::Arc;

/// What turning a record into a sample needs besides the record.
#[derive(Clone)]
pub struct SampleShape {
    pub layout: VocabLayout,
    pub seq: VideoSeqConfig,
    /// Frames per video sample.
    pub clip_frames: usize,
    /// A video sample starts on a clip frame that is a multiple of this (the shards' context
    /// frames when their codes follow the carried-context rule; else 1, any frame).
    pub start_every: usize,
    pub text: Arc<TextTokenizer>,
}

/// Where one task's records come from.
#[derive(Clone)]
pub enum Source {
    /// The video clip shards (for the language tasks: the clips' own captions).
    Clips(Arc<ShardDataset>),
    Captions(Arc<ShardDataset>),
    Text(Arc<ShardDataset>),
}

/// One task's stream: its source and which records train (`0..n_train`; the rest are held out).
#[derive(Clone)]
pub struct Stream {
    pub source: Source,
    pub n_train: u64,
}

impl Stream {
    pub fn dataset(&self) -> &ShardDataset {
        match &self.source {
            Source::Clips(d) | Source::Captions(d) | Source::Text(d) => d,
        }
    }

    /// Held-out records.
    pub fn eval_range(&self) -> std::ops::Range<u64> {
        self.n_train..self.dataset().len()
    }

    /// Where the stream reads from, for the log.
    pub fn describe(&self) -> String {
        let what = match &self.source {
            Source::Clips(_) => "clips",
            Source::Captions(_) => "image-caption records",
            Source::Text(_) => "packed text records",
        };
        format!("{} ({} {what} train, {} held out)", self.dataset().dir.display(), self.n_train, self.dataset().len() - self.n_train)
    }

    /// Sample of `task` from record `i`; `draw` seeds a clip's random window / frame.
    pub fn sample(&self, task: Objective, i: u64, shape: &SampleShape, draw: u64) -> Result<Sample> {
        let rec = self.dataset().get(i)?;
        let at = || self.dataset().describe_record(i);
        match &self.source {
            Source::Clips(_) => clip_sample(task, &rec, shape, draw).with_context(at),
            Source::Captions(_) => {
                let codes: Vec<u32> = rec["codes"].ints()?.iter().map(|&c| c as u32).collect();
                build_caption_sample(&shape.layout, &codes, &unpad_caption(rec["caption"].ints()?)).with_context(at)
            }
            Source::Text(_) => {
                let ids: Vec<u32> = rec["tokens"].ints()?.iter().map(|&t| t as u32).collect();
                build_text_sample(&shape.layout, &ids).with_context(at)
            }
        }
    }
}

/// The first frame of a `clip_frames` video window in a clip of `frames`, drawn by `draw`: any
/// frame when `every` is 1, else a multiple of `every` (the context grid the codes were made on).
fn window_start(draw: u64, frames: usize, clip_frames: usize, every: usize) -> usize {
    let every = every.max(1);
    every * (splitmix64(draw) % ((frames - clip_frames) / every + 1) as u64) as usize
}

/// Builds the sample of `task` from clip record `rec`; `draw` seeds the random window/frame.
fn clip_sample(task: Objective, rec: &Record, shape: &SampleShape, draw: u64) -> Result<Sample> {
    let (layout, seq, clip_frames) = (&shape.layout, &shape.seq, shape.clip_frames);
    let ctx = rec["context"].ints()?;
    let dynamic = rec["dynamic"].ints()?;
    let captions: Vec<&str> = rec["captions"].text()?.lines().collect();
    let frames = captions.len();
    let pick = |n: usize| (splitmix64(draw) % n.max(1) as u64) as usize;
    let (nc, nd) = (seq.context_tokens, seq.dynamic_tokens);
    let codes = |v: &[i64], f: usize, n: usize| v[f * n..(f + 1) * n].iter().map(|&c| c as u32).collect::<Vec<u32>>();
    match task {
        Objective::Video => {
            let start = window_start(draw, frames, clip_frames, shape.start_every);
            let ctx_at = seq.context_frames(clip_frames);
            let fr: Vec<VideoFrame> = (0..clip_frames)
                .map(|i| VideoFrame { dynamic: codes(dynamic, start + i, nd), context: ctx_at.contains(&i).then(|| codes(ctx, start + i, nc)) })
                .collect();
            build_video_sample(layout, seq, &fr)
        }
        Objective::Caption => {
            let f = pick(frames);
            build_caption_sample(layout, &codes(ctx, f, nc), &shape.text.encode(captions[f])?)
        }
        Objective::Text => build_text_sample(layout, &shape.text.encode(captions[pick(frames)])?),
    }
}

/// Opens `dir` (`data.<key>` of config `file`) as language shards of `kind` that go with the
/// video shards `clips`, holding out the last `eval_records`; checks their vocabulary and that
/// their samples fit the model's positions.
pub fn open_language(file: &str, key: &str, dir: &Path, kind: &str, clips: &ClipShards, eval_records: usize, model: &PhiConfig) -> Result<Stream> {
    let ctx = || format!("config {file}: data.{key}");
    let ds = Arc::new(ShardDataset::open(dir, true).with_context(ctx)?);
    let tokens = LanguageTokens::of(&ds, kind).with_context(ctx)?;
    let layout = &clips.tokens.layout;
    if tokens.text_vocab_size != layout.text_vocab_size() || tokens.sot_eot_id != layout.sot() {
        bail!(
            "config {file}: data.{key} = {}: text ids 0..{} with end-of-text {}, but the video shards' ({}) are 0..{} with end-of-text {}; tokenize both with the same tokenizer.json",
            dir.display(),
            tokens.text_vocab_size,
            tokens.sot_eot_id,
            clips.dataset.dir.display(),
            layout.text_vocab_size(),
            layout.sot()
        );
    }
    let tok_path = dir.join(crate::file_names::TEXT_TOKENIZER);
    if !TextTokenizer::load(&tok_path).with_context(ctx)?.same_ids(&clips.text) {
        bail!("config {file}: data.{key}: {} gives tokens other ids than the video shards' tokenizer ({}); tokenize both with the same tokenizer.json", tok_path.display(), clips.dataset.dir.display());
    }
    let sample_tokens = match kind {
        CAPTIONS => {
            if tokens.vocab.as_ref() != Some(&clips.tokens.vocab) || tokens.per_record != clips.tokens.context_tokens {
                bail!(
                    "config {file}: data.{key} = {}: its image codes ({} per image, vocabulary {:?}) are not those of the video shards ({}: {} per context frame, {:?}); make them with `pwm data captions --like {}`",
                    dir.display(),
                    tokens.per_record,
                    tokens.vocab,
                    clips.dataset.dir.display(),
                    clips.tokens.context_tokens,
                    clips.tokens.vocab,
                    clips.dataset.dir.display()
                );
            }
            // <|mmu|> <|soi|> codes <|eoi|> <|sot|> caption <|eot|>
            tokens.per_record + 5 + max_caption(&ds)?
        }
        TEXT => tokens.per_record + 2,
        other => bail!("unknown language shard kind `{other}`"),
    };
    setup::check_positions(file, kind, sample_tokens, model)?;
    let n_train = ds.len().saturating_sub(eval_records as u64);
    if n_train == 0 {
        bail!("config {file}: data.eval_records = {eval_records} leaves no training record of the {} in data.{key}", ds.len());
    }
    Ok(Stream { source: if kind == CAPTIONS { Source::Captions(ds) } else { Source::Text(ds) }, n_train })
}

/// Caption ids per record of caption shards.
fn max_caption(ds: &ShardDataset) -> Result<usize> {
    crate::data::clips::meta_count(ds, "max_caption_tokens")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_start_on_the_context_grid_of_carried_shards() {
        let starts = |every| (0..200u64).map(|d| window_start(d, 40, 24, every)).collect::<std::collections::BTreeSet<_>>();
        assert_eq!(starts(10), [0, 10].into(), "40-frame clips, 24-frame windows: starts 0 and 10 only");
        assert_eq!(starts(1), (0..=16).collect(), "any start without a grid");
        assert_eq!(window_start(7, 24, 24, 10), 0);
        // Without a grid the start is the draw's, as before the grid existed.
        assert_eq!(window_start(9, 40, 24, 1), (splitmix64(9) % 17) as usize);
    }
}
