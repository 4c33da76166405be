//! `pwm data synth`: the synthetic driving world written to disk in one of its layouts.
//! `pwm data scenes`: the planning scenes a dataset reader builds, as JSON lines.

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
pub fn scenes(format: &str, root: &Path, split: &str, filter: Option<&Path>) -> Result<()> {
    use std::io::Write;
    if format != "navsim" {
        anyhow::bail!("`pwm data scenes --format {format}`: unknown format (expected navsim)");
    }
    let cfg = crate::data::navsim::NavsimConfig {
        root: root.to_path_buf(),
        split: split.to_string(),
        scene_filter: filter.map(Path::to_path_buf).unwrap_or_default(),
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
