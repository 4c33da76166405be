//! Image–caption pairs for the captioning task of pretraining (CC12M in the paper), from three
//! layouts:
//!
//! - **webdataset** (what img2dataset writes): `*.tar` shards whose members are grouped by key,
//!   the member name up to the first dot of its file name: `{key}.jpg` (or `.jpeg`, `.png`,
//!   `.webp`), `{key}.txt` (the caption) and `{key}.json` (its metadata, whose `caption` is used
//!   when a sample has no `.txt`). img2dataset's `{shard}.parquet` and `{shard}_stats.json`
//!   beside the tars are not needed and may be absent.
//! - **folder**: images under a directory and a `captions.jsonl` (or Hugging Face imagefolder's
//!   `metadata.jsonl`) with one `{"image" | "file_name": <path relative to the folder>,
//!   "caption" | "text": <caption>}` per line.
//! - **Hugging Face `save_to_disk`** (what the paper's code loads): Arrow stream files listed by
//!   `state.json`, fields `image`, `conversations` (the first "gpt" turn is the caption), `id`;
//!   a `DatasetDict` folder is read at one split ([`super::hf_saved`]).
//!
//! A sample without an image or without a caption, or with an empty caption, is counted and
//! skipped (crawled corpora have many); a tar whose member headers are corrupt or whose data is
//! cut short, or a captions line that is not JSON, is a one-line error naming the file. Images
//! are handed over as their encoded bytes: decoding is the caller's (parallel) work.

use super::hf_saved;
use anyhow::{anyhow, bail, Context, Result};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Image suffixes of a webdataset sample.
const IMAGE_EXTENSIONS: [&str; 4] = ["jpg", "jpeg", "png", "webp"];
/// Samples skipped for their caption that are named in the log before only counting them.
const NAMED_SKIPS: u64 = 5;
/// Caption files of the folder layout, in the order they are looked for.
pub const FOLDER_CAPTION_FILES: [&str; 2] = ["captions.jsonl", "metadata.jsonl"];

/// One image with its caption.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptionPair {
    pub key: String,
    /// The encoded image file (JPEG, PNG, …).
    pub image: Vec<u8>,
    pub caption: String,
    /// Where it came from, for messages (`<tar> member <name>` or the image path).
    pub origin: String,
}

/// What reading found besides the pairs.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct CaptionStats {
    /// Tar shards or caption files read.
    pub files: u64,
    pub pairs: u64,
    pub skipped_no_image: u64,
    pub skipped_no_caption: u64,
    pub skipped_empty_caption: u64,
}

/// The layout of an image–caption corpus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptionLayout {
    WebDataset,
    Folder,
    HfSaved,
}

/// The split read from a Hugging Face `DatasetDict` unless another is asked for.
pub const DEFAULT_SPLIT: &str = "train";

/// The tar shards of `input` (a `.tar` file or a directory holding them), sorted.
fn tar_files(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_path_buf()]);
    }
    let mut out: Vec<PathBuf> = std::fs::read_dir(input)
        .with_context(|| format!("cannot list {}", input.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "tar"))
        .collect();
    out.sort();
    Ok(out)
}

/// Which layout `input` is in: `.tar` shards → webdataset, a captions JSONL → folder,
/// `state.json` / `dataset_info.json` / `dataset_dict.json` → Hugging Face `save_to_disk`.
pub fn detect_layout(input: &Path) -> Result<CaptionLayout> {
    if !input.exists() {
        bail!("image-caption corpus {} does not exist", input.display());
    }
    if input.is_dir() && hf_saved::is_saved_dataset(input) {
        return Ok(CaptionLayout::HfSaved);
    }
    if !tar_files(input)?.is_empty() {
        return Ok(CaptionLayout::WebDataset);
    }
    if FOLDER_CAPTION_FILES.iter().any(|f| input.join(f).is_file()) {
        return Ok(CaptionLayout::Folder);
    }
    bail!(
        "image-caption corpus {}: neither webdataset .tar shards, a {} nor a Hugging Face save_to_disk folder ({}) in it",
        input.display(),
        FOLDER_CAPTION_FILES.join(" / "),
        hf_saved::STATE
    )
}

/// Calls `each` with every complete pair of the corpus at `input`, in order; returns the counts.
/// A Hugging Face `DatasetDict` is read at [`DEFAULT_SPLIT`].
pub fn for_each_pair(input: &Path, each: impl FnMut(CaptionPair) -> Result<()>) -> Result<CaptionStats> {
    for_each_pair_of_split(input, DEFAULT_SPLIT, each)
}

