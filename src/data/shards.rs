//! Pre-tokenised shards: what `pwm tokenize` writes and the pretraining / fine-tuning loaders
//! read by memory mapping.
//!
//! A shard dataset is a directory:
//! - `index.json`: format + version, the dataset kind, free-form metadata (the vocabulary
//!   layout, code counts per frame, source), the field specs (name, dtype, per-record shape),
//!   and per shard its file, record count, size and CRC32C;
//! - `shard-00000.safetensors`, …: one tensor per numeric field with a leading record axis;
//!   text fields as `<name>.bytes` (u8, all records concatenated) and `<name>.offsets`
//!   (i64, records + 1).
//!
//! Shards are checksummed when opened; a mismatch names the file. Reading a record slices the
//! mapping, without copying whole tensors.

use crate::io::durable;
use crate::io::safetensors::{self as st, SafetensorsFile};
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use tch::{Kind, Tensor};

pub const FORMAT: &str = "pwm-shards";
pub const VERSION: u32 = 1;
pub use crate::file_names::SHARD_INDEX as INDEX;

/// Storage type of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FieldType {
    I16,
    I32,
    I64,
    F32,
    Text,
}

/// A field: name, type and the shape of one record's value (empty for text).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldSpec {
    pub name: String,
    pub dtype: FieldType,
    pub shape: Vec<i64>,
}

/// One value of a record.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Int(Vec<i64>),
    Float(Vec<f32>),
    Text(String),
}

impl Value {
    pub fn ints(&self) -> Result<&[i64]> {
        match self {
            Value::Int(v) => Ok(v),
            _ => bail!("expected an integer field"),
        }
    }
    pub fn floats(&self) -> Result<&[f32]> {
        match self {
            Value::Float(v) => Ok(v),
            _ => bail!("expected a float field"),
        }
    }
    pub fn text(&self) -> Result<&str> {
        match self {
            Value::Text(v) => Ok(v),
            _ => bail!("expected a text field"),
        }
    }
}

/// A record: field name → value.
pub type Record = BTreeMap<String, Value>;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    pub file: String,
    pub records: u64,
    pub bytes: u64,
    pub crc32c: u32,
}

/// `index.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardIndex {
    pub format: String,
    pub version: u32,
    /// What the records are (`video_clips`, `captions`, `text`, `planning`, …).
    pub kind: String,
    pub fields: Vec<FieldSpec>,
    /// Vocabulary layout, code counts, source dataset, tokenizer checkpoint, ….
    pub meta: serde_json::Value,
    pub shards: Vec<ShardEntry>,
}

/// Writes records into shards of at most `records_per_shard`.
pub struct ShardWriter {
    dir: PathBuf,
    index: ShardIndex,
    records_per_shard: usize,
    pending: Vec<Record>,
}

impl ShardWriter {
    pub fn create(dir: &Path, kind: &str, fields: Vec<FieldSpec>, meta: serde_json::Value, records_per_shard: usize) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let index = ShardIndex { format: FORMAT.into(), version: VERSION, kind: kind.into(), fields, meta, shards: vec![] };
        Ok(Self { dir: dir.to_path_buf(), index, records_per_shard: records_per_shard.max(1), pending: vec![] })
    }

    /// Adds a record; every field of the spec must be present with the declared shape.
    pub fn push(&mut self, record: Record) -> Result<()> {
        for f in &self.index.fields {
            let v = record.get(&f.name).ok_or_else(|| anyhow!("record has no field `{}`", f.name))?;
            let want: i64 = f.shape.iter().product();
            let ok = match (f.dtype, v) {
                (FieldType::Text, Value::Text(_)) => true,
                (FieldType::F32, Value::Float(x)) => x.len() as i64 == want,
                (FieldType::I16 | FieldType::I32 | FieldType::I64, Value::Int(x)) => x.len() as i64 == want,
                _ => false,
            };
            if !ok {
                bail!("field `{}`: value does not match {:?} of shape {:?}", f.name, f.dtype, f.shape);
            }
        }
        self.pending.push(record);
        if self.pending.len() >= self.records_per_shard {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let n = self.pending.len() as i64;
        let mut tensors = Vec::new();
        for f in &self.index.fields {
            let mut shape = vec![n];
            shape.extend(&f.shape);
            match f.dtype {
                FieldType::Text => {
                    let mut bytes = Vec::new();
                    let mut offsets = vec![0i64];
                    for r in &self.pending {
                        bytes.extend_from_slice(r[&f.name].text()?.as_bytes());
                        offsets.push(bytes.len() as i64);
                    }
                    tensors.push((format!("{}.bytes", f.name), Tensor::from_slice(&bytes)));
                    tensors.push((format!("{}.offsets", f.name), Tensor::from_slice(&offsets)));
                }
                FieldType::F32 => {
                    let all: Vec<f32> = self.pending.iter().map(|r| r[&f.name].floats().map(|v| v.to_vec())).collect::<Result<Vec<_>>>()?.concat();
                    tensors.push((f.name.clone(), Tensor::from_slice(&all).view(shape.as_slice())));
                }
                t => {
                    let all: Vec<i64> = self.pending.iter().map(|r| r[&f.name].ints().map(|v| v.to_vec())).collect::<Result<Vec<_>>>()?.concat();
                    let kind = match t {
                        FieldType::I16 => Kind::Int16,
                        FieldType::I32 => Kind::Int,
                        _ => Kind::Int64,
                    };
                    tensors.push((f.name.clone(), Tensor::from_slice(&all).view(shape.as_slice()).to_kind(kind)));
                }
            }
        }
        let file = format!("shard-{:05}.safetensors", self.index.shards.len());
        let path = self.dir.join(&file);
        st::save(&path, &tensors, Some([("format".to_string(), FORMAT.to_string())].into()))?;
        let (crc32c, bytes) = durable::crc32c_file(&path)?;
        self.index.shards.push(ShardEntry { file, records: n as u64, bytes, crc32c });
        self.pending.clear();
        Ok(())
    }

    /// The index `meta`, for what is known only once every record is in (counts, skips).
    pub fn meta_mut(&mut self) -> &mut serde_json::Value {
        &mut self.index.meta
    }

    /// Writes the last shard and the index (atomically); returns the index.
    pub fn finish(mut self) -> Result<ShardIndex> {
        self.flush()?;
        durable::write_atomic(&self.dir.join(INDEX), &serde_json::to_vec_pretty(&self.index)?)?;
        Ok(self.index)
    }
}

