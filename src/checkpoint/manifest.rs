//! The manifest: the one file that makes a directory a checkpoint.
//!
//! It maps every tensor to its file, dtype and shape (and, for optimizer shards, its range of the
//! flat buffer, so a checkpoint saved with N ranks loads with M), records every file's size and
//! CRC32C, and carries the trainer state, each rank's own state, the resolved config and the
//! code version.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

pub const FORMAT: &str = "pwm-checkpoint";
pub const VERSION: u32 = 1;
pub use crate::file_names::MANIFEST;

/// One file of the checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FileEntry {
    pub bytes: u64,
    pub crc32c: u32,
    /// Rank that wrote it.
    pub rank: usize,
}

/// One tensor of the checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TensorEntry {
    pub file: String,
    pub dtype: String,
    pub shape: Vec<i64>,
    /// For a shard of a flat buffer: the `[start, end)` range of the whole buffer it holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flat_range: Option<[i64; 2]>,
}

/// What one rank wrote and the state only it knows (data position, RNG).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RankRecord {
    pub rank: usize,
    pub files: BTreeMap<String, FileEntry>,
    /// Tensor name → entry; names are unique across ranks (shards carry the rank in the name).
    pub tensors: BTreeMap<String, TensorEntry>,
    pub state: serde_json::Value,
}

/// The manifest of a committed checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub step: u64,
    pub world_size: usize,
    /// `git describe` of the code that wrote it (or the crate version outside a git checkout).
    pub code_version: String,
    /// Seconds since the Unix epoch.
    pub created_unix: f64,
    /// Trainer state shared by all ranks: counters, loss scaler, task-mix cursor, ….
    pub trainer: serde_json::Value,
    /// The resolved config of the run, as TOML text.
    pub config: String,
    pub files: BTreeMap<String, FileEntry>,
    pub tensors: BTreeMap<String, TensorEntry>,
    /// Per-rank state, in rank order.
    pub ranks: Vec<serde_json::Value>,
    /// CRC32C of the manifest itself: of its compact JSON with this field left out. An edited
    /// step, cursor or file checksum no longer matches it. Absent only in manifests written
    /// before pwm sealed them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub manifest_crc32c: Option<u32>,
}

impl Manifest {
    /// CRC32C of the manifest without its own checksum.
    fn own_crc32c(&self) -> u32 {
        let unsealed = Manifest { manifest_crc32c: None, ..self.clone() };
        crc32c::crc32c(&serde_json::to_vec(&unsealed).expect("a manifest always serialises"))
    }

    /// Records the manifest's own checksum (the last thing before it is written).
    pub fn seal(&mut self) {
        self.manifest_crc32c = Some(self.own_crc32c());
    }

    /// Checks the manifest's own checksum; `Ok(false)` for a manifest from before the seal.
    pub fn check_seal(&self) -> Result<bool> {
        let Some(recorded) = self.manifest_crc32c else { return Ok(false) };
        let actual = self.own_crc32c();
        if actual != recorded {
            bail!("manifest was changed after it was written: CRC32C {actual:08x}, it records {recorded:08x}");
        }
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest() -> Manifest {
        Manifest {
            format: FORMAT.into(),
            version: VERSION,
            step: 12,
            world_size: 1,
            code_version: "test".into(),
            created_unix: 1_767_000_000.123_456_7,
            trainer: serde_json::json!({"step": 12, "scaler": {"scale": 0.1 + 0.2}}),
            config: "[run]\n".into(),
            files: BTreeMap::new(),
            tensors: BTreeMap::new(),
            ranks: vec![serde_json::json!({"stream": {"cursor": 96}})],
            manifest_crc32c: None,
        }
    }

    #[test]
    fn a_sealed_manifest_survives_the_round_trip_and_an_edit_does_not() {
        let mut m = manifest();
        m.seal();
        let text = serde_json::to_string_pretty(&m).unwrap();
        let back: Manifest = serde_json::from_str(&text).unwrap();
        assert!(back.check_seal().unwrap(), "float fields must round-trip exactly");
        let edited: Manifest = serde_json::from_str(&text.replace("\"cursor\": 96", "\"cursor\": 97")).unwrap();
        assert!(edited.check_seal().unwrap_err().to_string().contains("changed"));
        assert!(!manifest().check_seal().unwrap(), "an unsealed manifest is reported as such");
    }
}
