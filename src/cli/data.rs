//! `pwm data synth`: the synthetic driving world written to disk in one of its layouts.
//! `pwm data scenes`: the planning scenes a dataset reader builds, as JSON lines.
//! `pwm data text` / `pwm data captions`: the language corpora of pretraining → token shards.

use crate::world::{write_dataset, Format, SynthConfig};
use anyhow::{anyhow, Context, Result};
use std::path::Path;

/// Reads an optional SynthConfig TOML, applies `--set` overrides and the command-line scene
/// count and seed, and writes the dataset.
pub fn synth(out: &Path, scenes: usize, seed: u64, format: &str, config: Option<&Path>, sets: &[String]) -> Result<()> {
    let format: Format = format.parse()?;
    let (mut table, name) = match config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
            (toml::from_str::<toml::Table>(&text).map_err(|e| anyhow!("{}: {e}", p.display()))?, p.display().to_string())
        }
        None => (toml::Table::new(), "--set".to_string()),
    };
    for s in sets {
        crate::config::apply_override(&mut table, s).with_context(|| format!("--set {s}"))?;
    }
    table.insert("scenes".into(), toml::Value::Integer(scenes as i64));
    table.insert("seed".into(), toml::Value::Integer(seed as i64));
    let cfg: SynthConfig = serde_path_to_error::deserialize(toml::Value::Table(table))
        .map_err(|e| anyhow!("synthetic-world config {name}: key `{}`: {}", e.path(), e.inner()))?;
    let summary = write_dataset(out, &cfg, format)?;
    println!("{}", serde_json::to_string(&summary).unwrap_or_else(|_| format!("{summary:?}")));
    Ok(())
}

/// Prints every scene of a dataset split as one JSON line on stdout, and a summary on stderr.
pub fn scenes(format: &str, root: &Path, split: &str, filter: Option<&Path>, metric_cache: Option<&Path>) -> Result<()> {
    use std::io::Write;
    if format != "navsim" {
        anyhow::bail!("`pwm data scenes --format {format}`: unknown format (expected navsim)");
    }
    let cfg = crate::data::navsim::NavsimConfig {
        root: root.to_path_buf(),
        split: split.to_string(),
        scene_filter: filter.map(Path::to_path_buf).unwrap_or_default(),
        metric_cache: metric_cache.map(Path::to_path_buf).unwrap_or_default(),
        ..Default::default()
    };
    let ds = crate::data::navsim::NavsimDataset::load(&cfg)?;
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for s in &ds.scenes {
        serde_json::to_writer(&mut out, s)?;
        out.write_all(b"\n")?;
    }
    out.flush()?;
    eprintln!("{} scenes from {} logs ({} skipped for missing CAM_F0 images)", ds.scenes.len(), ds.logs, ds.missing_images);
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct TextArgs {
    /// A corpus file (.parquet, .jsonl, .jsonl.zst) or a directory searched for them.
    #[arg(long)]
    pub input: std::path::PathBuf,
    /// The text tokenizer (`tokenizer.json`; Phi-1.5's for real runs, the one of the video
    /// shards pretraining pairs these with).
    #[arg(long)]
    pub tokenizer: std::path::PathBuf,
    #[arg(long)]
    pub out: std::path::PathBuf,
    /// Tokens per packed sequence.
    #[arg(long, default_value_t = 2048)]
    pub seq_len: usize,
    /// Parquet column / JSON key holding the documents.
    #[arg(long, default_value = "text")]
    pub field: String,
    #[arg(long, default_value_t = 4096)]
    pub records_per_shard: usize,
    /// Replace the shards of another dataset found in --out.
    #[arg(long)]
    pub replace: bool,
}

/// `pwm data text`: prints the counts as one JSON line.
pub fn text(a: &TextArgs) -> Result<()> {
    let job = crate::tokenize::text_corpus::TextShardsJob {
        input: a.input.clone(),
        field: a.field.clone(),
        tokenizer: a.tokenizer.clone(),
        out: a.out.clone(),
        seq_len: a.seq_len,
        records_per_shard: a.records_per_shard,
        replace: a.replace,
    };
    let stats = crate::tokenize::text_corpus::build_text_shards(&job)?;
    super::emit(&format!("{}\n", serde_json::to_string(&stats)?))
}

#[derive(clap::Args, Debug)]
pub struct CaptionArgs {
    /// A webdataset .tar, a directory of them, a folder with captions.jsonl / metadata.jsonl, or
    /// a Hugging Face `save_to_disk` folder (Dataset or DatasetDict).
    #[arg(long)]
    pub input: std::path::PathBuf,
    /// The split of a Hugging Face DatasetDict to read (other layouts have no splits).
    #[arg(long, default_value = crate::data::image_captions::DEFAULT_SPLIT)]
    pub split: String,
    /// The video shards (from `pwm tokenize`) whose image codec, context resolution and text
    /// tokenizer the captions shards must share.
    #[arg(long)]
    pub like: std::path::PathBuf,
    #[arg(long)]
    pub out: std::path::PathBuf,
    /// Caption tokens kept per image (longer captions are cut, and counted).
    #[arg(long, default_value_t = 128)]
    pub max_caption_tokens: usize,
    #[arg(long, default_value_t = 4096)]
    pub records_per_shard: usize,
    #[arg(long)]
    pub replace: bool,
}

/// `pwm data captions`: prints the counts as one JSON line.
pub fn captions(a: &CaptionArgs) -> Result<()> {
    let job = crate::tokenize::caption_corpus::CaptionShardsJob {
        input: a.input.clone(),
        split: a.split.clone(),
        like: a.like.clone(),
        out: a.out.clone(),
        max_caption_tokens: a.max_caption_tokens,
        records_per_shard: a.records_per_shard,
        replace: a.replace,
    };
    let stats = crate::tokenize::caption_corpus::build_caption_shards(&job)?;
    super::emit(&format!("{}\n", serde_json::to_string(&stats)?))
}