/// [`for_each_pair`], reading split `split` of a Hugging Face `DatasetDict` (other layouts have
/// no splits and ignore it).
pub fn for_each_pair_of_split(input: &Path, split: &str, mut each: impl FnMut(CaptionPair) -> Result<()>) -> Result<CaptionStats> {
    let mut stats = CaptionStats::default();
    match detect_layout(input)? {
        CaptionLayout::WebDataset => {
            for tar in tar_files(input)? {
                stats.files += 1;
                read_tar(&tar, &mut stats, &mut each)?;
            }
        }
        CaptionLayout::Folder => {
            stats.files += 1;
            read_folder(input, &mut stats, &mut each)?;
        }
        CaptionLayout::HfSaved => {
            let files = hf_saved::for_each_row(input, split, |row| {
                let image = match row.image {
                    Some(hf_saved::ImageCell::Bytes(b)) => Some(b),
                    Some(hf_saved::ImageCell::File(p)) => std::fs::read(&p).ok(),
                    None => None,
                };
                let Some(image) = image else {
                    stats.skipped_no_image += 1;
                    return Ok(());
                };
                deliver(row.key, image, row.caption, row.origin, &mut stats, &mut each)
            })?;
            stats.files = files;
        }
    }
    Ok(stats)
}

/// The members of one webdataset sample, by extension.
#[derive(Default)]
struct Sample {
    key: String,
    members: BTreeMap<String, Vec<u8>>,
}

/// (key, extension) of a member name: the key keeps the directory and the file name up to its
/// first dot.
fn split_member(name: &str) -> Option<(String, String)> {
    let (dir, file) = name.rsplit_once('/').map_or(("", name), |(d, f)| (d, f));
    let (stem, ext) = file.split_once('.')?;
    let key = if dir.is_empty() { stem.to_string() } else { format!("{dir}/{stem}") };
    Some((key, ext.to_lowercase()))
}

fn read_tar(path: &Path, stats: &mut CaptionStats, each: &mut dyn FnMut(CaptionPair) -> Result<()>) -> Result<()> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut archive = tar::Archive::new(std::io::BufReader::new(file));
    let mut current = Sample::default();
    let mut last = String::from("(none)");
    let entries = archive.entries().map_err(|e| anyhow!("tar {}: {e}", path.display()))?;
    for (n, entry) in entries.enumerate() {
        let corrupt = |e: &dyn std::fmt::Display| anyhow!("tar {}: member {n} (after `{last}`) is corrupt: {e}", path.display());
        let mut entry = entry.map_err(|e| corrupt(&e))?;
        if !entry.header().entry_type().is_file() {
            continue;
        }
        let name = entry.path().map_err(|e| corrupt(&e))?.to_string_lossy().to_string();
        let mut data = Vec::with_capacity(entry.size() as usize);
        entry.read_to_end(&mut data).map_err(|e| corrupt(&format!("`{name}`: {e}")))?;
        last = name.clone();
        let Some((key, ext)) = split_member(&name) else { continue };
        if key != current.key && !current.members.is_empty() {
            emit_sample(path, std::mem::take(&mut current), stats, each)?;
        }
        current.key = key;
        current.members.insert(ext, data);
    }
    if !current.members.is_empty() {
        emit_sample(path, current, stats, each)?;
    }
    Ok(())
}

/// Hands over one webdataset sample, or counts why it is skipped.
fn emit_sample(tar: &Path, s: Sample, stats: &mut CaptionStats, each: &mut dyn FnMut(CaptionPair) -> Result<()>) -> Result<()> {
    let Some((ext, image)) = IMAGE_EXTENSIONS.iter().find_map(|e| s.members.get(*e).map(|d| (*e, d.clone()))) else {
        stats.skipped_no_image += 1;
        return Ok(());
    };
    let caption = match (s.members.get("txt"), s.members.get("json")) {
        (Some(t), _) => Some(String::from_utf8_lossy(t).to_string()),
        (None, Some(j)) => serde_json::from_slice::<serde_json::Value>(j).ok().and_then(|v| v["caption"].as_str().map(str::to_string)),
        (None, None) => None,
    };
    let origin = format!("tar {} member {}.{ext}", tar.display(), s.key);
    deliver(s.key, image, caption, origin, stats, each)
}

fn deliver(key: String, image: Vec<u8>, caption: Option<String>, origin: String, stats: &mut CaptionStats, each: &mut dyn FnMut(CaptionPair) -> Result<()>) -> Result<()> {
    let caption = caption.map(|c| c.trim().to_string());
    match &caption {
        None => stats.skipped_no_caption += 1,
        Some(c) if c.is_empty() => stats.skipped_empty_caption += 1,
        Some(_) => {}
    }
    let Some(caption) = caption.filter(|c| !c.is_empty()) else {
        // Crawled corpora skip many; the first few are named so that a wrong layout shows.
        if stats.skipped_no_caption + stats.skipped_empty_caption <= NAMED_SKIPS {
            tracing::warn!("skipped {origin}: no caption (or an empty one)");
        }
        return Ok(());
    };
    stats.pairs += 1;
    each(CaptionPair { key, image, caption, origin })
}

