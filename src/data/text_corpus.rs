//! Documents of a text corpus for the text language-modelling task of pretraining (FineWeb in
//! the paper): Parquet shards with a string column (`text` in FineWeb), and JSON Lines, plain
//! (`.jsonl`) or zstd-compressed (`.jsonl.zst`), one object per line with a string field.
//!
//! A corpus is one file or a directory searched recursively for those suffixes (in path order,
//! so the document order, and the token shards made from it, are reproducible). A document
//! that is null or empty is counted and skipped; anything else that is not a string, a line
//! that is not JSON, or a Parquet file without the column is a one-line error naming the file
//! and the row or line.
//!
//! Parquet is read row by row through the `parquet` crate's record reader with the one column
//! projected, so the other columns (FineWeb's `id`, `url`, `dump`, …) are never decoded.

use anyhow::{anyhow, bail, Context, Result};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::Field;
use parquet::schema::types::Type;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The file formats of a corpus, by file-name suffix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CorpusFormat {
    Parquet,
    Jsonl,
    JsonlZst,
}

impl CorpusFormat {
    /// The format of `path` by its suffix, if it is a corpus file.
    pub fn of(path: &Path) -> Option<Self> {
        let name = path.file_name()?.to_string_lossy().to_lowercase();
        if name.ends_with(".parquet") {
            Some(Self::Parquet)
        } else if name.ends_with(".jsonl") {
            Some(Self::Jsonl)
        } else if name.ends_with(".jsonl.zst") {
            Some(Self::JsonlZst)
        } else {
            None
        }
    }
}

/// What reading a corpus found, besides the documents.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct CorpusStats {
    pub files: u64,
    pub documents: u64,
    /// Documents whose field was null, missing from the line, or empty.
    pub skipped_empty: u64,
}

/// The corpus files of `input` (a file, or a directory searched recursively), sorted by path.
pub fn corpus_files(input: &Path) -> Result<Vec<PathBuf>> {
    let meta = std::fs::metadata(input).with_context(|| format!("text corpus {} does not exist", input.display()))?;
    if meta.is_file() {
        if CorpusFormat::of(input).is_none() {
            bail!("text corpus {}: expected a .parquet, .jsonl or .jsonl.zst file", input.display());
        }
        return Ok(vec![input.to_path_buf()]);
    }
    let mut out = Vec::new();
    let mut stack = vec![input.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).with_context(|| format!("cannot list {}", dir.display()))? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else if CorpusFormat::of(&p).is_some() {
                out.push(p);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        bail!("text corpus {}: no .parquet, .jsonl or .jsonl.zst file under it", input.display());
    }
    Ok(out)
}

/// Calls `each` with every non-empty document of the `field` column / key of every file of
/// `input`, in order; returns the counts.
pub fn for_each_document(input: &Path, field: &str, mut each: impl FnMut(&str) -> Result<()>) -> Result<CorpusStats> {
    let mut stats = CorpusStats::default();
    for file in corpus_files(input)? {
        stats.files += 1;
        let mut take = |doc: Option<&str>| -> Result<()> {
            match doc {
                Some(d) if !d.is_empty() => {
                    stats.documents += 1;
                    each(d)
                }
                _ => {
                    stats.skipped_empty += 1;
                    Ok(())
                }
            }
        };
        match CorpusFormat::of(&file).expect("listed by suffix") {
            CorpusFormat::Parquet => parquet_documents(&file, field, &mut take)?,
            CorpusFormat::Jsonl => {
                let f = std::fs::File::open(&file).with_context(|| format!("cannot open {}", file.display()))?;
                jsonl_documents(&file, BufReader::new(f), field, &mut take)?
            }
            CorpusFormat::JsonlZst => {
                let f = std::fs::File::open(&file).with_context(|| format!("cannot open {}", file.display()))?;
                let z = zstd::stream::read::Decoder::new(f).with_context(|| format!("{}: not a zstd stream", file.display()))?;
                jsonl_documents(&file, BufReader::new(z), field, &mut take)?
            }
        }
    }
    Ok(stats)
}

/// The documents of one JSON Lines stream (blank lines are skipped silently).
fn jsonl_documents(file: &Path, reader: impl BufRead, field: &str, take: &mut dyn FnMut(Option<&str>) -> Result<()>) -> Result<()> {
    for (n, line) in reader.lines().enumerate() {
        let at = || format!("{} line {}", file.display(), n + 1);
        let line = line.with_context(at)?;
        if line.trim().is_empty() {
            continue;
        }
        let v: serde_json::Value = serde_json::from_str(&line).map_err(|e| anyhow!("{}: not a JSON object ({e})", at()))?;
        match v.get(field) {
            None | Some(serde_json::Value::Null) => take(None)?,
            Some(serde_json::Value::String(s)) => take(Some(s.as_str()))?,
            Some(other) => bail!("{}: field `{field}` is {}, expected a string", at(), json_kind(other)),
        }
    }
    Ok(())
}

fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
        _ => "a string or null",
    }
}

