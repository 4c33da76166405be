//! `pwm bench data` (corpora part): how fast the language corpora of pretraining become token
//! shards (`pwm data text`: documents and tokens per second; `pwm data captions`: images per
//! second through decode, resize + crop and the patch codec at the paper's 256 × 448, 16 × 28
//! codes), and loader samples per second from the shards each stream reads.
//!
//! The text tokenizer here is a word-level one trained on the generated corpus (no network, no
//! Phi download); Phi-1.5's byte-level BPE costs more per token, so text tokens/s is an upper
//! bound for it.

use super::emit;
use crate::data::language_shards::unpad_caption;
use crate::data::loader::{Loader, LoaderSpec};
use crate::data::shards::{FieldSpec, FieldType, Record, ShardDataset, ShardWriter, Value};
use crate::sequence::{build_caption_sample, build_text_sample};
use crate::text_tokenizer::TextTokenizer;
use crate::tokenize::caption_corpus::{build_caption_shards, CaptionShardsJob};
use crate::tokenize::text_corpus::{build_text_shards, TextShardsJob};
use crate::vocab::{VocabConfig, VocabLayout, NUM_NAMED_SPECIALS};
use anyhow::Result;
use serde_json::json;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

const WORDS: [&str; 12] = ["the", "ego", "vehicle", "turns", "left", "right", "a", "truck", "brakes", "ahead", "road", "bends"];

pub fn run(device: &str) -> Result<()> {
    let dir = tempfile::tempdir()?;
    let tok = text_corpus(dir.path(), device)?;
    captions(dir.path(), &tok, device)
}

/// 4000 documents of 200 words → text shards of 2046 tokens; then the text stream's loader.
fn text_corpus(dir: &Path, device: &str) -> Result<TextTokenizer> {
    let docs: Vec<String> = (0..4000usize).map(|d| (0..200).map(|w| WORDS[(d * 7 + w * w) % WORDS.len()]).collect::<Vec<_>>().join(" ")).collect();
    let lines: String = docs.iter().map(|t| format!("{}\n", json!({ "text": t }))).collect();
    std::fs::write(dir.join("corpus.jsonl"), lines)?;
    let tok = TextTokenizer::train_word_level(WORDS, 100)?;
    tok.save(&dir.join("tokenizer.json"))?;
    let job = TextShardsJob {
        input: dir.join("corpus.jsonl"),
        field: "text".into(),
        tokenizer: dir.join("tokenizer.json"),
        out: dir.join("text"),
        seq_len: 2046,
        records_per_shard: 4096,
        replace: true,
    };
    let t0 = Instant::now();
    let stats = build_text_shards(&job)?;
    let dt = t0.elapsed().as_secs_f64();
    emit("data.text_shards", device, json!({"documents": stats.documents, "tokens": stats.tokens, "threads": rayon::current_num_threads(), "documents_per_s": stats.documents as f64 / dt, "tokens_per_s": stats.tokens as f64 / dt}));
    let layout = layout_for(&tok, 8192)?;
    let ds = Arc::new(ShardDataset::open(&job.out, true)?);
    loader_rate("data.loader.text", device, &ds, move |r| {
        let ids: Vec<u32> = r["tokens"].ints()?.iter().map(|&t| t as u32).collect();
        build_text_sample(&layout, &ids).map(|s| s.len())
    })?;
    Ok(tok)
}

fn layout_for(tok: &TextTokenizer, codebook: u32) -> Result<VocabLayout> {
    VocabLayout::new(&vocab_for(tok, codebook))
}

fn vocab_for(tok: &TextTokenizer, codebook: u32) -> VocabConfig {
    VocabConfig { text_vocab_size: tok.vocab_size(), sot_eot_id: tok.eot_id(), num_specials: NUM_NAMED_SPECIALS, context_codebook_size: codebook, dynamic_codebook_size: codebook, showo_compat_ids: false }
}

