//! The Hugging Face `datasets` on-disk format (`Dataset.save_to_disk`), read for image–caption
//! corpora in the LLaVA conversation layout that the paper's code loads.
//!
//! A `Dataset` folder holds `state.json` (its `_data_files` list the Arrow files, each as
//! `{"filename": …}`, in row order), `dataset_info.json` (the features) and the Arrow IPC
//! *stream* files `data-0000i-of-0000n.arrow`. A `DatasetDict` folder holds `dataset_dict.json`
//! (`{"splits": [...]}`) and one `Dataset` folder per split; the split is chosen by the caller.
//! The fields read:
//! - `image`: the `Image` feature, a struct `{bytes: binary, path: string}`; `bytes` is the
//!   encoded file, or null with `path` naming a file (relative paths are taken from the split
//!   folder);
//! - `conversations`: a list of `{from, value}` structs; the caption is the `value` of the first
//!   turn `from` "gpt";
//! - `id` (optional; a string or an integer): the sample's key, else `<file stem>/<row>`.
//!
//! A column of another type, a missing `state.json` or a file that is not an Arrow stream is a
//! one-line error naming the file; rows are handed over as they are (the caller counts skips).
//! `datasets` writes uncompressed record batches, so arrow-ipc's LZ4 / zstd support is off.

use anyhow::{anyhow, bail, Context, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::{Array, RecordBatch, StructArray};
use arrow_schema::{DataType, Schema};
use std::path::{Path, PathBuf};

pub const DATASET_DICT: &str = "dataset_dict.json";
pub const STATE: &str = "state.json";
pub const INFO: &str = "dataset_info.json";

/// Whether `dir` looks like a `save_to_disk` folder (a `Dataset` or a `DatasetDict`).
pub fn is_saved_dataset(dir: &Path) -> bool {
    [DATASET_DICT, STATE, INFO].iter().any(|f| dir.join(f).is_file())
}

/// The image of a row as stored.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageCell {
    Bytes(Vec<u8>),
    /// No bytes stored: the file at this path (resolved against the split folder).
    File(PathBuf),
}

/// One row of a caption dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub key: String,
    pub image: Option<ImageCell>,
    /// The first "gpt" turn's value, if any.
    pub caption: Option<String>,
    /// `<arrow file> row <n>`, for messages.
    pub origin: String,
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow!("{}: not JSON ({e})", path.display()))
}

/// The `Dataset` folder of `split`: `dir` itself, or `dir/<split>` of a `DatasetDict`.
pub fn split_dir(dir: &Path, split: &str) -> Result<PathBuf> {
    let dict = dir.join(DATASET_DICT);
    if !dict.is_file() {
        return Ok(dir.to_path_buf());
    }
    let v = read_json(&dict)?;
    let Some(splits) = v["splits"].as_array() else { bail!("{}: no `splits` list", dict.display()) };
    let names: Vec<&str> = splits.iter().filter_map(|s| s.as_str()).collect();
    if !names.contains(&split) {
        bail!("{}: no split `{split}` (the splits are {}); choose one with --split", dict.display(), names.join(", "));
    }
    Ok(dir.join(split))
}

/// The Arrow files of a `Dataset` folder, in `state.json`'s order.
pub fn data_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let state = dir.join(STATE);
    if !state.is_file() {
        bail!("{}: no {STATE} (a `save_to_disk` folder lists its Arrow files there)", dir.display());
    }
    let v = read_json(&state)?;
    let Some(files) = v["_data_files"].as_array() else { bail!("{}: no `_data_files` list", state.display()) };
    files
        .iter()
        .enumerate()
        .map(|(i, f)| match f["filename"].as_str() {
            Some(name) if !name.contains("..") => Ok(dir.join(name)),
            _ => Err(anyhow!("{}: `_data_files[{i}]` has no plain `filename` inside the folder: {f}", state.display())),
        })
        .collect()
}

