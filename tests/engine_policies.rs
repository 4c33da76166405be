//! Engine policies through the binary: non-finite steps, bf16 with fp32 master weights,
//! checkpoints readable by Python's safetensors package, and profiling a window of steps.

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

#[test]
fn profile_steps_write_a_trace_and_a_summary_of_the_window() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 4, 0, "");
    let run = d.path().join("r");
    let o = train(&cfg, &run, &["logging.profile_steps=[2, 3]"]);
    assert!(o.status.success(), "{}", text(&o));
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("profile-steps-2-3.json")).unwrap()).unwrap();
    assert_eq!(summary["steps"], serde_json::json!([2, 3]));
    assert_eq!(summary["profiled_steps"], 2);
    let ops = summary["top_cpu_ops_inclusive"].as_array().unwrap();
    assert!(ops.iter().any(|op| op["name"] == "aten::mm" || op["name"] == "aten::addmm"), "{summary}");
    // One trace, in the run's TensorBoard folder, named as the PyTorch profiler plugin expects.
    let traces: Vec<_> = std::fs::read_dir(run.join("tb")).unwrap().flatten().map(|e| e.path()).filter(|p| p.to_string_lossy().ends_with(".pt.trace.json")).collect();
    assert_eq!(traces.len(), 1, "{traces:?}");
    assert_eq!(summary["trace"], traces[0].display().to_string());
    let chrome: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&traces[0]).unwrap()).unwrap();
    assert!(chrome["traceEvents"].as_array().is_some_and(|e| !e.is_empty()));
    // The run itself is unchanged by profiling: same losses as without it.
    let plain = d.path().join("p");
    assert!(train(&cfg, &plain, &[]).status.success());
    assert_eq!(losses(&run), losses(&plain));
    // A window that is not [first, last] with 1 <= first <= last is a one-line config error.
    let o = train(&cfg, &d.path().join("x"), &["logging.profile_steps=[3, 2]"]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success() && err.contains("logging.profile_steps") && err.trim().lines().count() == 1, "{err}");
}
