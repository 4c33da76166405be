//! Pretraining on three real-format sources, through the binary: generated webdataset tars
//! (img2dataset's layout) and JSONL / Parquet text corpora are read by pwm and by independent
//! Python readers (`tarfile`, pyarrow) alike, turned into `captions` and `text` token shards
//! (`pwm data captions`, `pwm data text`) with bad input counted or refused in one line, and
//! pretrained on at 3:1:1 next to the video shards, each from its own stream: a run stopped and
//! resumed is bit-identical to an uninterrupted one, and one stopped on 2 ranks resumes on 1.

mod common;
use common::*;
use std::path::{Path, PathBuf};

fn ok(args: &[&str]) -> String {
    let o = run_pwm(args);
    let t = text(&o);
    assert!(o.status.success(), "pwm {args:?} failed:\n{t}");
    t
}

fn fails(args: &[&str], want: &str) -> String {
    let o = run_pwm(args);
    let t = text(&o);
    assert!(!o.status.success() && t.contains(want), "pwm {args:?} should fail with {want:?}:\n{t}");
    t
}

fn jpeg(rgb: [u8; 3], seed: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(48, 32, |x, y| image::Rgb([rgb[0].wrapping_add((x * seed) as u8), rgb[1], rgb[2].wrapping_add(y as u8)]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// Captions of six words each, so that every caption sample has the same length (then a batch
/// of 2 on one rank and of 1 on each of 2 ranks average the loss over the same tokens).
const WORDS: [&str; 6] = ["red", "blue", "white", "black", "green", "grey"];

fn caption(i: usize) -> String {
    format!("a {} car ahead the road", WORDS[i % 6])
}

/// Two webdataset tars: 16 good samples, and in the second an undecodable image, a truncated
/// JPEG and an empty caption.
fn write_tars(dir: &Path) -> Vec<PathBuf> {
    std::fs::create_dir_all(dir).unwrap();
    let images: Vec<(String, String, Vec<u8>)> = (0..16).map(|i| (format!("{i:09}"), caption(i), jpeg([(i * 40) as u8, 90, 200], i as u32 + 1))).collect();
    let as_ref = |v: &[(String, String, Vec<u8>)]| v.iter().map(|(k, c, b)| (k.clone(), Some(c.clone()), b.clone())).collect::<Vec<_>>();
    let mut second = as_ref(&images[8..]);
    let truncated = jpeg([1, 2, 3], 7);
    second.push(("000000100".into(), Some("a bad image here".into()), b"not an image at all".to_vec()));
    second.push(("000000101".into(), Some("a cut image here".into()), truncated[..truncated.len() / 2].to_vec()));
    second.push(("000000102".into(), Some("   ".into()), jpeg([9, 9, 9], 3)));
    let mut paths = Vec::new();
    for (n, samples) in [as_ref(&images[..8]), second].into_iter().enumerate() {
        let p = dir.join(format!("{n:05}.tar"));
        let refs: Vec<(&str, Option<&str>, &[u8])> = samples.iter().map(|(k, c, b)| (k.as_str(), c.as_deref(), b.as_slice())).collect();
        pwm::data::image_captions::write_webdataset_tar(&p, &refs).unwrap();
        paths.push(p);
    }
    paths
}

/// Pretraining overrides of a tiny run on the three sources.
fn pretrain_sets(dir: &Path, extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = [
        format!("data.shards={}", dir.join("video").display()),
        "train.steps=10".into(),
        "train.batch_size=2".into(),
        "train.log_every=1".into(),
        "optim.warmup_steps=2".into(),
        "train.eval_every=5".into(),
        "checkpoint.every=5".into(),
        "checkpoint.keep=5".into(),
        "model.hidden_size=32".into(),
        "model.num_layers=1".into(),
        "model.num_heads=2".into(),
        "model.intermediate_size=64".into(),
        "model.rotary_dim=8".into(),
        "data.clip_frames=4".into(),
        "data.eval_clips=4".into(),
        "data.eval_records=2".into(),
        "logging.progress=false".into(),
    ]
    .into();
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn train(run: &Path, sets: &[String]) -> String {
    let mut args = vec!["train".to_string(), "--config".into(), repo_file("configs/debug/pretrain.toml").display().to_string(), "--run-dir".into(), run.display().to_string()];
    for s in sets {
        args.extend(["--set".to_string(), s.clone()]);
    }
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&refs)
}

/// The pretraining task's state in a checkpoint (rank 0's).
fn task_state(run: &Path, step: u64) -> serde_json::Value {
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join(format!("checkpoints/step-{step:08}/manifest.json"))).unwrap()).unwrap();
    m["ranks"][0].clone()
}

/// Per logged step, the losses of the three tasks.
fn task_losses(run: &Path) -> Vec<[f64; 3]> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let losses = if v["losses"].is_object() { &v["losses"] } else { &v };
            ["video", "caption", "text"].map(|k| losses[k].as_f64().unwrap_or_else(|| panic!("no `{k}` loss in {l}")))
        })
        .collect()
}