fn read_folder(dir: &Path, stats: &mut CaptionStats, each: &mut dyn FnMut(CaptionPair) -> Result<()>) -> Result<()> {
    let list = FOLDER_CAPTION_FILES.iter().map(|f| dir.join(f)).find(|p| p.is_file()).expect("detected");
    let text = std::fs::read_to_string(&list).with_context(|| format!("cannot read {}", list.display()))?;
    for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let at = || format!("{} line {}", list.display(), n + 1);
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| anyhow!("{}: not a JSON object ({e})", at()))?;
        let Some(rel) = v.get("image").or_else(|| v.get("file_name")).and_then(|p| p.as_str()) else {
            bail!("{}: no `image` (or `file_name`) string naming the image file", at());
        };
        let caption = v.get("caption").or_else(|| v.get("text")).and_then(|c| c.as_str()).map(str::to_string);
        let path = dir.join(rel);
        let Ok(image) = std::fs::read(&path) else {
            stats.skipped_no_image += 1;
            continue;
        };
        deliver(rel.to_string(), image, caption, format!("image {}", path.display()), stats, each)?;
    }
    Ok(())
}

/// Test helper: writes a webdataset tar of `(key, caption, image bytes)` samples as img2dataset
/// does (`{key}.jpg`, `{key}.txt`, `{key}.json`); a `None` caption leaves out the `.txt`.
pub fn write_webdataset_tar(path: &Path, samples: &[(&str, Option<&str>, &[u8])]) -> Result<()> {
    let f = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut b = tar::Builder::new(f);
    let mut add = |name: String, data: &[u8]| -> Result<()> {
        let mut h = tar::Header::new_ustar();
        h.set_size(data.len() as u64);
        h.set_mode(0o644);
        h.set_mtime(0);
        h.set_cksum();
        b.append_data(&mut h, name, data)?;
        Ok(())
    };
    for (key, caption, image) in samples {
        add(format!("{key}.jpg"), image)?;
        if let Some(c) = caption {
            add(format!("{key}.txt"), c.as_bytes())?;
        }
        let meta = serde_json::json!({"key": key, "status": "success", "caption": caption});
        add(format!("{key}.json"), meta.to_string().as_bytes())?;
    }
    b.into_inner()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn collect(input: &Path) -> Result<(Vec<(String, String, usize)>, CaptionStats)> {
        let mut out = Vec::new();
        let stats = for_each_pair(input, |p| {
            out.push((p.key, p.caption, p.image.len()));
            Ok(())
        })?;
        Ok((out, stats))
    }

    #[test]
    fn webdataset_tars_group_by_key_and_count_skips() {
        let d = tempfile::tempdir().unwrap();
        write_webdataset_tar(&d.path().join("00000.tar"), &[("000000000", Some("a red car"), b"img0"), ("000000001", None, b"img1"), ("000000002", Some("  "), b"img2")]).unwrap();
        write_webdataset_tar(&d.path().join("00001.tar"), &[("000010000", Some("a truck\n"), b"img-three")]).unwrap();
        std::fs::write(d.path().join("00000_stats.json"), "{}").unwrap();
        let (pairs, stats) = collect(d.path()).unwrap();
        // No .txt and a null `caption` in the .json: skipped; a blank caption: skipped.
        assert_eq!(pairs, [("000000000".into(), "a red car".into(), 4), ("000010000".into(), "a truck".into(), 9)]);
        assert_eq!(stats, CaptionStats { files: 2, pairs: 2, skipped_no_image: 0, skipped_no_caption: 1, skipped_empty_caption: 1 });
        assert_eq!(split_member("part/00001.seg.jpg"), Some(("part/00001".into(), "seg.jpg".into())));
    }

    #[test]
    fn folder_layout_and_bad_input() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir(d.path().join("img")).unwrap();
        std::fs::write(d.path().join("img/a.png"), b"png bytes").unwrap();
        std::fs::write(d.path().join("captions.jsonl"), "{\"image\": \"img/a.png\", \"caption\": \"a bus\"}\n{\"image\": \"img/missing.png\", \"caption\": \"x\"}\n").unwrap();
        let (pairs, stats) = collect(d.path()).unwrap();
        assert_eq!(pairs, [("img/a.png".into(), "a bus".into(), 9)]);
        assert_eq!(stats.skipped_no_image, 1);
        std::fs::write(d.path().join("captions.jsonl"), "{\"caption\": \"no image\"}\n").unwrap();
        let e = collect(d.path()).unwrap_err().to_string();
        assert!(e.contains("captions.jsonl line 1") && e.contains("`image`"), "{e}");
        // A tar whose second member header is damaged: one line naming the tar and the member.
        let t = tempfile::tempdir().unwrap();
        let tar = t.path().join("00000.tar");
        write_webdataset_tar(&tar, &[("k0", Some("c"), b"image bytes")]).unwrap();
        let mut bytes = std::fs::read(&tar).unwrap();
        bytes[1024 + 150] ^= 0x55; // inside the second header's checksum field
        std::fs::write(&tar, bytes).unwrap();
        let e = collect(t.path()).unwrap_err().to_string();
        assert!(e.contains("00000.tar") && e.contains("member 1") && e.contains("k0.jpg") && !e.contains('\n'), "{e}");
        let e = collect(&t.path().join("nothing")).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
    }
}
