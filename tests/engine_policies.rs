//! Engine policies through the binary: non-finite steps, bf16 with fp32 master weights, and
//! checkpoints readable by Python's safetensors package.

mod common;
use common::*;

fn train(cfg: &std::path::Path, run: &std::path::Path, sets: &[&str]) -> std::process::Output {
    let mut args = vec!["train".to_string(), "--config".into(), cfg.display().to_string(), "--run-dir".into(), run.display().to_string()];
    for s in sets {
        args.push("--set".into());
        args.push(s.to_string());
    }
    pwm().args(&args).output().unwrap()
}

#[test]
fn non_finite_steps_stop_or_skip_as_configured() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 10, 0, "");
    // An absurd learning rate blows the weights up after the first step.
    let o = train(&cfg, &d.path().join("a"), &["optim.lr=1e30", "optim.min_lr=0", "optim.clip_norm=0"]);
    let t = text(&o);
    assert!(!o.status.success() && t.contains("non-finite") && t.contains("step 2"), "{t}");
    let o = train(&cfg, &d.path().join("b"), &["optim.lr=1e30", "optim.min_lr=0", "optim.clip_norm=0", "optim.nonfinite=skip", "optim.max_skips=2"]);
    let t = text(&o);
    assert!(!o.status.success() && t.contains("step skipped") && t.contains("max_skips = 2"), "{t}");
}

#[test]
fn bf16_run_keeps_fp32_master_and_resumes_exactly() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 8, 4, "");
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    assert!(train(&cfg, &a, &["run.precision=bf16"]).status.success());
    assert!(train(&cfg, &b, &["run.precision=bf16", "train.stop_at=4"]).status.success());
    assert!(train(&cfg, &b, &["run.precision=bf16"]).status.success());
    assert_eq!(losses(&a), losses(&b));
    let inspect = run_pwm(&["ckpt", "inspect", "--json", a.to_str().unwrap()]);
    let m: serde_json::Value = serde_json::from_slice(&inspect.stdout).unwrap();
    assert_eq!(m["tensors"]["optim.master.rank00000"]["dtype"], "Float");
    assert_eq!(m["tensors"]["tok.weight"]["dtype"], "BFloat16");
    for f in ["model.safetensors", "optim-rank00000.safetensors"] {
        let p = |r: &std::path::Path| std::fs::read(r.join("checkpoints/step-00000008").join(f)).unwrap();
        assert!(p(&a) == p(&b), "{f} differs");
    }
}

#[test]
fn checkpoint_files_load_in_python_safetensors() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 3, 0, "");
    let run = d.path().join("r");
    assert!(train(&cfg, &run, &[]).status.success());
    let dir = run.join("checkpoints/step-00000003");
    let script = format!(
        "import json,sys\nfrom safetensors.numpy import load_file\nm=load_file('{0}/model.safetensors')\no=load_file('{0}/optim-rank00000.safetensors')\nprint(json.dumps({{'n':len(m),'sum':float(m['head.weight'].astype('float64').sum()),'opt':sorted(o)}}))",
        dir.display()
    );
    let out = std::process::Command::new(python()).args(["-c", &script]).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ours = pwm::io::safetensors::SafetensorsFile::open(&dir.join("model.safetensors")).unwrap();
    assert_eq!(v["n"].as_u64().unwrap() as usize, ours.names().len());
    let sum = ours.tensor("head.weight").unwrap().to_kind(tch::Kind::Double).sum(tch::Kind::Double).double_value(&[]);
    assert!((v["sum"].as_f64().unwrap() - sum).abs() < 1e-9);
    assert_eq!(v["opt"], serde_json::json!(["optim.exp_avg.rank00000", "optim.exp_avg_sq.rank00000"]));
}