/// The documents of one Parquet file's `field` column.
fn parquet_documents(file: &Path, field: &str, take: &mut dyn FnMut(Option<&str>) -> Result<()>) -> Result<()> {
    let f = std::fs::File::open(file).with_context(|| format!("cannot open {}", file.display()))?;
    let reader = SerializedFileReader::new(f).map_err(|e| anyhow!("{}: not a readable Parquet file ({e})", file.display()))?;
    let schema = reader.metadata().file_metadata().schema();
    let columns: Vec<&str> = schema.get_fields().iter().map(|t| t.name()).collect();
    let Some(column) = schema.get_fields().iter().find(|t| t.name() == field) else {
        bail!("{}: no `{field}` column (columns: {})", file.display(), columns.join(", "));
    };
    if !column.is_primitive() {
        bail!("{}: column `{field}` is a nested group, expected a string column", file.display());
    }
    let projection = Type::group_type_builder(schema.name()).with_fields(vec![Arc::clone(column)]).build().map_err(|e| anyhow!("{}: {e}", file.display()))?;
    let rows = reader.get_row_iter(Some(projection)).map_err(|e| anyhow!("{}: {e}", file.display()))?;
    for (n, row) in rows.enumerate() {
        let row = row.map_err(|e| anyhow!("{} row {n}: {e}", file.display()))?;
        let value = row.get_column_iter().next().map(|(_, v)| v);
        match value {
            None | Some(Field::Null) => take(None)?,
            Some(Field::Str(s)) => take(Some(s.as_str()))?,
            Some(Field::Bytes(b)) => take(Some(std::str::from_utf8(b.data()).map_err(|_| anyhow!("{} row {n}: column `{field}` is not UTF-8 text", file.display()))?))?,
            Some(other) => bail!("{} row {n}: column `{field}` holds {other:?}, expected a string", file.display()),
        }
    }
    Ok(())
}

/// Test and benchmark helper: writes `docs` (None = null) as a one-column Parquet file of
/// string column `column`, in row groups of `rows_per_group`, uncompressed or Snappy-compressed.
pub fn write_parquet(path: &Path, column: &str, docs: &[Option<&str>], rows_per_group: usize, snappy: bool) -> Result<()> {
    use parquet::basic::Compression;
    use parquet::data_type::{ByteArray, ByteArrayType};
    use parquet::file::properties::WriterProperties;
    use parquet::file::writer::SerializedFileWriter;
    let message = format!("message schema {{ OPTIONAL BYTE_ARRAY {column} (UTF8); }}");
    let schema = Arc::new(parquet::schema::parser::parse_message_type(&message)?);
    let props = WriterProperties::builder().set_compression(if snappy { Compression::SNAPPY } else { Compression::UNCOMPRESSED }).build();
    let f = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut writer = SerializedFileWriter::new(f, schema, Arc::new(props))?;
    for group in docs.chunks(rows_per_group.max(1)) {
        let mut rg = writer.next_row_group()?;
        let mut col = rg.next_column()?.ok_or_else(|| anyhow!("no column to write"))?;
        let values: Vec<ByteArray> = group.iter().flatten().map(|s| ByteArray::from(*s)).collect();
        let defs: Vec<i16> = group.iter().map(|d| d.is_some() as i16).collect();
        col.typed::<ByteArrayType>().write_batch(&values, Some(&defs), None)?;
        col.close()?;
        rg.close()?;
    }
    writer.close()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn collect(input: &Path) -> Result<(Vec<String>, CorpusStats)> {
        let mut docs = Vec::new();
        let stats = for_each_document(input, "text", |d| {
            docs.push(d.to_string());
            Ok(())
        })?;
        Ok((docs, stats))
    }

    #[test]
    fn parquet_jsonl_and_zst_documents_in_path_order() {
        let d = tempfile::tempdir().unwrap();
        write_parquet(&d.path().join("a.parquet"), "text", &[Some("first doc"), None, Some("ünï second"), Some("")], 2, true).unwrap();
        std::fs::create_dir(d.path().join("b")).unwrap();
        std::fs::write(d.path().join("b/c.jsonl"), "{\"text\": \"third\", \"id\": 1}\n\n{\"id\": 2}\n{\"text\": \"fourth\"}\n").unwrap();
        let z = zstd::encode_all(&b"{\"text\": \"fifth\"}\n"[..], 3).unwrap();
        std::fs::write(d.path().join("b/d.jsonl.zst"), z).unwrap();
        std::fs::write(d.path().join("README.md"), "not a corpus file").unwrap();
        let (docs, stats) = collect(d.path()).unwrap();
        assert_eq!(docs, ["first doc", "ünï second", "third", "fourth", "fifth"]);
        assert_eq!(stats, CorpusStats { files: 3, documents: 5, skipped_empty: 3 });
    }

    #[test]
    fn bad_corpora_are_one_line_errors() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("x.parquet");
        write_parquet(&p, "content", &[Some("a")], 8, false).unwrap();
        let e = collect(&p).unwrap_err().to_string();
        assert!(e.contains("x.parquet") && e.contains("no `text` column") && e.contains("content"), "{e}");
        std::fs::write(&p, b"PAR1 this is not parquet").unwrap();
        let e = collect(&p).unwrap_err().to_string();
        assert!(e.contains("x.parquet") && e.contains("not a readable Parquet"), "{e}");
        let j = d.path().join("y.jsonl");
        std::fs::write(&j, "{\"text\": \"ok\"}\n{\"text\": 3}\n").unwrap();
        let e = collect(&j).unwrap_err().to_string();
        assert!(e.contains("y.jsonl line 2") && e.contains("a number"), "{e}");
        std::fs::write(&j, "{\"text\": \"ok\"}\nnot json\n").unwrap();
        assert!(collect(&j).unwrap_err().to_string().contains("y.jsonl line 2: not a JSON object"));
        assert!(collect(&d.path().join("none")).unwrap_err().to_string().contains("does not exist"));
        let empty = tempfile::tempdir().unwrap();
        assert!(collect(empty.path()).unwrap_err().to_string().contains("no .parquet"));
        assert!(!e.contains('\n'));
    }
}
