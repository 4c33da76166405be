//! The engine's guarantees, through the real binary: bit-identical resume, crash-safe saves,
//! corrupt-checkpoint detection, and the loss actually falling.

mod common;
use common::*;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::Stdio;

fn train(cfg: &Path, run_dir: &Path, sets: &[&str]) -> std::process::Output {
    let mut args = vec!["train", "--config", cfg.to_str().unwrap(), "--run-dir", run_dir.to_str().unwrap()];
    for s in sets {
        args.push("--set");
        args.push(s);
    }
    run_pwm(&args)
}

fn ok(o: std::process::Output) -> String {
    let t = text(&o);
    assert!(o.status.success(), "pwm failed:\n{t}");
    t
}

fn ckpt_file(run: &Path, step: u64, file: &str) -> Vec<u8> {
    std::fs::read(run.join(format!("checkpoints/step-{step:08}/{file}"))).unwrap()
}

#[test]
fn resume_is_bit_identical_and_loss_falls() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 24, 6, "");
    let a = d.path().join("a");
    let b = d.path().join("b");
    ok(train(&cfg, &a, &[]));
    let first = ok(train(&cfg, &b, &["train.stop_at=12"]));
    assert!(first.contains("stopped"), "{first}");
    let second = ok(train(&cfg, &b, &[]));
    assert!(second.contains("resumed from") && second.contains("step-00000012"), "{second}");

    let (la, lb) = (losses(&a), losses(&b));
    assert_eq!(la.len(), 24);
    assert_eq!(la, lb, "loss sequences differ");
    for f in ["model.safetensors", "optim-rank00000.safetensors"] {
        assert!(ckpt_file(&a, 24, f) == ckpt_file(&b, 24, f), "{f} differs after resume");
    }
    // The model learned: the last losses are well below the first.
    assert!(la[23].1 < 0.7 * la[0].1, "loss did not fall: {la:?}");
}

/// The same in bf16 with PWM's own model, whose linear layers add their weight gradients into
/// the flat buffer inside the gradient GEMM: the first backward of the resumed process must
/// take that path too (it once wrote them to temporaries, rounded differently, and the resumed
/// run parted from the uninterrupted one at its first step). Tiny pretraining on debug shards,
/// the 3:1:1 mix, a stop at step 4 of 8.
#[test]
fn a_bf16_pretraining_run_resumes_bit_identically() {
    let d = tempfile::tempdir().unwrap();
    let shards = d.path().join("shards");
    let tokenize = ["tokenize", "--config", &repo_file("configs/debug/tokenize.toml").display().to_string(), "--set", &format!("data.out={}", shards.display()), "--set", "data.synth.scenes=60", "--set", "logging.progress=false"].map(String::from);
    ok(pwm().args(&tokenize).output().unwrap());
    let cfg = repo_file("configs/debug/pretrain.toml");
    let data = format!("data.shards={}", shards.display());
    let sets = [data.as_str(), "run.precision=bf16", "train.steps=8", "optim.warmup_steps=2", "train.log_every=1", "train.eval_every=8", "checkpoint.every=4", "data.eval_clips=4", "train.batch_size=4", "logging.progress=false"];
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    ok(train(&cfg, &a, &sets));
    let stop: Vec<&str> = sets.iter().copied().chain(["train.stop_at=4"]).collect();
    assert!(ok(train(&cfg, &b, &stop)).contains("stopped"));
    assert!(ok(train(&cfg, &b, &sets)).contains("resumed from"));
    let (la, lb) = (losses(&a), losses(&b));
    assert_eq!(la.len(), 8);
    assert_eq!(la, lb, "bf16 loss sequences differ after the resume");
    for f in ["model.safetensors", "optim-rank00000.safetensors"] {
        assert!(ckpt_file(&a, 8, f) == ckpt_file(&b, 8, f), "{f} differs after the bf16 resume");
    }
}