/// 256 JPEGs of 512 × 384 in two webdataset tars → caption shards; then the caption loader.
fn captions(dir: &Path, tok: &TextTokenizer, device: &str) -> Result<()> {
    // The video shards the captions go with: one clip record is enough to carry the facts.
    let like = dir.join("video");
    let (bits, grid) = (13u32, [16u32, 28]);
    let nc = (grid[0] * grid[1]) as i64;
    let codec = json!({"kind": "patch", "checkpoint": "", "patch": {"context_grid": grid, "dynamic_grid": [4, 7], "bits": bits}});
    let meta = json!({"vocab": vocab_for(tok, 1 << bits), "frames": 1, "context_tokens": nc, "dynamic_tokens": 28, "context_resolution": [256, 448], "codec": codec});
    let fields = vec![FieldSpec { name: "context".into(), dtype: FieldType::I16, shape: vec![1, nc] }];
    let mut w = ShardWriter::create(&like, crate::data::clips::VIDEO_CLIPS, fields, meta, 1)?;
    w.push(Record::from([("context".into(), Value::Int(vec![0; nc as usize]))]))?;
    w.finish()?;
    tok.save(&like.join(crate::file_names::TEXT_TOKENIZER))?;

    let cc = dir.join("cc");
    std::fs::create_dir_all(&cc)?;
    let n = 256usize;
    let jpegs: Vec<Vec<u8>> = (0..8)
        .map(|k| {
            let img = image::RgbImage::from_fn(512, 384, |x, y| image::Rgb([(x / 2) as u8, (y / 2) as u8, (k * 30) as u8]));
            let mut out = std::io::Cursor::new(Vec::new());
            img.write_to(&mut out, image::ImageFormat::Jpeg).map(|_| out.into_inner())
        })
        .collect::<std::result::Result<_, _>>()?;
    for t in 0..2 {
        let keys: Vec<String> = (0..n / 2).map(|i| format!("{:09}", t * n + i)).collect();
        let samples: Vec<(&str, Option<&str>, &[u8])> = keys.iter().enumerate().map(|(i, k)| (k.as_str(), Some("a truck ahead turns left"), jpegs[i % 8].as_slice())).collect();
        crate::data::image_captions::write_webdataset_tar(&cc.join(format!("{t:05}.tar")), &samples)?;
    }
    let job = CaptionShardsJob { input: cc, split: crate::data::image_captions::DEFAULT_SPLIT.into(), like, out: dir.join("captions"), max_caption_tokens: 64, records_per_shard: 4096, replace: true };
    let t0 = Instant::now();
    let stats = build_caption_shards(&job)?;
    let dt = t0.elapsed().as_secs_f64();
    emit("data.caption_shards", device, json!({"images": stats.records, "source": [384, 512], "resolution": [256, 448], "codes": nc, "codec": "patch", "threads": rayon::current_num_threads(), "images_per_s": stats.records as f64 / dt}));
    let layout = layout_for(tok, 1 << bits)?;
    let ds = Arc::new(ShardDataset::open(&job.out, true)?);
    loader_rate("data.loader.caption", device, &ds, move |r| {
        let codes: Vec<u32> = r["codes"].ints()?.iter().map(|&c| c as u32).collect();
        build_caption_sample(&layout, &codes, &unpad_caption(r["caption"].ints()?)).map(|s| s.len())
    })
}

/// Samples per second of a stream's loader (batch 8, 4 prefetched) building its samples.
fn loader_rate(bench: &str, device: &str, ds: &Arc<ShardDataset>, build: impl Fn(&Record) -> Result<usize> + Send + Sync + 'static) -> Result<()> {
    let batch = 8usize;
    let spec = LoaderSpec { len: ds.len(), seed: 0, shuffle: true, batch, rank: 0, world: 1, prefetch: 4 };
    let d = Arc::clone(ds);
    let mut loader = Loader::new(spec, Arc::new(move |i, _| build(&d.get(i)?)))?;
    let steps = 200;
    let t0 = Instant::now();
    let mut tokens = 0usize;
    for _ in 0..steps {
        tokens += loader.next_batch()?.iter().sum::<usize>();
    }
    let dt = t0.elapsed().as_secs_f64();
    emit(bench, device, json!({"batch": batch, "prefetch": 4, "records": ds.len(), "samples_per_s": (steps * batch) as f64 / dt, "tokens_per_s": tokens as f64 / dt}));
    Ok(())
}
