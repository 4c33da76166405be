//! `pwm study` end to end at a tiny scale: a two-cell, one-seed grid (forecasting on / off)
//! through the binary, interrupted after its first cell and resumed; the resumed run reuses the
//! finished cell untouched and writes the table (Markdown + JSON) and both plots. A grid with
//! a cell that cannot run fails before training anything. SIGTERM stops the whole study, not
//! only the run it is in, and leaves that run unmarked and resumable.

mod common;
use common::*;

/// Writes `dir/study.toml`: the debug configs on a 40-scene world tokenised into `dir/shards`,
/// then `rest` (the runs' overrides, sizes and grid). Returns the file and the output folder.
fn write_study(dir: &std::path::Path, rest: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let file = dir.join("study.toml");
    let head = format!(
        "[study]\nshards = \"{}\"\ntokenize_config = \"{}\"\ntokenize_set = [\"data.synth.scenes=40\", \"logging.progress=false\"]\npretrain_config = \"{}\"\nfinetune_config = \"{}\"\n",
        dir.join("shards").display(),
        repo_file("configs/debug/tokenize.toml").display(),
        repo_file("configs/debug/pretrain.toml").display(),
        repo_file("configs/debug/finetune_nuscenes.toml").display(),
    );
    std::fs::write(&file, head + rest).unwrap();
    (file, dir.join("study"))
}

#[test]
fn a_two_cell_study_is_interrupted_resumed_and_writes_its_table_and_plots() {
    let d = tempfile::tempdir().unwrap();
    let (file, out) = write_study(
        d.path(),
        r#"pretrain_set = ["data.eval_clips=4", "optim.warmup_steps=1", "logging.progress=false", "train.eval_every=0", "checkpoint.every=5"]
finetune_set = ["logging.progress=false", "optim.warmup_steps=1", "train.eval_every=0", "checkpoint.every=6", "train.batch_size=4"]
finetune_steps = 6
seeds = 1
eval_clips = 6
bootstrap = 200

[study.pretrain_steps]
short = 5

[grid]
horizon = [2, 0]
pretrain = ["short"]
"#,
    );
    let run = |extra: &[&str]| {
        let mut args = vec!["study".to_string(), file.display().to_string(), "--out".into(), out.display().to_string()];
        for s in extra {
            args.extend(["--set".to_string(), s.to_string()]);
        }
        let o = pwm().args(&args).output().unwrap();
        (o.status.success(), text(&o))
    };
    let study = |extra: &[&str]| {
        let (ok, t) = run(extra);
        assert!(ok, "pwm study failed:\n{t}");
        t
    };
    // A cell that cannot run (its forecast horizon needs frames the clips do not have) stops
    // the study before anything is trained, naming the cell.
    let (ok, bad) = run(&["grid.horizon=[2, 0, 40]"]);
    assert!(!ok && bad.contains("study cell h40-"), "{bad}");
    assert!(!out.join("cells").exists() && !out.join("pretrain").exists(), "nothing trained before the check");
    let first = study(&["study.stop_after_cells=1"]);
    assert!(first.contains("stopped before the end"), "{first}");
    let cells = out.join("cells");
    let base = cells.join("h2-dfl0.4-pre_short-text_scene-ego_on/seed0/result.json");
    let off = cells.join("h0-dfl0.4-pre_short-text_scene-ego_on/seed0/result.json");
    assert!(base.is_file() && !off.exists(), "only the first cell ran");
    assert!(!out.join("table.md").exists());
    let before = std::fs::read(&base).unwrap();

    let second = study(&[]);
    assert!(second.contains("1 run(s) trained, 1 reused"), "{second}");
    assert_eq!(std::fs::read(&base).unwrap(), before, "the finished cell is not run again");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&off).unwrap()).unwrap();
    let clips = r["clips"].as_array().unwrap();
    assert_eq!(clips.len(), 6, "every cell on the same 6 held-out scenes");
    assert!(clips.iter().all(|c| c["forecast_psnr_db"].is_null()), "forecasting off: no PSNR");
    let b: serde_json::Value = serde_json::from_slice(&before).unwrap();
    let ids = |v: &serde_json::Value| v["clips"].as_array().unwrap().iter().map(|c| c["clip"].as_u64().unwrap()).collect::<Vec<_>>();
    assert_eq!(ids(&b), ids(&r));
    assert!(b["clips"][0]["forecast_psnr_db"].as_f64().unwrap() > 0.0);
    // Where the action queries attend: shares over the sequence's parts that sum to 1, with
    // weight on the forecast frames only where there are forecast frames.
    let share = |v: &serde_json::Value, reading: &str| -> Vec<f64> { v["attention"][reading]["mean"].as_array().unwrap_or_else(|| panic!("no attention.{reading} in {}", v["attention"])).iter().map(|x| x.as_f64().unwrap()).collect() };
    for (v, reading) in [(&b, "planned"), (&b, "teacher_forced"), (&r, "planned")] {
        let s = share(v, reading);
        assert_eq!(s.len(), 7, "{s:?}");
        assert!((s.iter().sum::<f64>() - 1.0).abs() < 1e-3, "{reading}: {s:?}");
    }
    const FORECAST: usize = pwm::planner::attention_share::FORECAST_FRAMES;
    assert!(share(&b, "planned")[FORECAST] > 0.0 && share(&r, "planned")[FORECAST] == 0.0, "{:?} / {:?}", share(&b, "planned"), share(&r, "planned"));
    assert_eq!(b["attention"]["clips"].as_u64(), Some(6));

    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(table.contains("h2-dfl0.4") && table.contains("h0-dfl0.4") && table.contains("constant velocity"), "{table}");
    assert!(table.contains("forecasting helps"), "{table}");
    assert!(table.contains("Where the action queries attend") && table.contains("| teacher-forced |"), "{table}");
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("table.json")).unwrap()).unwrap();
    assert_eq!(json["rows"].as_array().unwrap().len(), 3);
    let claim = &json["claims"][0];
    assert!(["held", "not_held", "inconclusive"].contains(&claim["verdict"].as_str().unwrap()), "{claim}");
    let l2 = &json["rows"][0]["metrics"][0][1];
    assert!(l2["lo"].as_f64().unwrap() <= l2["mean"].as_f64().unwrap() && l2["mean"].as_f64().unwrap() <= l2["hi"].as_f64().unwrap(), "{l2}");
    for png in ["l2_vs_horizon.png", "l2_vs_beta.png"] {
        let img = image::open(out.join(png)).unwrap();
        assert!(img.width() > 100 && img.height() > 100, "{png}");
    }
}