/// A read-only shard dataset.
pub struct ShardDataset {
    pub dir: PathBuf,
    pub index: ShardIndex,
    /// First record of each shard, plus the total at the end.
    starts: Vec<u64>,
    files: Vec<OnceLock<std::result::Result<SafetensorsFile, String>>>,
    verify: bool,
}

impl ShardDataset {
    /// Opens `dir`; with `verify` every shard's CRC32C is checked when it is first read.
    pub fn open(dir: &Path, verify: bool) -> Result<Self> {
        let ipath = dir.join(INDEX);
        let text = std::fs::read(&ipath).with_context(|| format!("{} is not a shard dataset (cannot read {INDEX})", dir.display()))?;
        let index: ShardIndex = serde_json::from_slice(&text).map_err(|e| anyhow!("{}: {e}", ipath.display()))?;
        if index.format != FORMAT || index.version != VERSION {
            bail!("{}: format {} v{}, expected {FORMAT} v{VERSION}", ipath.display(), index.format, index.version);
        }
        let mut starts = vec![0];
        for s in &index.shards {
            starts.push(starts.last().unwrap() + s.records);
        }
        let files = index.shards.iter().map(|_| OnceLock::new()).collect();
        let me = Self { dir: dir.to_path_buf(), index, starts, files, verify };
        me.check_files()?;
        Ok(me)
    }

    /// Checks at open, before any record is read, that every shard of the index is there with
    /// its recorded size and holds each field with the declared dtype and shape (the checksum
    /// itself is verified when a shard is first read).
    fn check_files(&self) -> Result<()> {
        for entry in &self.index.shards {
            let path = self.dir.join(&entry.file);
            let meta = std::fs::metadata(&path).with_context(|| format!("shard {} listed in {} is missing", path.display(), self.dir.join(INDEX).display()))?;
            if meta.len() != entry.bytes {
                bail!("shard {} is {} bytes, {INDEX} says {} (truncated or replaced)", path.display(), meta.len(), entry.bytes);
            }
            check_layout(&SafetensorsFile::open(&path)?, &path, entry.records, &self.index.fields)?;
        }
        Ok(())
    }