/// Checks the columns this reader uses have the types `datasets` gives them.
fn check_schema(file: &Path, schema: &Schema) -> Result<()> {
    let wrong = |col: &str, got: &DataType, want: &str| anyhow!("{}: column `{col}` is {got}, expected {want}", file.display());
    let image = schema.field_with_name("image").map_err(|_| anyhow!("{}: no `image` column", file.display()))?;
    let want_image = "struct<bytes: binary, path: string> (the datasets Image feature)";
    match image.data_type() {
        DataType::Struct(fields) => {
            let ty = |n: &str| fields.iter().find(|f| f.name() == n).map(|f| f.data_type().clone());
            if !matches!(ty("bytes"), Some(DataType::Binary | DataType::LargeBinary)) || !matches!(ty("path"), Some(DataType::Utf8 | DataType::LargeUtf8)) {
                return Err(wrong("image", image.data_type(), want_image));
            }
        }
        other => return Err(wrong("image", other, want_image)),
    }
    let conv = schema.field_with_name("conversations").map_err(|_| anyhow!("{}: no `conversations` column (LLaVA-style turns)", file.display()))?;
    let want_conv = "list<struct<from: string, value: string>>";
    let turn = match conv.data_type() {
        DataType::List(item) | DataType::LargeList(item) => item.data_type().clone(),
        other => return Err(wrong("conversations", other, want_conv)),
    };
    let DataType::Struct(fields) = &turn else { return Err(wrong("conversations", conv.data_type(), want_conv)) };
    for n in ["from", "value"] {
        if !fields.iter().any(|f| f.name() == n && matches!(f.data_type(), DataType::Utf8 | DataType::LargeUtf8)) {
            return Err(wrong("conversations", conv.data_type(), want_conv));
        }
    }
    if let Ok(id) = schema.field_with_name("id") {
        if !matches!(id.data_type(), DataType::Utf8 | DataType::LargeUtf8 | DataType::Int64) {
            return Err(wrong("id", id.data_type(), "string or int64"));
        }
    }
    Ok(())
}

/// Row `i` of a string array (`Utf8` or `LargeUtf8`, as checked), `None` when null.
fn string_at(a: &dyn Array, i: usize) -> Option<String> {
    if a.is_null(i) {
        return None;
    }
    a.as_string_opt::<i32>().map(|s| s.value(i).to_string()).or_else(|| a.as_string_opt::<i64>().map(|s| s.value(i).to_string()))
}

fn image_at(image: &StructArray, i: usize, folder: &Path) -> Option<ImageCell> {
    if image.is_null(i) {
        return None;
    }
    let bytes = image.column_by_name("bytes")?;
    if !bytes.is_null(i) {
        let b = bytes.as_binary_opt::<i32>().map(|b| b.value(i).to_vec()).or_else(|| bytes.as_binary_opt::<i64>().map(|b| b.value(i).to_vec()));
        return b.map(ImageCell::Bytes);
    }
    string_at(image.column_by_name("path")?.as_ref(), i).filter(|p| !p.is_empty()).map(|p| ImageCell::File(folder.join(p)))
}

/// The first "gpt" turn's value of row `i`.
fn caption_at(conv: &dyn Array, i: usize) -> Option<String> {
    if conv.is_null(i) {
        return None;
    }
    let turns = conv.as_list_opt::<i32>().map(|l| l.value(i)).or_else(|| conv.as_list_opt::<i64>().map(|l| l.value(i)))?;
    let turns = turns.as_struct_opt()?;
    let (from, value) = (turns.column_by_name("from")?, turns.column_by_name("value")?);
    (0..turns.len()).find(|&t| string_at(from.as_ref(), t).as_deref() == Some("gpt")).and_then(|t| string_at(value.as_ref(), t))
}

fn rows_of(batch: &RecordBatch, first: usize, file: &Path, folder: &Path, each: &mut dyn FnMut(Row) -> Result<()>) -> Result<()> {
    let image = batch.column_by_name("image").and_then(|c| c.as_struct_opt()).expect("checked schema");
    let conv = batch.column_by_name("conversations").expect("checked schema");
    let id = batch.column_by_name("id");
    let stem = file.file_stem().unwrap_or_default().to_string_lossy();
    for i in 0..batch.num_rows() {
        let row = first + i;
        let key = id.and_then(|c| string_at(c.as_ref(), i).or_else(|| c.as_primitive_opt::<Int64Type>().filter(|a| !a.is_null(i)).map(|a| a.value(i).to_string())));
        each(Row {
            key: key.unwrap_or_else(|| format!("{stem}/{row}")),
            image: image_at(image, i, folder),
            caption: caption_at(conv.as_ref(), i),
            origin: format!("{} row {row}", file.display()),
        })?;
    }
    Ok(())
}

/// Calls `each` with every row of split `split` of the `save_to_disk` folder `dir`, in order;
/// returns the number of Arrow files read.
pub fn for_each_row(dir: &Path, split: &str, mut each: impl FnMut(Row) -> Result<()>) -> Result<u64> {
    let folder = split_dir(dir, split)?;
    let files = data_files(&folder)?;
    for file in &files {
        let f = std::fs::File::open(file).with_context(|| format!("cannot open {}", file.display()))?;
        let reader = arrow_ipc::reader::StreamReader::try_new(std::io::BufReader::new(f), None).map_err(|e| anyhow!("{}: not an Arrow IPC stream ({e})", file.display()))?;
        check_schema(file, &reader.schema())?;
        let mut first = 0;
        for batch in reader {
            let batch = batch.map_err(|e| anyhow!("{}: record batch after row {first}: {e}", file.display()))?;
            rows_of(&batch, first, file, &folder, &mut each)?;
            first += batch.num_rows();
        }
    }
    Ok(files.len() as u64)
}
