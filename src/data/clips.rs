//! What `video_clips` token shards (written by `pwm tokenize`, docs/FORMATS.md) say about their
//! tokens: the vocabulary layout their ids belong to, frames per clip and codes per frame.
//! Every reader of clip shards (the pretraining and fine-tuning schedules, planning,
//! forecasting) takes these facts from here.

use super::shards::ShardDataset;
use crate::vocab::{VocabConfig, VocabLayout};
use anyhow::{anyhow, bail, Result};

/// The record kind of clip shards.
pub const VIDEO_CLIPS: &str = "video_clips";
/// Meta `dynamic_context` of clips whose dynamic codes follow the video sequence's context rule.
pub const CARRIED_VIDEO: &str = "carried_video";
/// Meta `dynamic_context` of packed planning records coded with the planning sequence's rule.
pub const CARRIED_PLANNING: &str = "carried_planning";

/// The token facts of a clip shard dataset (from its index `meta`).
#[derive(Debug, Clone)]
pub struct ClipTokens {
    pub layout: VocabLayout,
    /// The sizes the layout is made from (what shards that go with these record).
    pub vocab: VocabConfig,
    /// Frames per clip.
    pub frames: usize,
    /// Codes of one high-resolution context frame.
    pub context_tokens: usize,
    /// Codes of one low-resolution dynamic frame.
    pub dynamic_tokens: usize,
    /// Set when the dynamic codes were made with the context a video sequence carries, a
    /// context frame every this many clip frames from frame 0 (`pwm tokenize`'s
    /// `data.context_every`, meta `dynamic_context = "carried_video"`): a video sample must then
    /// start on one of those frames. `None`: codes that do not depend on a context (the patch
    /// codec), planning records, or shards from before the rule.
    pub carried_context_every: Option<usize>,
}

impl ClipTokens {
    /// Reads the facts of `ds`, which must hold `video_clips` records.
    pub fn of(ds: &ShardDataset) -> Result<Self> {
        let dir = ds.dir.display();
        if ds.index.kind != VIDEO_CLIPS {
            bail!("{dir}: holds `{}` records, not `{VIDEO_CLIPS}`", ds.index.kind);
        }
        let meta = &ds.index.meta;
        let vocab: VocabConfig = serde_json::from_value(meta["vocab"].clone()).map_err(|e| anyhow!("{dir}: shard meta `vocab`: {e}"))?;
        Ok(Self {
            layout: VocabLayout::new(&vocab)?,
            vocab: vocab.clone(),
            frames: meta_count(ds, "frames")?,
            context_tokens: meta_count(ds, "context_tokens")?,
            dynamic_tokens: meta_count(ds, "dynamic_tokens")?,
            carried_context_every: (meta["dynamic_context"] == CARRIED_VIDEO).then(|| meta_count(ds, "context_every")).transpose()?,
        })
    }
}

/// The count `key` of the shard meta of `ds`.
pub fn meta_count(ds: &ShardDataset, key: &str) -> Result<usize> {
    ds.index.meta[key].as_u64().map(|v| v as usize).ok_or_else(|| anyhow!("{}: shard meta has no `{key}`", ds.dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::shards::{FieldSpec, FieldType, Record, ShardWriter, Value};

    /// Opens a one-record clip shard set whose meta has `extra` merged in.
    fn tokens_with(extra: serde_json::Value) -> Result<ClipTokens> {
        let d = tempfile::tempdir().unwrap();
        let vocab = VocabConfig { text_vocab_size: 10, sot_eot_id: 9, num_specials: 9, context_codebook_size: 8, dynamic_codebook_size: 8, showo_compat_ids: false };
        let mut meta = serde_json::json!({"vocab": vocab, "frames": 2, "context_tokens": 1, "dynamic_tokens": 1});
        meta.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
        let fields = vec![FieldSpec { name: "dynamic".into(), dtype: FieldType::I16, shape: vec![2, 1] }];
        let mut w = ShardWriter::create(d.path(), VIDEO_CLIPS, fields, meta, 4).unwrap();
        w.push(Record::from([("dynamic".into(), Value::Int(vec![1, 2]))])).unwrap();
        w.finish().unwrap();
        ClipTokens::of(&ShardDataset::open(d.path(), true).unwrap())
    }

    #[test]
    fn carried_context_grid_is_read_only_from_carried_video_shards() {
        let carried = tokens_with(serde_json::json!({"dynamic_context": CARRIED_VIDEO, "context_every": 10})).unwrap();
        assert_eq!(carried.carried_context_every, Some(10));
        let planning = tokens_with(serde_json::json!({"dynamic_context": CARRIED_PLANNING, "context_every": 10})).unwrap();
        assert_eq!(planning.carried_context_every, None);
        assert_eq!(tokens_with(serde_json::json!({"context_every": 10})).unwrap().carried_context_every, None, "patch-codec shards");
        let e = tokens_with(serde_json::json!({"dynamic_context": CARRIED_VIDEO})).unwrap_err().to_string();
        assert!(e.contains("context_every"), "{e}");
    }
}
