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
    if json {
        let mut v = serde_json::to_value(&m)?;
        v["dir"] = dir.display().to_string().into();
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("checkpoint   {}", dir.display());
    println!("step         {}", m.step);
    println!("world size   {}", m.world_size);
    println!("code         {}", m.code_version);
    println!("trainer      {}", m.trainer);
    for (i, r) in m.ranks.iter().enumerate() {
        println!("rank {i:<7} {r}");
    }
    println!("files (all checksums verified):");
    for (name, f) in &m.files {
        println!("  {name:<32} {:>12} bytes  crc32c {:08x}  rank {}", f.bytes, f.crc32c, f.rank);
    }
    let total: i64 = m.tensors.values().map(|t| t.shape.iter().product::<i64>()).sum();
    println!("tensors ({}, {total} elements):", m.tensors.len());
    for (name, t) in &m.tensors {
        let range = t.flat_range.map(|r| format!("  flat [{}, {})", r[0], r[1])).unwrap_or_default();
        println!("  {name:<48} {:<9} {:?} in {}{range}", t.dtype, t.shape, t.file);
    }
    Ok(())
}