#[test]
fn three_sources_tokenize_pretrain_at_three_one_one_and_resume() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let video = dir.join("video");
    ok(&["tokenize", "--config", repo_file("configs/debug/tokenize.toml").to_str().unwrap(), "--set", &format!("data.out={}", video.display()), "--set", "data.synth.scenes=16", "--set", "logging.progress=false"]);
    let tokenizer = video.join("tokenizer.json");

    // Image-caption corpus: pwm's reader and Python's tarfile see the same samples.
    let tars = write_tars(&dir.join("cc"));
    let mut ours = Vec::new();
    pwm::data::image_captions::for_each_pair(&dir.join("cc"), |p| {
        ours.push((p.key, p.caption, p.image.len()));
        Ok(())
    })
    .unwrap();
    let py_out = dir.join("tars.json");
    let mut args = vec!["read-tars", py_out.to_str().unwrap()];
    args.extend(tars.iter().map(|p| p.to_str().unwrap()));
    run_python("corpus_check.py", &args);
    let theirs: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&py_out).unwrap()).unwrap();
    let theirs: Vec<(String, String, usize)> = theirs
        .iter()
        .filter(|s| s["caption"].as_str().is_some_and(|c| !c.trim().is_empty()))
        .map(|s| (s["key"].as_str().unwrap().to_string(), s["caption"].as_str().unwrap().trim().to_string(), s["image_bytes"].as_u64().unwrap() as usize))
        .collect();
    assert_eq!(ours, theirs);
    assert_eq!(ours.len(), 18);

    // Captions → shards: the undecodable and the truncated image, and the empty caption, are
    // counted skips; the shards go with the video shards.
    let caps = dir.join("caption-shards");
    let out = ok(&["data", "captions", "--input", dir.join("cc").to_str().unwrap(), "--like", video.to_str().unwrap(), "--out", caps.to_str().unwrap(), "--max-caption-tokens", "8", "--records-per-shard", "5"]);
    let stats: serde_json::Value = serde_json::from_str(out.lines().find(|l| l.starts_with('{')).unwrap()).unwrap();
    assert_eq!((stats["records"].as_u64(), stats["skipped_undecodable_image"].as_u64(), stats["read"]["skipped_empty_caption"].as_u64()), (Some(16), Some(2), Some(1)), "{stats}");
    assert!(out.contains("truncated JPEG") && out.contains("000000100"), "the skipped images are named: {out}");

    // Text corpus: a JSONL, a .jsonl.zst and a pyarrow-written (snappy) Parquet file.
    let corpus = dir.join("fineweb");
    std::fs::create_dir_all(&corpus).unwrap();
    let docs: Vec<String> = (0..40).map(|i| format!("the ego vehicle drives on the road and a {} car turns left", WORDS[i % 6])).collect();
    let lines: String = docs.iter().map(|t| format!("{}\n", serde_json::json!({ "text": t, "id": 1 }))).collect();
    std::fs::write(corpus.join("a.jsonl"), &lines).unwrap();
    std::fs::write(corpus.join("b.jsonl.zst"), zstd::encode_all(lines.as_bytes(), 3).unwrap()).unwrap();
    let pq = corpus.join("c.parquet");
    run_python("corpus_check.py", &["write-parquet", pq.to_str().unwrap()]);
    let mut ours = Vec::new();
    pwm::data::text_corpus::for_each_document(&pq, "text", |t| {
        ours.push(t.to_string());
        Ok(())
    })
    .unwrap();
    let py_out = dir.join("parquet.json");
    run_python("corpus_check.py", &["read-parquet", py_out.to_str().unwrap(), pq.to_str().unwrap()]);
    let theirs: Vec<Option<String>> = serde_json::from_slice(&std::fs::read(&py_out).unwrap()).unwrap();
    assert_eq!(ours, theirs.into_iter().flatten().filter(|t| !t.is_empty()).collect::<Vec<_>>());
    // pyarrow reads the Parquet files pwm's test helper writes, too.
    let ours_pq = dir.join("ours.parquet");
    pwm::data::text_corpus::write_parquet(&ours_pq, "text", &[Some("one"), None, Some("two")], 2, true).unwrap();
    run_python("corpus_check.py", &["read-parquet", py_out.to_str().unwrap(), ours_pq.to_str().unwrap()]);
    assert_eq!(serde_json::from_slice::<Vec<Option<String>>>(&std::fs::read(&py_out).unwrap()).unwrap(), [Some("one".to_string()), None, Some("two".to_string())]);

    let text_shards = dir.join("text-shards");
    let out = ok(&["data", "text", "--input", corpus.to_str().unwrap(), "--tokenizer", tokenizer.to_str().unwrap(), "--out", text_shards.to_str().unwrap(), "--seq-len", "16", "--records-per-shard", "8"]);
    let stats: serde_json::Value = serde_json::from_str(out.lines().find(|l| l.starts_with('{')).unwrap()).unwrap();
    assert_eq!((stats["files"].as_u64(), stats["documents"].as_u64(), stats["skipped_empty"].as_u64()), (Some(3), Some(83), Some(2)), "{stats}");

    // Bad corpora: one line naming the file.
    let bad = dir.join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    pwm::data::text_corpus::write_parquet(&bad.join("x.parquet"), "content", &[Some("a")], 1, false).unwrap();
    let e = fails(&["data", "text", "--input", bad.join("x.parquet").to_str().unwrap(), "--tokenizer", tokenizer.to_str().unwrap(), "--out", dir.join("o").to_str().unwrap()], "no `text` column");
    assert!(e.contains("x.parquet"), "{e}");
    let mut tar = std::fs::read(&tars[0]).unwrap();
    let mut archive = tar::Archive::new(std::fs::File::open(&tars[0]).unwrap());
    let second = archive.entries().unwrap().nth(1).unwrap().unwrap().raw_header_position() as usize;
    tar[second + 150] ^= 0x55; // inside the second member's header checksum
    std::fs::write(bad.join("00000.tar"), tar).unwrap();
    fails(&["data", "captions", "--input", bad.to_str().unwrap(), "--like", video.to_str().unwrap(), "--out", dir.join("o").to_str().unwrap()], "is corrupt");

    // Pretraining on the three streams: each task's loss from its own stream, the streams
    // advanced 3:1:1, and a stop + resume is bit-identical to the uninterrupted run.
    let streams = [format!("data.caption_shards={}", caps.display()), format!("data.text_shards={}", text_shards.display())];
    let sets = |extra: &[&str]| pretrain_sets(dir, &[streams.iter().map(String::as_str).collect::<Vec<_>>(), extra.to_vec()].concat());
    let full = dir.join("full");
    let log = train(&full, &sets(&[]));
    assert!(log.contains(&format!("stream `caption` (3:1:1 video:caption:text): {}", caps.display())) && log.contains(&format!("stream `text` (3:1:1 video:caption:text): {}", text_shards.display())), "{log}");
    let state = task_state(&full, 10);
    // 10 steps × 5 micro-batches × batch 2: 60 video samples, 20 of each language task; the
    // caption stream (14 training records) is in its second epoch.
    let s = &state["streams"];
    assert_eq!([&s["video"]["cursor"], &s["caption"]["cursor"], &s["text"]["cursor"]].map(|v| v.as_u64()), [Some(60), Some(20), Some(20)], "{state}");
    assert_eq!((s["caption"]["records"].as_u64(), s["caption"]["epoch"].as_u64()), (Some(14), Some(1)), "{state}");
    let reference = task_losses(&full);
    assert_eq!(reference.len(), 10);
    let eval = std::fs::read_to_string(full.join("eval.jsonl")).unwrap();
    assert!(eval.contains("caption_loss") && eval.contains("text_loss"), "{eval}");

    let resumed = dir.join("resumed");
    train(&resumed, &sets(&["train.stop_at=5"]));
    let log = train(&resumed, &sets(&[]));
    assert!(log.contains("resumed from") && log.contains("step-00000005"), "{log}");
    assert_eq!(task_losses(&resumed), reference, "the resumed run's losses differ");
    let model = |run: &Path| std::fs::read(run.join("checkpoints/step-00000010/model.safetensors")).unwrap();
    assert!(model(&full) == model(&resumed), "the resumed run's weights differ");

    // Stopped on 2 ranks (batch 1 each), resumed on 1 (batch 2): the same samples in the same
    // order, so the same losses up to the order of floating-point sums.
    if std::process::Command::new("mpirun").arg("--version").output().is_ok_and(|o| o.status.success()) {
        let two = dir.join("two-to-one");
        let mut args = vec!["--allow-run-as-root".to_string(), "--oversubscribe".into(), "-np".into(), "2".into(), "-x".into(), "RUST_LOG".into(), pwm_binary().display().to_string(), "train".into()];
        args.extend(["--config".into(), repo_file("configs/debug/pretrain.toml").display().to_string(), "--run-dir".into(), two.display().to_string()]);
        for s in sets(&["train.stop_at=5", "train.batch_size=1"]) {
            args.extend(["--set".into(), s]);
        }
        let o = std::process::Command::new("mpirun").args(&args).env("RUST_LOG", "info").output().unwrap();
        assert!(o.status.success(), "2 ranks: {}", text(&o));
        train(&two, &sets(&[]));
        let got = task_losses(&two);
        for (step, (a, b)) in reference.iter().zip(&got).enumerate() {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-4 * a[k].abs(), "step {}: task {k}: {} (1 rank) vs {} (2 ranks, then 1)", step + 1, a[k], b[k]);
            }
        }
        assert_eq!(task_state(&two, 10)["streams"], state["streams"]);
    } else {
        eprintln!("skipped the 2-rank part: mpirun is not on PATH");
    }

    // Only video shards: the language tasks read the clips' captions, and the log says so.
    let log = train(&dir.join("video-only"), &pretrain_sets(dir, &["train.steps=2"]));
    assert!(log.contains("data.caption_shards is not set") && log.contains("data.text_shards is not set"), "{log}");
    // Shards of another tokenizer are refused at start, naming the key.
    let other_tok = dir.join("other-tok.json");
    pwm::text_tokenizer::TextTokenizer::train_word_level(["some other words entirely"], 10).unwrap().save(&other_tok).unwrap();
    let other_text = dir.join("other-text");
    ok(&["data", "text", "--input", corpus.join("a.jsonl").to_str().unwrap(), "--tokenizer", other_tok.to_str().unwrap(), "--out", other_text.to_str().unwrap(), "--seq-len", "16"]);
    let mut args = vec!["train".to_string(), "--config".into(), repo_file("configs/debug/pretrain.toml").display().to_string(), "--run-dir".into(), dir.join("mismatch").display().to_string()];
    for s in pretrain_sets(dir, &[&format!("data.text_shards={}", other_text.display())]) {
        args.extend(["--set".to_string(), s]);
    }
    fails(&args.iter().map(String::as_str).collect::<Vec<_>>(), "data.text_shards");
}

