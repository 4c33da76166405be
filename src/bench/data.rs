//! `pwm bench data`: synthetic frames per second, `pwm tokenize` records per second on a
//! synthetic nuScenes dataroot, and loader batches per second from memory-mapped token shards;
//! then the language corpora ([`super::corpora`]).

use super::emit;
use crate::data::loader::{Loader, LoaderSpec};
use crate::data::shards::{FieldSpec, FieldType, Record, ShardDataset, ShardWriter, Value};
use anyhow::Result;
use serde_json::json;
use std::sync::Arc;
use std::time::Instant;

/// Shapes of a pretraining clip record at paper scale: 24 frames × (448 context + 28 dynamic codes).
const FRAMES: i64 = 24;
const CTX: i64 = 448;
const DYN: i64 = 28;

pub fn run(device: &str) -> Result<()> {
    world_frames(device)?;
    tokenize_nuscenes(device)?;
    loader_batches(device)?;
    super::corpora::run(device)
}

/// Synthetic frames per second, both resolutions, rendering only (no disk).
fn world_frames(device: &str) -> Result<()> {
    let cfg = crate::world::SynthConfig::default();
    let scenes = 4;
    let fps = crate::world::bench_frames_per_second(&cfg, scenes)?;
    emit("data.synth", device, json!({"scenes": scenes, "frames_per_scene": cfg.frames_per_scene, "hi": [cfg.hi.height, cfg.hi.width], "lo": [cfg.lo.height, cfg.lo.width], "threads": rayon::current_num_threads(), "frames_per_s": fps}));
    Ok(())
}

/// `pwm tokenize` (`data.source = "nuscenes"`) on a generated dataroot at the paper's sample
/// shape (11 history frames, the current one, 11 future frames every 3rd of the 12 Hz chain) and
/// image sizes: records (planning samples) and packed frames per second. The patch codec stands in
/// for the learned tokenizer, so this measures the reader, JPEG decoding, resizing and shard
/// writing, the part that does not scale with a GPU; a learned codec adds its encode time.
fn tokenize_nuscenes(device: &str) -> Result<()> {
    let dir = tempfile::tempdir()?;
    let root = dir.path().join("nuscenes");
    // 8 s scenes at 12 Hz: keyframes from 1 s to 5 s have the full 11-frame history and 2.75 s future.
    let synth = crate::world::SynthConfig { scenes: 3, frames_per_scene: 96, ..Default::default() };
    crate::world::write_dataset(&root, &synth, crate::world::Format::NuScenes)?;
    let (out, src) = (dir.path().join("shards"), root.display());
    let text = format!(
        "[run]\nname = \"bench-tokenize\"\n[logging]\nprogress = false\n[data]\nsource = \"nuscenes\"\nout = \"{}\"\nrecords_per_shard = 64\n\
         context_resolution = [256, 448]\ndynamic_resolution = [128, 224]\n[data.codec]\nkind = \"patch\"\n[data.codec.patch]\n\
         context_grid = [16, 28]\ndynamic_grid = [4, 7]\nbits = 6\n[data.nuscenes]\ndataroot = \"{src}\"\nversion = \"{}\"\nsplit = \"all\"\n",
        out.display(),
        synth.nuscenes.version
    );
    let cfg = crate::config::Config::from_toml_str(&text, std::path::Path::new("<bench tokenize>"), &[])?;
    let t0 = Instant::now();
    crate::tokenize::run(&cfg)?;
    let dt = t0.elapsed().as_secs_f64();
    let records = ShardDataset::open(&out, false)?.len();
    let packed = crate::tokenize::planning::SampleFrames::default_for("nuscenes").packed() as u64;
    let frames = records * packed;
    emit("data.tokenize_nuscenes", device, json!({"scenes": synth.scenes, "records": records, "frames_per_record": packed, "codec": "patch", "hi": [256, 448], "lo": [128, 224], "threads": rayon::current_num_threads(), "seconds": dt, "records_per_s": records as f64 / dt, "frames_per_s": frames as f64 / dt}));
    Ok(())
}

/// Loader batches per second from memory-mapped shards of paper-scale clip records.
fn loader_batches(device: &str) -> Result<()> {
    let dir = tempfile::tempdir()?;
    let records = 2048u64;
    let fields = vec![
        FieldSpec { name: "context".into(), dtype: FieldType::I16, shape: vec![FRAMES, CTX] },
        FieldSpec { name: "dynamic".into(), dtype: FieldType::I16, shape: vec![FRAMES, DYN] },
        FieldSpec { name: "caption".into(), dtype: FieldType::Text, shape: vec![] },
    ];
    let mut w = ShardWriter::create(dir.path(), "video_clips", fields, json!({}), 512)?;
    for i in 0..records as i64 {
        w.push(Record::from([
            ("context".into(), Value::Int((0..FRAMES * CTX).map(|k| (i * 7 + k) % 8192).collect())),
            ("dynamic".into(), Value::Int((0..FRAMES * DYN).map(|k| (i * 3 + k) % 8192).collect())),
            ("caption".into(), Value::Text(format!("clip {i}: the ego vehicle keeps straight"))),
        ]))?;
    }
    w.finish()?;
    let ds = Arc::new(ShardDataset::open(dir.path(), true)?);
    for prefetch in [0usize, 4] {
        let batch = 8usize;
        let spec = LoaderSpec { len: ds.len(), seed: 0, shuffle: true, batch, rank: 0, world: 1, prefetch };
        let d = Arc::clone(&ds);
        let mut loader = Loader::new(spec, Arc::new(move |i, _| d.get(i)))?;
        let n = 200;
        let t0 = Instant::now();
        for _ in 0..n {
            let b = loader.next_batch()?;
            // Collate as a schedule would: one int64 tensor of codes per batch.
            let codes: Vec<i64> = b.iter().flat_map(|r| r["dynamic"].ints().unwrap_or(&[]).to_vec()).collect();
            let _t = tch::Tensor::from_slice(&codes);
        }
        let dt = t0.elapsed().as_secs_f64();
        emit("data.loader", device, json!({"batch": batch, "prefetch": prefetch, "record_bytes": FRAMES * (CTX + DYN) * 2, "batches_per_s": n as f64 / dt, "samples_per_s": (n * batch) as f64 / dt}));
    }
    Ok(())
}
