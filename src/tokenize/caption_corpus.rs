//! `pwm data captions`: an image–caption corpus (img2dataset webdataset tars, a folder with a
//! captions JSONL, or a Hugging Face `save_to_disk` folder; [`crate::data::image_captions`]) → `captions` token shards
//! ([`crate::data::language_shards`]) for the captioning task of pretraining.
//!
//! The shards are made to go with one set of video shards (`--like`): each image is resized and
//! centre-cropped to their context resolution and encoded by their image codec's
//! high-resolution branch (Q_h of a learned tokenizer, or the patch codec's context grid), so its
//! codes are context codes of their vocabulary layout; each caption is tokenised by their
//! `tokenizer.json`. Images that do not decode are counted and skipped (the first few are
//! named in the log), as are samples without a caption.

use super::{out_dir, Codec, CodecConfig};
use crate::data::frame::decode_frame;
use crate::data::image_captions::{for_each_pair_of_split, CaptionPair, CaptionStats};
use crate::data::language_shards::{caption_fields, pad_caption, CAPTIONS};
use crate::data::shards::{Record, ShardDataset, ShardWriter, Value};
use crate::text_tokenizer::TextTokenizer;
use crate::vocab::VocabConfig;
use crate::world::Resolution;
use anyhow::{anyhow, bail, Context, Result};
use image::RgbImage;
use rayon::prelude::*;
use std::path::PathBuf;
use tracing::{info, warn};

/// Pairs decoded and encoded together.
const BATCH_IMAGES: usize = 64;
/// Undecodable images named in the log before only counting them.
const NAMED_FAILURES: u64 = 5;

/// What `pwm data captions` builds.
#[derive(Debug, Clone)]
pub struct CaptionShardsJob {
    /// A webdataset tar, a directory of them, a folder with a captions JSONL, or a Hugging Face
    /// `save_to_disk` folder.
    pub input: PathBuf,
    /// The split read from a Hugging Face `DatasetDict` (other layouts have none).
    pub split: String,
    /// The video shards (from `pwm tokenize`) whose codec, resolution and tokenizer to use.
    pub like: PathBuf,
    pub out: PathBuf,
    /// Caption ids kept per record (longer captions are cut and counted).
    pub max_caption_tokens: usize,
    pub records_per_shard: usize,
    pub replace: bool,
}

/// What the job counted (also in the shard meta, under `stats`).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct CaptionShardsStats {
    pub read: CaptionStats,
    pub records: u64,
    pub skipped_undecodable_image: u64,
    pub truncated_captions: u64,
}

/// The video shards' facts a caption job needs.
struct Like {
    codec: Codec,
    resolution: Resolution,
    context_tokens: usize,
    vocab: VocabConfig,
    text: TextTokenizer,
}

impl Like {
    fn open(job: &CaptionShardsJob) -> Result<Self> {
        let ds = ShardDataset::open(&job.like, false).context("`pwm data captions --like`")?;
        let tokens = crate::data::clips::ClipTokens::of(&ds).context("`pwm data captions --like`")?;
        let meta = &ds.index.meta;
        let dir = job.like.display();
        let codec: CodecConfig = serde_json::from_value(meta["codec"].clone()).map_err(|e| anyhow!("{dir}: shard meta `codec`: {e}"))?;
        let [h, w]: [u32; 2] = serde_json::from_value(meta["context_resolution"].clone()).map_err(|e| anyhow!("{dir}: shard meta `context_resolution`: {e}"))?;
        let vocab: VocabConfig = serde_json::from_value(meta["vocab"].clone()).map_err(|e| anyhow!("{dir}: shard meta `vocab`: {e}"))?;
        let text = TextTokenizer::load(&job.like.join(crate::file_names::TEXT_TOKENIZER))?;
        Ok(Self { codec: Codec::new(&codec, &dir.to_string())?, resolution: Resolution { height: h, width: w }, context_tokens: tokens.context_tokens, vocab, text })
    }

    /// Context codes of each image, `context_tokens` each.
    fn encode(&self, images: &[RgbImage]) -> Result<Vec<Vec<i64>>> {
        let flat: Vec<i64> = match &self.codec {
            Codec::Patch(p) => images.par_iter().map(|i| p.encode(i, p.cfg.context_grid)).collect::<Result<Vec<_>>>()?.concat().into_iter().map(i64::from).collect(),
            Codec::Learned(l) => l.encode_images(images)?,
        };
        if flat.len() != images.len() * self.context_tokens {
            bail!("the image codec made {} codes for {} images, expected {} each", flat.len(), images.len(), self.context_tokens);
        }
        Ok(flat.chunks(self.context_tokens.max(1)).map(<[i64]>::to_vec).collect())
    }
}

