//! The training schedules end to end on the synthetic world, through the binary, with the
//! debug configs (shortened): the tokenizer's two stages, PWM pretraining on token shards, and
//! planning fine-tuning from the pretraining run with `pwm plan` and `pwm eval` on its output.

mod common;
use common::*;
use std::path::Path;

fn train(cfg: &str, run: &Path, sets: &[String]) -> String {
    let mut args = vec!["train".to_string(), "--config".into(), repo_file(cfg).display().to_string(), "--run-dir".into(), run.display().to_string()];
    for s in sets.iter().chain(["logging.progress=false".to_string()].iter()) {
        args.push("--set".into());
        args.push(s.clone());
    }
    let o = pwm().args(&args).output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{cfg} failed:\n{t}");
    t
}

/// Evaluation records of a run: (step, metrics).
fn evals(run: &Path) -> Vec<(u64, serde_json::Value)> {
    std::fs::read_to_string(run.join("eval.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["metrics"].clone())
        })
        .collect()
}

fn m(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("no metric {k} in {v}"))
}

#[test]
fn tokenizer_stages_learn_use_context_and_resume_exactly_with_the_discriminator() {
    let d = tempfile::tempdir().unwrap();
    let high = d.path().join("high");
    train("configs/debug/tokenizer_high.toml", &high, &["train.steps=60".into(), "train.eval_every=0".into(), "schedule.loss.disc_start_step=1000".into()]);

    let low = |name: &str, extra: &[&str]| {
        let run = d.path().join(name);
        let mut sets = vec![format!("schedule.high_from={}", high.display()), "train.steps=100".into(), "train.eval_every=5".into(), "schedule.loss.disc_start_step=80".into(), "checkpoint.every=50".into()];
        sets.extend(extra.iter().map(|s| s.to_string()));
        (run, sets)
    };
    let (a, sets_a) = low("low", &[]);
    train("configs/debug/tokenizer.toml", &a, &sets_a);
    let e = evals(&a);
    let (first, last) = (&e[0].1, &e.last().unwrap().1);
    assert!(m(last, "low_psnr") > m(first, "low_psnr") + 2.0, "low-res PSNR did not improve: {first} -> {last}");
    assert!(m(last, "low_psnr") > m(last, "low_psnr_context_zeroed"), "context does not help: {last}");

    // Stop after the discriminator started (step 80), resume: identical to the uninterrupted run.
    let (b, mut sets_b) = low("low-resumed", &[]);
    sets_b.push("train.stop_at=90".into());
    train("configs/debug/tokenizer.toml", &b, &sets_b);
    sets_b.pop();
    let t = train("configs/debug/tokenizer.toml", &b, &sets_b);
    assert!(t.contains("resumed from") && t.contains("step-00000090"), "{t}");
    // The stopped run also logged its last step (90); compare the steps both logged.
    let la = losses(&a);
    let lb: Vec<(u64, f64)> = losses(&b).into_iter().filter(|(s, _)| la.iter().any(|(t, _)| t == s)).collect();
    assert_eq!(la, lb);
    for f in ["model.safetensors", "extra.safetensors", "optim-rank00000.safetensors"] {
        let read = |r: &Path| std::fs::read(r.join("checkpoints/step-00000100").join(f)).unwrap();
        assert!(read(&a) == read(&b), "{f} differs after resume");
    }

    // The trained tokenizer tokenises the world (448/28-style codes at this size: 128 and 8)
    // and decodes its own codes back to frames.
    let shards = d.path().join("shards");
    let o = pwm()
        .args(["tokenize", "--config", repo_file("configs/debug/tokenize.toml").to_str().unwrap()])
        .args(["--set", &format!("data.out={}", shards.display()), "--set", "data.codec.kind=learned", "--set", &format!("data.codec.checkpoint={}", a.display())])
        .args(["--set", "data.context_resolution=[32, 64]", "--set", "data.dynamic_resolution=[16, 32]", "--set", "data.synth.scenes=3", "--set", "logging.progress=false"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let ds = pwm::data::shards::ShardDataset::open(&shards, true).unwrap();
    assert_eq!((ds.index.meta["context_tokens"].as_i64(), ds.index.meta["dynamic_tokens"].as_i64()), (Some(128), Some(8)));
    let rec = ds.get(0).unwrap();
    let (ctx, dynamic) = (rec["context"].ints().unwrap(), rec["dynamic"].ints().unwrap());
    let codes = serde_json::json!({"context": [&ctx[..128], &ctx[128..256]], "dynamic": [&dynamic[..8], &dynamic[8..16]]});
    let codes_file = d.path().join("codes.json");
    std::fs::write(&codes_file, codes.to_string()).unwrap();
    let frames = d.path().join("decoded");
    let o = pwm().args(["decode", "--checkpoint", a.to_str().unwrap(), "--codes", codes_file.to_str().unwrap(), "--out", frames.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let img = image::open(frames.join("frame-0001.png")).unwrap();
    assert_eq!((img.width(), img.height()), (32, 16));
}

#[test]
fn pretraining_on_shards_learns_video_captions_and_text() {
    let d = tempfile::tempdir().unwrap();
    let shards = d.path().join("shards");
    let o = pwm()
        .args(["tokenize", "--config", repo_file("configs/debug/tokenize.toml").to_str().unwrap(), "--set", &format!("data.out={}", shards.display()), "--set", "logging.progress=false"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let run = d.path().join("pretrain");
    train("configs/debug/pretrain.toml", &run, &[format!("data.shards={}", shards.display())]);
    let e = evals(&run);
    let (first, last) = (&e[0].1, &e.last().unwrap().1);
    for k in ["caption_loss", "text_loss", "video_dfl"] {
        assert!(m(last, k) < m(first, k), "{k} did not fall: {first} -> {last}");
    }
    // Held-out next-frame accuracy reaches the copy-previous-frame baseline (within a few
    // tenths of a point of sampling noise over 64 clips), while the model predicts motion: the
    // codes that change are predicted far above chance (about 1/40) and better than early on.
    assert!(m(last, "video_token_acc") >= m(last, "video_copy_baseline_acc") - 0.003, "{last}");
    assert!(m(last, "video_changed_token_acc") > 0.04, "{last}");
    assert!(m(last, "video_changed_token_acc") > m(first, "video_changed_token_acc") + 0.02, "changed-token accuracy did not rise: {first} -> {last}");
    // Forecasting from the checkpoint: one forward call per frame, PNG strips and codes.
    let o = pwm().args(["forecast", "--checkpoint", run.to_str().unwrap(), "--set", "forecast.frames=4"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let fc: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join("forecast/forecast.json")).unwrap()).unwrap();
    assert_eq!(fc[0]["forward_calls"], 4);
    assert!(std::path::Path::new(fc[0]["png"].as_str().unwrap()).exists());
    // Each task's loss appears in the training log (the 3:1:1 mix ran).
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    for k in ["\"video\"", "\"caption\"", "\"text\""] {
        assert!(log.contains(k), "no {k} loss in metrics.jsonl");
    }
    finetuning_from_the_pretraining_run(d.path(), &shards, &run);
}

/// Fine-tuning (both styles) from the pretraining run, then `pwm plan` and `pwm eval`, and the
/// errors of bad inputs to them.
fn finetuning_from_the_pretraining_run(dir: &Path, shards: &Path, pretrain: &Path) {
    let ft = dir.join("finetune");
    let sets = |extra: &[&str]| -> Vec<String> {
        let mut v = vec![format!("data.shards={}", shards.display()), format!("checkpoint.init_from={}", pretrain.display()), "train.eval_every=30".into()];
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    train("configs/debug/finetune_nuscenes.toml", &ft, &sets(&["train.steps=90"]));
    let e = evals(&ft);
    let (first, last) = (&e[0].1, &e.last().unwrap().1);
    for k in ["eval_traj_l1", "eval_text", "eval_video"] {
        assert!(m(last, k) < m(first, k), "{k} did not fall: {first} -> {last}");
    }
    // pwm plan: KV-cached planning of held-out clips with pictures.
    let o = pwm().args(["plan", "--checkpoint", ft.to_str().unwrap(), "--set", "plan.clips=1"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let plan: serde_json::Value = serde_json::from_slice(&std::fs::read(ft.join("plan/plan.json")).unwrap()).unwrap();
    assert_eq!(plan[0]["waypoints"].as_array().unwrap().len(), 6);
    assert_eq!(plan[0]["forecast"].as_array().unwrap().len(), 2, "seed + 2 forecast frames");
    for k in ["bev_png", "forecast_png"] {
        assert!(Path::new(plan[0][k].as_str().unwrap()).exists(), "{k}");
    }
    // pwm eval --checkpoint: the report with the baselines, and predictions that the other
    // form of pwm eval could score.
    let o = pwm().args(["eval", "--checkpoint", ft.to_str().unwrap(), "--set", "eval.mlp_scenes=16", "--set", "eval.attention_clips=2"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(ft.join("eval/metrics.json")).unwrap()).unwrap();
    let methods: Vec<&str> = report["methods"].as_array().unwrap().iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert_eq!(methods, ["PWM (pwm)", "ego-status MLP", "constant velocity"]);
    for r in report["methods"].as_array().unwrap() {
        assert!(r["l2_m"]["default"]["avg"].as_f64().unwrap() > 0.0 && r["l2_m"]["uniad"]["avg"].as_f64().is_some(), "{r}");
    }
    assert!(report["extra"]["forecast_psnr_db"].as_f64().unwrap() > 5.0);
    // Where the action queries attend, both readings, shares summing to 1.
    let extra = report["extra"].as_object().unwrap();
    assert_eq!(extra["action_attention_clips"].as_f64(), Some(2.0));
    for reading in ["planned", "teacher_forced"] {
        let total: f64 = extra.iter().filter(|(k, _)| k.starts_with(&format!("action_attention_{reading}_"))).map(|(_, v)| v.as_f64().unwrap()).sum();
        assert!((total - 1.0).abs() < 1e-3, "{reading}: {total} ({extra:?})");
    }
    assert!(ft.join("eval/report.md").exists() && ft.join("eval/predictions.json").exists());

    // NAVSIM style: 8 waypoints with heading, no text, PDMS with its sub-scores.
    let nav = dir.join("finetune-navsim");
    train("configs/debug/finetune_navsim.toml", &nav, &sets(&["train.steps=20"]));
    let o = pwm().args(["eval", "--checkpoint", nav.to_str().unwrap(), "--set", "eval.mlp_scenes=0", "--set", "eval.clips=4"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(nav.join("eval/metrics.json")).unwrap()).unwrap();
    let pdms = &report["methods"][0]["pdms"];
    for k in ["score", "nc", "dac", "ep", "ttc", "comfort"] {
        let v = pdms[k].as_f64().unwrap_or_else(|| panic!("no PDMS {k}: {pdms}"));
        assert!((0.0..=1.0).contains(&v), "{k} = {v}");
    }

    // Bad inputs: clear errors, no panics.
    let fails = |args: &[&str], want: &str| {
        let o = pwm().args(args).output().unwrap();
        let t = text(&o);
        assert!(!o.status.success() && t.contains(want) && !t.contains("panicked"), "{args:?}: expected an error containing {want:?}, got:\n{t}");
    };
    fails(&["eval", "--checkpoint", dir.join("nope").to_str().unwrap()], "does not exist");
    fails(&["plan", "--checkpoint", pretrain.to_str().unwrap()], "planning needs a fine-tuning checkpoint");
    fails(&["eval", "--checkpoint", ft.to_str().unwrap(), "--set", "eval.clipz=3"], "clipz");
    let other = dir.join("shards-4bit");
    let o = pwm()
        .args(["tokenize", "--config", repo_file("configs/debug/tokenize.toml").to_str().unwrap(), "--set", &format!("data.out={}", other.display()), "--set", "data.codec.patch.bits=4", "--set", "data.synth.scenes=20", "--set", "logging.progress=false"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    fails(&["eval", "--checkpoint", ft.to_str().unwrap(), "--set", &format!("eval.shards={}", other.display())], "does not match the checkpoint's model");
}