/// Starts a run that blocks at `failpoint` during the save of `at_step`, and SIGKILLs it there.
fn kill_during_save(cfg: &Path, run: &Path, failpoint: &str) {
    let mut child = pwm()
        .args(["train", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap()])
        .env("PWM_FAILPOINT", failpoint)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let stderr = BufReader::new(child.stderr.take().unwrap());
    for line in stderr.lines() {
        if line.unwrap().contains("PWM_FAILPOINT") {
            break;
        }
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
}

#[test]
fn sigkill_during_save_keeps_previous_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 18, 6, "");
    let reference = d.path().join("ref");
    ok(train(&cfg, &reference, &[]));
    for failpoint in ["checkpoint.after_shards", "checkpoint.before_rename"] {
        let run = d.path().join(failpoint);
        ok(train(&cfg, &run, &["train.stop_at=6"]));
        kill_during_save(&cfg, &run, failpoint);
        // The torn save left a temp directory; the committed checkpoint is intact.
        assert!(run.join("checkpoints/.tmp-step-00000012").exists());
        ok(run_pwm(&["ckpt", "inspect", run.join("checkpoints/step-00000006").to_str().unwrap()]));
        let resumed = ok(train(&cfg, &run, &[]));
        assert!(resumed.contains("step-00000006"), "{resumed}");
        assert!(ckpt_file(&run, 18, "model.safetensors") == ckpt_file(&reference, 18, "model.safetensors"));
    }
}

#[test]
fn corrupt_checkpoint_is_named_and_fallback_or_refusal_works() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 12, 4, "");
    let run = d.path().join("r");
    ok(train(&cfg, &run, &["train.stop_at=8"]));
    let model = run.join("checkpoints/step-00000008/model.safetensors");
    let mut bytes = std::fs::read(&model).unwrap();
    let mid = bytes.len() - 10;
    bytes[mid] ^= 0xff;
    std::fs::write(&model, &bytes).unwrap();

    let inspect = run_pwm(&["ckpt", "inspect", model.parent().unwrap().to_str().unwrap()]);
    let t = text(&inspect);
    assert!(!inspect.status.success() && t.contains("model.safetensors") && t.contains("corrupt"), "{t}");
    assert!(!t.contains("panicked"), "{t}");

    let refused = train(&cfg, &run, &["checkpoint.on_corrupt=refuse"]);
    let t = text(&refused);
    assert!(!refused.status.success() && t.contains("model.safetensors"), "{t}");

    // Truncate too, then fall back to step 4.
    std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
    let t = ok(train(&cfg, &run, &[]));
    assert!(t.contains("skipping damaged checkpoint") && t.contains("step-00000004"), "{t}");
}

#[test]
fn bad_configs_give_one_line_errors() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 10, 0, "");
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--set".into(), "optim.lrr=1".into()], "lrr"),
        (vec!["--set".into(), "optim.lr=\"fast\"".into()], "optim.lr"),
        (vec!["--set".into(), "optim.lr=-0.1".into()], "optim.lr"),
        (vec!["--set".into(), "optim.warmup_steps=100".into()], "optim.warmup_steps"),
        (vec!["--set".into(), "model.hidden_size=\"big\"".into()], "model.hidden_size"),
        (vec!["--set".into(), "model.layers=3".into()], "layers"),
    ];
    for (sets, needle) in cases {
        let mut args = vec!["train".to_string(), "--config".into(), cfg.display().to_string(), "--run-dir".into(), d.path().join("x").display().to_string()];
        args.extend(sets);
        let o = pwm().args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(!o.status.success(), "{args:?} should fail");
        assert!(err.contains(needle) && err.contains("engine.toml"), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "not one line: {err}");
        assert!(!err.contains("panicked") && !err.contains("backtrace"), "{err}");
    }
    let o = run_pwm(&["train", "--config", "/nonexistent/cfg.toml"]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success() && err.contains("/nonexistent/cfg.toml") && err.trim().lines().count() == 1, "{err}");
}
