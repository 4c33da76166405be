//! The manifest: the one file that makes a directory a checkpoint.
//!
//! It maps every tensor to its file, dtype and shape (and, for optimizer shards, its range of the
//! flat buffer, so a checkpoint saved with N ranks loads with M), records every file's size and
//! CRC32C, and carries the trainer state, each rank's own state, the resolved config and the
//! code version.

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
}