    pub fn len(&self) -> u64 {
        *self.starts.last().unwrap()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn shard(&self, s: usize) -> Result<&SafetensorsFile> {
        let entry = &self.index.shards[s];
        let cell = self.files[s].get_or_init(|| {
            let path = self.dir.join(&entry.file);
            let check = || -> Result<SafetensorsFile> {
                if self.verify {
                    let (crc, bytes) = durable::crc32c_file(&path)?;
                    if bytes != entry.bytes || crc != entry.crc32c {
                        bail!("shard {} fails its checksum ({bytes} bytes, crc32c {crc:08x}; index says {} bytes, {:08x})", path.display(), entry.bytes, entry.crc32c);
                    }
                }
                let file = SafetensorsFile::open(&path)?;
                check_layout(&file, &path, entry.records, &self.index.fields)?;
                Ok(file)
            };
            check().map_err(|e| format!("{e:#}"))
        });
        cell.as_ref().map_err(|e| anyhow!("{e}"))
    }

    /// Where record `i` lives, for messages: `<shard file> record <local index> (record <i> of <dir>)`.
    pub fn describe_record(&self, i: u64) -> String {
        if i >= self.len() {
            return format!("{}: record {i} (out of range)", self.dir.display());
        }
        let s = self.starts.partition_point(|&st| st <= i) - 1;
        format!("shard {} record {} (record {i} of {})", self.dir.join(&self.index.shards[s].file).display(), i - self.starts[s], self.dir.display())
    }

    /// Record `i` (global index over all shards).
    pub fn get(&self, i: u64) -> Result<Record> {
        if i >= self.len() {
            bail!("{}: record {i} out of range ({} records)", self.dir.display(), self.len());
        }
        let s = self.starts.partition_point(|&st| st <= i) - 1;
        let local = (i - self.starts[s]) as usize;
        let file = self.shard(s)?;
        let ctx = || format!("{}: record {i}", self.dir.join(&self.index.shards[s].file).display());
        let mut rec = Record::new();
        for f in &self.index.fields {
            let value = match f.dtype {
                FieldType::Text => {
                    let (off, _, _) = file.raw(&format!("{}.offsets", f.name)).with_context(ctx)?;
                    let at = |k: usize| i64::from_le_bytes(off[k * 8..k * 8 + 8].try_into().expect("8 bytes")) as usize;
                    let (a, b) = (at(local), at(local + 1));
                    let (bytes, _, _) = file.raw(&format!("{}.bytes", f.name)).with_context(ctx)?;
                    let s = std::str::from_utf8(bytes.get(a..b).ok_or_else(|| anyhow!("bad text offsets")).with_context(ctx)?).with_context(ctx)?;
                    Value::Text(s.to_string())
                }
                t => {
                    let (bytes, _, _) = file.raw(&f.name).with_context(ctx)?;
                    let per: usize = f.shape.iter().product::<i64>() as usize;
                    let width = match t {
                        FieldType::I16 => 2,
                        FieldType::I32 | FieldType::F32 => 4,
                        _ => 8,
                    };
                    let chunk = bytes.get(local * per * width..(local + 1) * per * width).ok_or_else(|| anyhow!("field `{}` is short", f.name)).with_context(ctx)?;
                    match t {
                        FieldType::I16 => Value::Int(chunk.chunks_exact(2).map(|c| i16::from_le_bytes([c[0], c[1]]) as i64).collect()),
                        FieldType::I32 => Value::Int(chunk.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64).collect()),
                        FieldType::I64 => Value::Int(chunk.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()),
                        _ => Value::Float(chunk.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()),
                    }
                }
            };
            rec.insert(f.name.clone(), value);
        }
        Ok(rec)
    }
}

/// The tensors a shard of `records` records must hold for `fields`: name, kind and shape.
fn expected_tensors(fields: &[FieldSpec], records: u64) -> Vec<(String, Kind, Vec<i64>)> {
    let n = records as i64;
    let mut out = Vec::new();
    for f in fields {
        match f.dtype {
            FieldType::Text => {
                out.push((format!("{}.offsets", f.name), Kind::Int64, vec![n + 1]));
            }
            t => {
                let kind = match t {
                    FieldType::I16 => Kind::Int16,
                    FieldType::I32 => Kind::Int,
                    FieldType::I64 => Kind::Int64,
                    _ => Kind::Float,
                };
                out.push((f.name.clone(), kind, [vec![n], f.shape.clone()].concat()));
            }
        }
    }
    out
}