/// A Hugging Face `save_to_disk` corpus (written by pyarrow as `datasets` writes it): pwm reads
/// the rows of the chosen `DatasetDict` split, takes the first "gpt" turn as the caption, and
/// `pwm data captions` makes shards of it; bad folders are refused in one line naming the file.
#[test]
fn hf_save_to_disk_corpus_reads_the_chosen_split_into_caption_shards() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let video = dir.join("video");
    ok(&["tokenize", "--config", repo_file("configs/debug/tokenize.toml").to_str().unwrap(), "--set", &format!("data.out={}", video.display()), "--set", "data.synth.scenes=16", "--set", "logging.progress=false"]);
    std::fs::create_dir_all(dir.join("img")).unwrap();
    let image_file = |i: usize| {
        let p = dir.join(format!("img/{i}.jpg"));
        std::fs::write(&p, jpeg([(i * 30) as u8, 60, 120], i as u32 + 2)).unwrap();
        p.display().to_string()
    };
    let turns = |c: &str| serde_json::json!([["human", "<image>\nDescribe the image."], ["gpt", c], ["human", "More?"], ["gpt", "not this one"]]);
    // Train: 5 embedded images, one stored by path only, one row without a "gpt" turn and one
    // without an image (both counted skips).
    let mut train: Vec<serde_json::Value> = (0..6).map(|i| serde_json::json!({"id": format!("cc-{i}"), "image_file": image_file(i), "image_path_only": i == 5, "conversations": turns(&caption(i))})).collect();
    train.push(serde_json::json!({"id": "cc-6", "image_file": image_file(6), "conversations": [["human", "<image>\nDescribe."]]}));
    train.push(serde_json::json!({"id": "cc-7", "image_file": null, "conversations": turns("a car with no image")}));
    let test_rows: Vec<serde_json::Value> = (10..12).map(|i| serde_json::json!({"id": format!("cc-{i}"), "image_file": image_file(i), "conversations": turns(&caption(i))})).collect();
    let write = |name: &str, spec: serde_json::Value| {
        let spec_path = dir.join(format!("{name}.json"));
        std::fs::write(&spec_path, spec.to_string()).unwrap();
        let out = dir.join(name);
        run_python("corpus_check.py", &["write-hf-saved", out.to_str().unwrap(), spec_path.to_str().unwrap()]);
        out
    };
    let hf = write("hf", serde_json::json!({"splits": {"train": train, "test": test_rows}, "shards": 2}));
    assert!(hf.join("train/data-00001-of-00002.arrow").is_file() && hf.join("dataset_dict.json").is_file());

    let read = |input: &Path, split: &str| {
        let mut got = Vec::new();
        let stats = pwm::data::image_captions::for_each_pair_of_split(input, split, |p| {
            got.push((p.key, p.caption, p.image.len()));
            Ok(())
        })?;
        anyhow::Ok((got, stats))
    };
    let (got, stats) = read(&hf, "train").unwrap();
    let size = |i: usize| std::fs::metadata(dir.join(format!("img/{i}.jpg"))).unwrap().len() as usize;
    let want: Vec<(String, String, usize)> = (0..6).map(|i| (format!("cc-{i}"), caption(i), size(i))).collect();
    assert_eq!(got, want);
    assert_eq!((stats.files, stats.pairs, stats.skipped_no_caption, stats.skipped_no_image), (2, 6, 1, 1), "{stats:?}");
    let (got, _) = read(&hf, "test").unwrap();
    assert_eq!(got.iter().map(|g| g.0.as_str()).collect::<Vec<_>>(), ["cc-10", "cc-11"], "the test split");
    let e = read(&hf, "validation").unwrap_err().to_string();
    assert!(e.contains("dataset_dict.json") && e.contains("`validation`") && e.contains("train") && e.contains("test"), "{e}");

    // Through the binary: the train split becomes caption shards holding the gpt captions.
    let caps = dir.join("caption-shards");
    let out = ok(&["data", "captions", "--input", hf.to_str().unwrap(), "--split", "train", "--like", video.to_str().unwrap(), "--out", caps.to_str().unwrap(), "--max-caption-tokens", "8"]);
    let stats: serde_json::Value = serde_json::from_str(out.lines().find(|l| l.starts_with('{')).unwrap()).unwrap();
    assert_eq!((stats["records"].as_u64(), stats["read"]["files"].as_u64(), stats["read"]["skipped_no_caption"].as_u64()), (Some(6), Some(2), Some(1)), "{stats}");
    assert!(out.contains("row 2") && out.contains("no caption"), "the skipped row is named: {out}");
    let ds = pwm::data::shards::ShardDataset::open(&caps, true).unwrap();
    let texts: Vec<String> = (0..ds.len()).map(|i| ds.get(i).unwrap()["caption_text"].text().unwrap().to_string()).collect();
    assert_eq!(texts, (0..6).map(caption).collect::<Vec<_>>());

    // Bad folders: one line naming the file.
    let bad_type = write("bad-type", serde_json::json!({"rows": test_rows, "shards": 1, "image_type": "string"}));
    let e = read(&bad_type, "train").unwrap_err().to_string();
    assert!(e.contains("data-00000-of-00001.arrow") && e.contains("column `image`") && e.contains("expected struct<bytes: binary, path: string>") && !e.contains('\n'), "{e}");
    std::fs::remove_file(hf.join("train/state.json")).unwrap();
    let e = fails(&["data", "captions", "--input", hf.to_str().unwrap(), "--like", video.to_str().unwrap(), "--out", dir.join("o").to_str().unwrap()], "no state.json");
    assert!(e.contains(&hf.join("train").display().to_string()), "{e}");
}
