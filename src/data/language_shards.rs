//! What the token shards of the two language tasks of pretraining hold (written by
//! `pwm data text` and `pwm data captions`, docs/data/text.md and docs/data/captions.md), in
//! one place for their writers and for the pretraining schedule that reads them:
//!
//! - `text` shards: one record per packed sequence, `tokens` `[seq_len]` (I32) of text ids,
//!   documents concatenated with the end-of-text id between them;
//! - `captions` shards: one record per image, `codes` `[context_tokens]` (I16, the image through
//!   the image tokenizer's high-resolution branch), `caption` `[max_caption_tokens]` (I32 text
//!   ids, padded with [`PAD`]) and `caption_text` (the caption itself, for inspection).
//!
//! Both record their text tokenizer's size and end-of-text id (`text_vocab_size`,
//! `sot_eot_id`) and keep its `tokenizer.json`; caption shards also record the whole
//! vocabulary layout (`vocab`) of the video shards whose image tokenizer made their codes.

use super::shards::{FieldSpec, FieldType, ShardDataset};
use crate::vocab::VocabConfig;
use anyhow::{anyhow, bail, Result};

/// Record kind of packed text sequences.
pub const TEXT: &str = "text";
/// Record kind of image–caption pairs.
pub const CAPTIONS: &str = "captions";
/// Padding after a caption's ids (no text id is negative).
pub const PAD: i64 = -1;

/// The fields of `text` shards of sequences of `seq_len` tokens.
pub fn text_fields(seq_len: usize) -> Vec<FieldSpec> {
    vec![FieldSpec { name: "tokens".into(), dtype: FieldType::I32, shape: vec![seq_len as i64] }]
}

/// The fields of `captions` shards.
pub fn caption_fields(context_tokens: usize, max_caption_tokens: usize) -> Vec<FieldSpec> {
    vec![
        FieldSpec { name: "codes".into(), dtype: FieldType::I16, shape: vec![context_tokens as i64] },
        FieldSpec { name: "caption".into(), dtype: FieldType::I32, shape: vec![max_caption_tokens as i64] },
        FieldSpec { name: "caption_text".into(), dtype: FieldType::Text, shape: vec![] },
    ]
}

/// A caption's ids padded (or cut) to `len`; returns them and whether the caption was cut.
pub fn pad_caption(ids: &[u32], len: usize) -> (Vec<i64>, bool) {
    let mut out: Vec<i64> = ids.iter().take(len).map(|&i| i as i64).collect();
    out.resize(len, PAD);
    (out, ids.len() > len)
}

/// The ids of a padded caption.
pub fn unpad_caption(ids: &[i64]) -> Vec<u32> {
    ids.iter().take_while(|&&i| i != PAD).map(|&i| i as u32).collect()
}

/// The token facts of a language shard dataset (from its index `meta`).
#[derive(Debug, Clone)]
pub struct LanguageTokens {
    /// Text ids are `0..text_vocab_size`; `sot_eot_id` is the end-of-text id.
    pub text_vocab_size: u32,
    pub sot_eot_id: u32,
    /// Tokens per record: `seq_len` of text shards, `context_tokens` of caption shards.
    pub per_record: usize,
    /// The whole vocabulary layout (caption shards: their codes are context codes of it).
    pub vocab: Option<VocabConfig>,
}

impl LanguageTokens {
    /// Reads the facts of `ds`, which must hold records of `kind` ([`TEXT`] or [`CAPTIONS`]).
    pub fn of(ds: &ShardDataset, kind: &str) -> Result<Self> {
        let dir = ds.dir.display();
        if ds.index.kind != kind {
            bail!("{dir}: holds `{}` records, not `{kind}`", ds.index.kind);
        }
        let meta = &ds.index.meta;
        let vocab = match kind {
            CAPTIONS => Some(serde_json::from_value::<VocabConfig>(meta["vocab"].clone()).map_err(|e| anyhow!("{dir}: shard meta `vocab`: {e}"))?),
            _ => None,
        };
        let per_record = super::clips::meta_count(ds, if kind == TEXT { "seq_len" } else { "context_tokens" })?;
        Ok(Self {
            text_vocab_size: super::clips::meta_count(ds, "text_vocab_size")? as u32,
            sot_eot_id: super::clips::meta_count(ds, "sot_eot_id")? as u32,
            per_record,
            vocab,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn captions_pad_and_unpad() {
        assert_eq!(pad_caption(&[5, 6], 4), (vec![5, 6, PAD, PAD], false));
        assert_eq!(pad_caption(&[5, 6, 7], 2), (vec![5, 6], true));
        assert_eq!(unpad_caption(&[5, 0, PAD, PAD]), vec![5, 0]);
        assert_eq!(unpad_caption(&[5, 6]), vec![5, 6]);
    }
}
