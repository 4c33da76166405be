//! `pwm data text`: a text corpus (FineWeb-style Parquet, JSONL, `.jsonl.zst`;
//! [`crate::data::text_corpus`]) → `text` token shards ([`crate::data::language_shards`]) for
//! the text language-modelling task of pretraining.
//!
//! Documents are tokenised with the given `tokenizer.json` (Phi-1.5's for real runs) and packed
//! GPT-style: each document's ids followed by the end-of-text id, concatenated in corpus order,
//! cut into records of exactly `seq_len` tokens (no padding, so no compute is spent on it). The
//! tail shorter than one record is dropped and counted. Documents are tokenised in parallel in
//! batches; the order of the output does not depend on the thread count.

use super::out_dir;
use crate::data::language_shards::{text_fields, TEXT};
use crate::data::shards::{Record, ShardWriter, Value};
use crate::data::text_corpus::for_each_document;
use crate::text_tokenizer::TextTokenizer;
use anyhow::{bail, Result};
use rayon::prelude::*;
use std::path::PathBuf;
use tracing::info;

/// Documents tokenised together (enough to keep every core busy, small enough to hold).
const BATCH_DOCUMENTS: usize = 512;

/// What `pwm data text` builds.
#[derive(Debug, Clone)]
pub struct TextShardsJob {
    /// A corpus file or a directory of them.
    pub input: PathBuf,
    /// Column (Parquet) or key (JSONL) of the documents.
    pub field: String,
    /// The text tokenizer (`tokenizer.json`).
    pub tokenizer: PathBuf,
    pub out: PathBuf,
    /// Tokens per packed record.
    pub seq_len: usize,
    pub records_per_shard: usize,
    /// Replace the shards of another dataset found in `out`.
    pub replace: bool,
}

/// What the job counted (also in the shard meta, under `stats`).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct TextShardsStats {
    pub files: u64,
    pub documents: u64,
    pub skipped_empty: u64,
    pub records: u64,
    /// Tokens of all documents with their separators.
    pub tokens: u64,
    /// Tokens of the last, incomplete record (not written).
    pub dropped_tail_tokens: u64,
}

/// Packs token ids into fixed-length records.
struct Packer {
    seq_len: usize,
    eot: u32,
    pending: Vec<u32>,
    tokens: u64,
}

impl Packer {
    /// Adds one document's ids and its separator; returns the records completed by it.
    fn push(&mut self, ids: &[u32]) -> Vec<Vec<u32>> {
        self.pending.extend_from_slice(ids);
        self.pending.push(self.eot);
        self.tokens += ids.len() as u64 + 1;
        let full = self.pending.len() / self.seq_len * self.seq_len;
        let out = self.pending[..full].chunks(self.seq_len).map(<[u32]>::to_vec).collect();
        self.pending.drain(..full);
        out
    }
}