/// A preemption signal makes the run in progress save a checkpoint and return early; the study
/// must then stop with an error that says how to resume, and must neither mark that run done
/// nor go on to the next one (it used to do both, so `timeout` could not stop a study).
#[test]
fn sigterm_stops_the_study_and_leaves_the_interrupted_run_resumable() {
    let d = tempfile::tempdir().unwrap();
    let (file, out) = write_study(
        d.path(),
        r#"pretrain_set = ["data.eval_clips=4", "logging.progress=false", "train.eval_every=0", "train.log_every=1", "checkpoint.every=0"]
finetune_set = ["logging.progress=false", "train.eval_every=0", "optim.warmup_steps=1"]
finetune_steps = 2
eval_clips = 4

[study.pretrain_steps]
long = 100000

[grid]
horizon = [0]
pretrain = ["long"]
"#,
    );
    // The output goes to a file: an unread pipe would fill up and block the study.
    let log = d.path().join("study.log");
    let sink = std::fs::File::create(&log).unwrap();
    let mut child = pwm().args(["study", &file.display().to_string(), "--out", &out.display().to_string()]).stdout(sink.try_clone().unwrap()).stderr(sink).spawn().unwrap();
    let pretraining = out.join("pretrain/long-seed0");
    // Until the pretraining run has logged two steps (or the study has died on its own).
    let logged = || std::fs::read_to_string(pretraining.join("metrics.jsonl")).map(|t| t.lines().count()).unwrap_or(0);
    let until = std::time::Instant::now() + std::time::Duration::from_secs(300);
    while logged() < 2 {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the study ended ({status}) before its pretraining logged two steps:\n{}", std::fs::read_to_string(&log).unwrap());
        }
        assert!(std::time::Instant::now() < until, "no two logged pretraining steps in 300 s");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    assert!(std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    let status = child.wait().unwrap();
    let t = std::fs::read_to_string(&log).unwrap();
    assert!(!status.success(), "the study must not report success after a signal:\n{t}");
    assert!(t.contains("stopped at step") && t.contains("run the same `pwm study` command again"), "{t}");
    assert!(!out.join("pretrain/long-seed0.done").exists(), "the interrupted pretraining is not marked done");
    assert!(!out.join("cells").exists(), "no fine-tuning started after the signal");
    let store = pwm::checkpoint::CheckpointStore::new(&pretraining, 2);
    let (step, _) = store.list().unwrap().first().cloned().expect("the interrupted run saved a checkpoint to resume from");
    assert!((2..100000).contains(&step), "{step}");
}
