//! `pwm ckpt inspect DIR`: what a checkpoint holds, after verifying every file.

use crate::checkpoint::{verify, CheckpointStore};
use anyhow::{bail, Result};
use std::path::Path;

/// Inspects a checkpoint directory, or the newest checkpoint of a run directory.
pub fn inspect(dir: &Path, json: bool) -> Result<()> {
    let dir = if dir.join(crate::file_names::MANIFEST).exists() {
        dir.to_path_buf()
    } else {
        let store = CheckpointStore::new(dir, 2);
        match store.list()?.first() {
            Some((_, d)) => d.clone(),
            None if dir.join(crate::file_names::CHECKPOINTS_DIR).exists() || dir.exists() => bail!("{} holds no committed checkpoint (no manifest.json)", dir.display()),
            None => bail!("{} does not exist", dir.display()),
        }
    };
    let m = verify(&dir)?;
    super::emit(&render(&dir, &m, json)?)
}

/// The report of a verified checkpoint: pretty JSON, or the human listing.
fn render(dir: &Path, m: &crate::checkpoint::Manifest, json: bool) -> Result<String> {
    use std::fmt::Write;
    if json {
        let mut v = serde_json::to_value(m)?;
        v["dir"] = dir.display().to_string().into();
        return Ok(serde_json::to_string_pretty(&v)? + "\n");
    }
    let mut o = String::new();
    writeln!(o, "checkpoint   {}", dir.display())?;
    writeln!(o, "step         {}", m.step)?;
    writeln!(o, "world size   {}", m.world_size)?;
    writeln!(o, "code         {}", m.code_version)?;
    writeln!(o, "trainer      {}", m.trainer)?;
    for (i, r) in m.ranks.iter().enumerate() {
        writeln!(o, "rank {i:<7} {r}")?;
    }
    writeln!(o, "files (all checksums verified):")?;
    for (name, f) in &m.files {
        writeln!(o, "  {name:<32} {:>12} bytes  crc32c {:08x}  rank {}", f.bytes, f.crc32c, f.rank)?;
    }
    let total: i64 = m.tensors.values().map(|t| t.shape.iter().product::<i64>()).sum();
    writeln!(o, "tensors ({}, {total} elements):", m.tensors.len())?;
    for (name, t) in &m.tensors {
        let range = t.flat_range.map(|r| format!("  flat [{}, {})", r[0], r[1])).unwrap_or_default();
        writeln!(o, "  {name:<48} {:<9} {:?} in {}{range}", t.dtype, t.shape, t.file)?;
    }
    Ok(o)
}