/// Runs the job; returns its counts.
pub fn build_text_shards(job: &TextShardsJob) -> Result<TextShardsStats> {
    if job.seq_len < 2 {
        bail!("`pwm data text --seq-len {}`: a packed record needs at least 2 tokens", job.seq_len);
    }
    let text = TextTokenizer::load(&job.tokenizer)?;
    let fields = text_fields(job.seq_len);
    let meta = serde_json::json!({
        "text_vocab_size": text.vocab_size(),
        "sot_eot_id": text.eot_id(),
        "seq_len": job.seq_len,
        "source": job.input.display().to_string(),
        "field": job.field,
        "code_version": crate::code_version(),
    });
    let what = format!("pwm data text --out {}", job.out.display());
    out_dir::check_out_dir(&job.out, TEXT, &fields, &meta, job.replace, &what)?;
    let mut writer = ShardWriter::create(&job.out, TEXT, fields, meta, job.records_per_shard)?;
    let mut packer = Packer { seq_len: job.seq_len, eot: text.eot_id(), pending: Vec::new(), tokens: 0 };
    let mut records = 0u64;
    let mut batch: Vec<String> = Vec::with_capacity(BATCH_DOCUMENTS);
    let mut flush = |batch: &mut Vec<String>, writer: &mut ShardWriter| -> Result<()> {
        let ids = batch.par_iter().map(|d| text.encode(d)).collect::<Result<Vec<_>>>()?;
        for doc in ids {
            for r in packer.push(&doc) {
                writer.push(Record::from([("tokens".into(), Value::Int(r.into_iter().map(i64::from).collect()))]))?;
                records += 1;
            }
        }
        batch.clear();
        Ok(())
    };
    let corpus = for_each_document(&job.input, &job.field, |d| {
        batch.push(d.to_string());
        if batch.len() == BATCH_DOCUMENTS {
            flush(&mut batch, &mut writer)?;
        }
        Ok(())
    })?;
    flush(&mut batch, &mut writer)?;
    let stats = TextShardsStats {
        files: corpus.files,
        documents: corpus.documents,
        skipped_empty: corpus.skipped_empty,
        records,
        tokens: packer.tokens,
        dropped_tail_tokens: packer.pending.len() as u64,
    };
    if records == 0 {
        bail!("text corpus {}: its {} tokens ({} documents) do not fill one record of {} tokens", job.input.display(), stats.tokens, stats.documents, job.seq_len);
    }
    writer.meta_mut()["stats"] = serde_json::to_value(&stats)?;
    let index = writer.finish()?;
    out_dir::remove_unlisted_shards(&job.out, &index)?;
    text.save(&job.out.join(crate::file_names::TEXT_TOKENIZER))?;
    info!(
        "packed {} documents of {} ({} empty skipped) into {records} records of {} tokens in {} ({} tail tokens dropped)",
        stats.documents,
        job.input.display(),
        stats.skipped_empty,
        job.seq_len,
        job.out.display(),
        stats.dropped_tail_tokens
    );
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::language_shards::LanguageTokens;
    use crate::data::shards::ShardDataset;

    #[test]
    fn packer_cuts_exact_records_with_separators() {
        let mut p = Packer { seq_len: 4, eot: 9, pending: vec![], tokens: 0 };
        assert!(p.push(&[1, 2]).is_empty());
        assert_eq!(p.push(&[3, 4, 5, 6, 7, 8]), vec![vec![1, 2, 9, 3], vec![4, 5, 6, 7]]);
        assert_eq!((p.pending.clone(), p.tokens), (vec![8, 9], 10));
    }

    #[test]
    fn jsonl_corpus_to_text_shards() {
        let d = tempfile::tempdir().unwrap();
        let docs = ["the ego vehicle turns left", "a truck brakes", "", "the road bends right and the ego vehicle slows"];
        let lines: String = docs.iter().map(|t| format!("{}\n", serde_json::json!({ "text": t }))).collect();
        std::fs::write(d.path().join("c.jsonl"), lines).unwrap();
        let tok = TextTokenizer::train_word_level(docs, 100).unwrap();
        tok.save(&d.path().join("tok.json")).unwrap();
        let job = TextShardsJob {
            input: d.path().join("c.jsonl"),
            field: "text".into(),
            tokenizer: d.path().join("tok.json"),
            out: d.path().join("out"),
            seq_len: 5,
            records_per_shard: 2,
            replace: false,
        };
        let stats = build_text_shards(&job).unwrap();
        // 5 + 1, 3 + 1, 9 + 1 tokens = 20: four records of 5, nothing dropped.
        assert_eq!((stats.documents, stats.skipped_empty, stats.tokens, stats.records, stats.dropped_tail_tokens), (3, 1, 20, 4, 0));
        let ds = ShardDataset::open(&job.out, true).unwrap();
        assert_eq!(ds.len(), 4);
        assert_eq!(LanguageTokens::of(&ds, TEXT).unwrap().per_record, 5);
        let all: Vec<u32> = (0..4).flat_map(|i| ds.get(i).unwrap()["tokens"].ints().unwrap().iter().map(|&t| t as u32).collect::<Vec<_>>()).collect();
        let eot = tok.eot_id();
        assert_eq!(all.iter().filter(|&&t| t == eot).count(), 3);
        let first_doc: Vec<u32> = all.iter().copied().take_while(|&t| t != eot).collect();
        assert_eq!(tok.decode(&first_doc).unwrap(), docs[0]);
        assert!(TextTokenizer::load(&job.out.join("tokenizer.json")).unwrap().same_ids(&tok));
        // Too short a corpus for one record: a one-line error.
        let short = TextShardsJob { seq_len: 100, out: d.path().join("short"), ..job };
        let e = build_text_shards(&short).unwrap_err().to_string();
        assert!(e.contains("do not fill one record of 100 tokens"), "{e}");
    }
}