/// Runs the job; returns its counts.
pub fn build_caption_shards(job: &CaptionShardsJob) -> Result<CaptionShardsStats> {
    if job.max_caption_tokens == 0 {
        bail!("`pwm data captions --max-caption-tokens 0`: a caption needs at least one token");
    }
    let like = Like::open(job)?;
    let fields = caption_fields(like.context_tokens, job.max_caption_tokens);
    let meta = serde_json::json!({
        "vocab": like.vocab,
        "text_vocab_size": like.vocab.text_vocab_size,
        "sot_eot_id": like.vocab.sot_eot_id,
        "context_tokens": like.context_tokens,
        "context_resolution": [like.resolution.height, like.resolution.width],
        "max_caption_tokens": job.max_caption_tokens,
        "like": job.like.display().to_string(),
        "source": job.input.display().to_string(),
        "code_version": crate::code_version(),
    });
    let what = format!("pwm data captions --out {}", job.out.display());
    out_dir::check_out_dir(&job.out, CAPTIONS, &fields, &meta, job.replace, &what)?;
    let mut writer = ShardWriter::create(&job.out, CAPTIONS, fields, meta, job.records_per_shard)?;
    let mut stats = CaptionShardsStats::default();
    let mut batch: Vec<CaptionPair> = Vec::with_capacity(BATCH_IMAGES);
    let flush = |batch: &mut Vec<CaptionPair>, writer: &mut ShardWriter, stats: &mut CaptionShardsStats| -> Result<()> {
        let decoded: Vec<Result<RgbImage>> = batch.par_iter().map(|p| decode_frame(&p.image, &p.origin, like.resolution)).collect();
        let mut kept = Vec::new();
        for (pair, img) in batch.drain(..).zip(decoded) {
            match img {
                Ok(img) => kept.push((pair, img)),
                Err(e) => {
                    stats.skipped_undecodable_image += 1;
                    if stats.skipped_undecodable_image <= NAMED_FAILURES {
                        warn!("skipped: {e:#}");
                    }
                }
            }
        }
        if kept.is_empty() {
            return Ok(());
        }
        let images: Vec<RgbImage> = kept.iter().map(|(_, i)| i.clone()).collect();
        for ((pair, _), codes) in kept.into_iter().zip(like.encode(&images)?) {
            let ids = like.text.encode(&pair.caption).with_context(|| pair.origin.clone())?;
            let (caption, cut) = pad_caption(&ids, job.max_caption_tokens);
            stats.truncated_captions += cut as u64;
            writer.push(Record::from([
                ("codes".into(), Value::Int(codes)),
                ("caption".into(), Value::Int(caption)),
                ("caption_text".into(), Value::Text(pair.caption)),
            ]))?;
            stats.records += 1;
        }
        Ok(())
    };
    let read = for_each_pair_of_split(&job.input, &job.split, |p| {
        batch.push(p);
        if batch.len() == BATCH_IMAGES {
            flush(&mut batch, &mut writer, &mut stats)?;
        }
        Ok(())
    })?;
    flush(&mut batch, &mut writer, &mut stats)?;
    stats.read = read;
    if stats.records == 0 {
        bail!("image-caption corpus {}: no usable pair ({:?}, {} undecodable images)", job.input.display(), stats.read, stats.skipped_undecodable_image);
    }
    writer.meta_mut()["stats"] = serde_json::to_value(&stats)?;
    let index = writer.finish()?;
    out_dir::remove_unlisted_shards(&job.out, &index)?;
    like.text.save(&job.out.join(crate::file_names::TEXT_TOKENIZER))?;
    info!(
        "tokenized {} image-caption pairs of {} into {} ({} undecodable images, {} without a caption, {} empty captions skipped; {} captions cut to {} tokens)",
        stats.records,
        job.input.display(),
        job.out.display(),
        stats.skipped_undecodable_image,
        stats.read.skipped_no_caption,
        stats.read.skipped_empty_caption,
        stats.truncated_captions,
        job.max_caption_tokens
    );
    Ok(stats)
}
