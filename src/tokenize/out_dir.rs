//! The output directory of `pwm tokenize`: refused when it holds shards of another dataset
//! (unless `data.replace = true`), and rid of the shards the new index no longer lists.
//!
//! Shards themselves are written to temporary names and renamed (`io::safetensors::save`), so
//! a run that has the old ones memory-mapped keeps reading its unchanged files.

use crate::data::shards::{FieldSpec, ShardIndex, INDEX};
use anyhow::{bail, Result};
use std::path::Path;
use tracing::info;

/// Meta keys that do not make a dataset another one (`stats`: what reading a corpus counted).
const INCIDENTAL_META: [&str; 2] = ["code_version", "stats"];

fn is_shard_file(name: &str) -> bool {
    name.starts_with("shard-") && name.ends_with(".safetensors")
}

/// What differs between the dataset already in `out` and the one about to be written, if any.
fn dataset_difference(old: &ShardIndex, kind: &str, fields: &[FieldSpec], meta: &serde_json::Value) -> Option<String> {
    if old.kind != kind {
        return Some(format!("records of kind `{}`, not `{kind}`", old.kind));
    }
    if old.fields != fields {
        return Some("other fields or per-record shapes".into());
    }
    let empty = serde_json::Map::new();
    let (a, b) = (old.meta.as_object().unwrap_or(&empty), meta.as_object().unwrap_or(&empty));
    let keys = a.keys().chain(b.keys().filter(|k| !a.contains_key(*k)));
    for k in keys.filter(|k| !INCIDENTAL_META.contains(&k.as_str())) {
        if a.get(k) != b.get(k) {
            return Some(format!("another `{k}` in its meta"));
        }
    }
    None
}

/// Refuses to write into `out` when it holds shards of another dataset, unless `replace`.
pub fn check_out_dir(out: &Path, kind: &str, fields: &[FieldSpec], meta: &serde_json::Value, replace: bool, file: &str) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(out) else { return Ok(()) };
    let has_shards = entries.flatten().any(|e| is_shard_file(&e.file_name().to_string_lossy()));
    let index_path = out.join(INDEX);
    if !has_shards && !index_path.exists() {
        return Ok(());
    }
    let why = match std::fs::read(&index_path).ok().and_then(|t| serde_json::from_slice::<ShardIndex>(&t).ok()) {
        None => Some(format!("shard files without a readable {INDEX}")),
        Some(old) => dataset_difference(&old, kind, fields, meta),
    };
    match why {
        None => Ok(()),
        Some(why) if replace => {
            info!("replacing the shards in {} ({why}; data.replace = true)", out.display());
            Ok(())
        }
        Some(why) => bail!(
            "config {file}: key `data.out`: {} already holds shards of another dataset ({why}); set data.replace = true to replace them, or choose another data.out",
            out.display()
        ),
    }
}

/// The folder inside `data.out` that a tokenize job writes its shards to before they replace
/// the dataset there ([`commit_staged`]).
pub const STAGING: &str = ".incoming";

/// Moves the finished shards and index of `staging` into `out` (shards first, the index last, so
/// the old index never lists a shard of the new dataset before the new index does), removes the
/// shards the new index does not list, then the staging folder.
pub fn commit_staged(staging: &Path, out: &Path, index: &ShardIndex) -> Result<()> {
    let mv = |name: &str| -> Result<()> {
        let (from, to) = (staging.join(name), out.join(name));
        std::fs::rename(&from, &to).map_err(|e| anyhow::anyhow!("cannot move {} to {}: {e}", from.display(), to.display()))
    };
    for s in &index.shards {
        mv(&s.file)?;
    }
    mv(INDEX)?;
    crate::io::durable::sync_dir(out)?;
    remove_unlisted_shards(out, index)?;
    std::fs::remove_dir_all(staging).map_err(|e| anyhow::anyhow!("cannot remove {}: {e}", staging.display()))
}

/// Removes the `shard-*.safetensors` files of `out` that `index` does not list (left by an
/// earlier, larger dataset).
pub fn remove_unlisted_shards(out: &Path, index: &ShardIndex) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(out) else { return Ok(()) };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if is_shard_file(&name) && !index.shards.iter().any(|s| s.file == name) {
            std::fs::remove_file(e.path()).map_err(|err| anyhow::anyhow!("cannot remove the stale shard {}: {err}", e.path().display()))?;
            info!("removed {}, which the new index no longer lists", e.path().display());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::shards::{FieldType, Record, ShardDataset, ShardWriter, Value};

    fn fields(codes: i64) -> Vec<FieldSpec> {
        vec![FieldSpec { name: "context".into(), dtype: FieldType::I16, shape: vec![2, codes] }]
    }

    fn write(out: &Path, codes: i64, records: i64, per_shard: usize, value: i64) -> ShardIndex {
        let meta = serde_json::json!({"context_tokens": codes, "code_version": format!("v{value}")});
        let mut w = ShardWriter::create(out, "video_clips", fields(codes), meta, per_shard).unwrap();
        for _ in 0..records {
            w.push(Record::from([("context".into(), Value::Int(vec![value; 2 * codes as usize]))])).unwrap();
        }
        let index = w.finish().unwrap();
        remove_unlisted_shards(out, &index).unwrap();
        index
    }

    #[test]
    fn another_dataset_is_refused_unless_replaced_and_stale_shards_go() {
        let d = tempfile::tempdir().unwrap();
        write(d.path(), 28, 6, 2, 1);
        assert!(d.path().join("shard-00002.safetensors").exists());
        let meta = |codes: i64| serde_json::json!({"context_tokens": codes, "code_version": "other build"});
        // The same dataset again (another build): fine.
        check_out_dir(d.path(), "video_clips", &fields(28), &meta(28), false, "t.toml").unwrap();
        // Another dataset: refused, naming the directory and what differs.
        let e = check_out_dir(d.path(), "video_clips", &fields(56), &meta(56), false, "t.toml").unwrap_err().to_string();
        assert!(e.contains("data.out") && e.contains("another dataset") && e.contains("data.replace"), "{e}");
        check_out_dir(d.path(), "video_clips", &fields(56), &meta(56), true, "t.toml").unwrap();
        // Replaced by a smaller dataset: the shards it no longer lists are removed.
        write(d.path(), 56, 2, 2, 3);
        assert!(!d.path().join("shard-00001.safetensors").exists() && !d.path().join("shard-00002.safetensors").exists());
        assert_eq!(ShardDataset::open(d.path(), true).unwrap().len(), 2);
    }

    #[test]
    fn a_reader_keeps_its_shards_while_they_are_rewritten() {
        let d = tempfile::tempdir().unwrap();
        write(d.path(), 4, 4, 4, 1);
        let live = ShardDataset::open(d.path(), true).unwrap();
        assert_eq!(live.get(0).unwrap()["context"].ints().unwrap()[0], 1);
        // Rewritten with fewer bytes per record: an in-place rewrite would truncate the mapped
        // file under the reader (SIGBUS) or change its bytes; a rename leaves its file intact.
        write(d.path(), 2, 1, 4, 7);
        assert_eq!(live.get(3).unwrap()["context"].ints().unwrap(), &[1i64; 8][..]);
        assert_eq!(ShardDataset::open(d.path(), true).unwrap().get(0).unwrap()["context"].ints().unwrap(), &[7i64; 4][..]);
    }
}
