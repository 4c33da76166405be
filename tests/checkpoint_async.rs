//! Background checkpoint writing (`checkpoint.async_save`, the default) against the synchronous
//! path, through the real binary: both give the same checkpoints, the async one holds the step
//! loop only for the snapshot, and a kill while the writer thread is inside its save leaves the
//! previous checkpoint intact and resumable in both modes. (tests/engine_resume.rs runs the
//! default, asynchronous, mode; this file adds the synchronous one and the comparison.)

mod common;
use common::*;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::Stdio;

fn train(cfg: &Path, run_dir: &Path, sets: &[&str]) -> String {
    let mut args = vec!["train", "--config", cfg.to_str().unwrap(), "--run-dir", run_dir.to_str().unwrap()];
    for s in sets {
        args.extend(["--set", s]);
    }
    let out = run_pwm(&args);
    let t = text(&out);
    assert!(out.status.success(), "pwm failed:\n{t}");
    t
}

fn ckpt_file(run: &Path, step: u64, file: &str) -> Vec<u8> {
    std::fs::read(run.join(format!("checkpoints/step-{step:08}/{file}"))).unwrap()
}

#[test]
fn async_and_sync_saves_write_the_same_checkpoints() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 12, 4, "");
    let (a, s) = (d.path().join("async"), d.path().join("sync"));
    let async_log = train(&cfg, &a, &["checkpoint.async_save=true"]);
    let sync_log = train(&cfg, &s, &["checkpoint.async_save=false"]);
    assert!(async_log.contains("paused") && async_log.contains("writing in the background"), "{async_log}");
    assert!(!sync_log.contains("writing in the background"), "{sync_log}");
    for step in [4, 8, 12] {
        for f in ["model.safetensors", "optim-rank00000.safetensors"] {
            assert!(ckpt_file(&a, step, f) == ckpt_file(&s, step, f), "step {step}: {f} differs between async and sync saves");
        }
        ok_inspect(&a.join(format!("checkpoints/step-{step:08}")));
    }
}

fn ok_inspect(dir: &Path) {
    let out = run_pwm(&["ckpt", "inspect", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out));
}

/// SIGKILL while the writer of step 8's save is between its files and the commit.
#[test]
fn kill_inside_a_save_keeps_the_previous_checkpoint_in_both_modes() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 12, 4, "");
    let reference = d.path().join("ref");
    train(&cfg, &reference, &[]);
    for mode in ["true", "false"] {
        let run = d.path().join(format!("async-{mode}"));
        let set = format!("checkpoint.async_save={mode}");
        train(&cfg, &run, &["train.stop_at=4", &set]);
        let mut child = pwm()
            .args(["train", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--set", &set])
            .env("PWM_FAILPOINT", "checkpoint.after_shards")
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        for line in BufReader::new(child.stderr.take().unwrap()).lines() {
            if line.unwrap().contains("PWM_FAILPOINT") {
                break;
            }
        }
        child.kill().unwrap();
        child.wait().unwrap();
        assert!(run.join("checkpoints/.tmp-step-00000008").exists(), "async_save={mode}: the torn save's directory");
        assert!(!run.join("checkpoints/step-00000008").exists(), "async_save={mode}: nothing committed for step 8");
        ok_inspect(&run.join("checkpoints/step-00000004"));
        let resumed = train(&cfg, &run, &[&set]);
        assert!(resumed.contains("step-00000004"), "{resumed}");
        assert!(ckpt_file(&run, 12, "model.safetensors") == ckpt_file(&reference, 12, "model.safetensors"), "async_save={mode}: resumed run differs");
    }
}