/// Refuses a shard whose tensors do not have the kinds and shapes `index.json` declares (a
/// shard of another dataset, with other code counts, would otherwise be read as this one).
fn check_layout(file: &SafetensorsFile, path: &Path, records: u64, fields: &[FieldSpec]) -> Result<()> {
    for (name, kind, shape) in expected_tensors(fields, records) {
        let (have_shape, have_kind) = file.info(&name)?;
        if have_kind != kind || have_shape != shape {
            bail!(
                "shard {}: tensor `{name}` is {have_kind:?} {have_shape:?}, but {INDEX} declares {kind:?} {shape:?} ({records} records); the shard belongs to another dataset or the index is stale",
                path.display()
            );
        }
    }
    for f in fields.iter().filter(|f| f.dtype == FieldType::Text) {
        let (shape, kind) = file.info(&format!("{}.bytes", f.name))?;
        if kind != Kind::Uint8 || shape.len() != 1 {
            bail!("shard {}: tensor `{}.bytes` is {kind:?} {shape:?}, expected a 1-D Uint8 tensor", path.display(), f.name);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields() -> Vec<FieldSpec> {
        vec![
            FieldSpec { name: "codes".into(), dtype: FieldType::I16, shape: vec![2, 3] },
            FieldSpec { name: "wp".into(), dtype: FieldType::F32, shape: vec![2] },
            FieldSpec { name: "caption".into(), dtype: FieldType::Text, shape: vec![] },
        ]
    }

    fn record(i: i64) -> Record {
        Record::from([
            ("codes".into(), Value::Int((0..6).map(|k| i * 100 + k).collect())),
            ("wp".into(), Value::Float(vec![i as f32, -0.5])),
            ("caption".into(), Value::Text(format!("sample {i} ünïcode"))),
        ])
    }

    #[test]
    fn round_trip_across_shards() {
        let d = tempfile::tempdir().unwrap();
        let mut w = ShardWriter::create(d.path(), "test", fields(), serde_json::json!({"codes_per_frame": 3}), 4).unwrap();
        for i in 0..10 {
            w.push(record(i)).unwrap();
        }
        let idx = w.finish().unwrap();
        assert_eq!(idx.shards.len(), 3);
        let ds = ShardDataset::open(d.path(), true).unwrap();
        assert_eq!(ds.len(), 10);
        for i in 0..10 {
            assert_eq!(ds.get(i).unwrap(), record(i as i64));
        }
        assert!(ds.get(10).is_err());
    }

    #[test]
    fn shards_of_another_layout_or_size_are_refused_at_open() {
        let write = |dir: &Path, fields: Vec<FieldSpec>, rec: &dyn Fn(i64) -> Record| {
            let mut w = ShardWriter::create(dir, "test", fields, serde_json::json!({}), 2).unwrap();
            for i in 0..4 {
                w.push(rec(i)).unwrap();
            }
            w.finish().unwrap()
        };
        let d = tempfile::tempdir().unwrap();
        write(d.path(), fields(), &record);
        // Another dataset with twice the codes per frame; its shard replaces ours, checksum and
        // size fixed up in the index as a careless copy would: the layout check still refuses.
        let other = tempfile::tempdir().unwrap();
        let mut wide = fields();
        wide[0].shape = vec![2, 6];
        write(other.path(), wide, &|i| {
            let mut r = record(i);
            r.insert("codes".into(), Value::Int((0..12).collect()));
            r
        });
        let shard = "shard-00001.safetensors";
        std::fs::copy(other.path().join(shard), d.path().join(shard)).unwrap();
        let mut index: ShardIndex = serde_json::from_slice(&std::fs::read(d.path().join(INDEX)).unwrap()).unwrap();
        let (crc32c, bytes) = durable::crc32c_file(&d.path().join(shard)).unwrap();
        (index.shards[1].crc32c, index.shards[1].bytes) = (crc32c, bytes);
        std::fs::write(d.path().join(INDEX), serde_json::to_vec(&index).unwrap()).unwrap();
        let e = ShardDataset::open(d.path(), true).err().unwrap().to_string();
        assert!(e.contains(shard) && e.contains("`codes`") && e.contains("[2, 2, 6]") && e.contains("[2, 2, 3]"), "{e}");

        // A truncated or missing shard is named at open, before the first record.
        let d = tempfile::tempdir().unwrap();
        write(d.path(), fields(), &record);
        let f = std::fs::OpenOptions::new().write(true).open(d.path().join(shard)).unwrap();
        f.set_len(100).unwrap();
        let e = ShardDataset::open(d.path(), true).err().unwrap().to_string();
        assert!(e.contains(shard) && e.contains("100 bytes"), "{e}");
        std::fs::remove_file(d.path().join(shard)).unwrap();
        let e = ShardDataset::open(d.path(), true).err().unwrap().to_string();
        assert!(e.contains(shard) && e.contains("missing"), "{e}");
    }

    #[test]
    fn checksum_mismatch_and_bad_records_are_named() {
        let d = tempfile::tempdir().unwrap();
        let mut w = ShardWriter::create(d.path(), "test", fields(), serde_json::json!({}), 100).unwrap();
        assert!(w.push(Record::new()).unwrap_err().to_string().contains("codes"));
        w.push(record(1)).unwrap();
        w.finish().unwrap();
        let shard = d.path().join("shard-00000.safetensors");
        let mut bytes = std::fs::read(&shard).unwrap();
        let n = bytes.len();
        bytes[n - 3] ^= 1;
        std::fs::write(&shard, bytes).unwrap();
        let ds = ShardDataset::open(d.path(), true).unwrap();
        let e = ds.get(0).unwrap_err().to_string();
        assert!(e.contains("shard-00000.safetensors") && e.contains("checksum"), "{e}");
    }
}
