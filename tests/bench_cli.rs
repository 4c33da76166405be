//! `pwm bench pretrain|train|forecast|plan` print parseable JSON lines with the fields
//! benches/results.jsonl needs; the PyTorch reference runs tiny on the CPU with the same fields
//! and the same parameter counts; a closed stdout ends `pwm bench` quietly.
//! (Benchmarks, not timed tests: only the shape of the output is checked.)

mod common;

use common::{python, repo_file, run_pwm, text};
use serde_json::Value;
use std::process::{Command, Stdio};

/// Fields every model-benchmark line carries, from both implementations.
const REQUIRED: &[&str] = &["bench", "impl", "size", "device", "dtype", "batch", "seq_len", "params", "step_ms", "tokens_per_s", "tflops", "mfu", "peak_mem_bytes", "peak_mem_method", "date", "commit"];

/// Extra fields per benchmark.
fn extra(bench: &str) -> &'static [&'static str] {
    match bench {
        "pretrain" | "train" => &["optimizer", "loss"],
        "forecast" => &["ms_per_frame", "frames_per_s", "prefill_ms", "forecast_frames"],
        "plan" => &["latency_ms", "answer_tokens", "forward_calls"],
        _ => &[],
    }
}

/// Quick settings: tiny model, one thread, short sequences where the bench allows.
const QUICK: &[&str] = &["--device", "cpu", "--size", "tiny", "--steps", "2", "--warmup", "0", "--batch", "1", "--frames", "4", "--threads", "1"];

fn json_lines(out: &str) -> Vec<Value> {
    out.lines().filter(|l| l.starts_with('{')).map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}"))).collect()
}

fn check_line(line: &Value, bench: &str, implementation: &str) {
    for k in REQUIRED.iter().chain(extra(bench)) {
        assert!(line.get(*k).is_some(), "{implementation} {bench}: field `{k}` missing in {line}");
    }
    assert_eq!(line["bench"], bench);
    assert_eq!(line["impl"], implementation);
    assert_eq!(line["size"], "tiny");
    assert_eq!(line["device"], "cpu");
    assert!(line["mfu"].is_null(), "no MFU on the CPU: {line}");
    assert!(line["step_ms"].as_f64().unwrap() > 0.0 && line["tokens_per_s"].as_f64().unwrap() > 0.0, "{line}");
    assert!(line["params"].as_i64().unwrap() > 0 && line["seq_len"].as_i64().unwrap() > 0, "{line}");
    if bench == "plan" {
        assert_eq!(line["answer_tokens"], 20, "{line}");
        // prefill + 20 answer tokens + the end of text + seed and 11 forecast frames + the queries.
        assert_eq!(line["forward_calls"], 35, "{line}");
    }
    if bench == "plan" && implementation == "pwm" {
        // Where the time goes (pwm only): each part of the plan took some, and together they
        // are about one plan (median against median, on a shared CPU: a wide margin).
        let parts = ["prefill", "answer", "frames", "actions"].map(|k| line["phases_ms"][k].as_f64().unwrap_or(-1.0));
        assert!(parts.iter().all(|&ms| ms > 0.0), "{line}");
        let (sum, latency) = (parts.iter().sum::<f64>(), line["latency_ms"].as_f64().unwrap());
        assert!(sum > 0.3 * latency && sum < 3.0 * latency, "parts {sum} ms against a plan of {latency} ms: {line}");
    }
}

#[test]
fn model_benchmarks_print_json_lines_with_the_required_fields() {
    for bench in ["pretrain", "train", "forecast", "plan"] {
        let mut args = vec!["bench", bench];
        args.extend_from_slice(QUICK);
        let out = run_pwm(&args);
        assert!(out.status.success(), "pwm bench {bench} failed:\n{}", text(&out));
        let lines = json_lines(&String::from_utf8_lossy(&out.stdout));
        // plan then sweeps the batched planner: one line per batch (here --batch 1) and the best.
        let expected = if bench == "plan" { 3 } else { 1 };
        assert_eq!(lines.len(), expected, "pwm bench {bench}: {expected} lines expected:\n{}", text(&out));
        check_line(&lines[0], bench, "pwm");
        for l in &lines[1..] {
            assert_eq!(l["bench"], "plan.batched", "{l}");
            assert!(l["samples_per_s"].as_f64().is_some_and(|r| r > 0.0) && l["batch"] == 1, "{l}");
        }
        if bench == "plan" {
            assert_eq!(lines[2]["best"], true, "the last line names the best batch: {}", lines[2]);
        }
        let l = &lines[0];
        assert!(l["commit"].as_str().is_some_and(|c| !c.is_empty()), "{l}");
        assert!(l["peak_mem_bytes"].as_i64().is_some_and(|b| b > 0), "{l}");
        if bench == "pretrain" || bench == "train" {
            assert_eq!(l["optimizer"], "pwm AdamW (flat buffer, fp32)", "tiny runs the full step: {l}");
            assert!(l["loss"].as_f64().is_some_and(f64::is_finite), "{l}");
        }
    }
}

#[test]
fn profile_writes_a_chrome_trace_and_a_summary_line_before_the_result() {
    let dir = tempfile::tempdir().unwrap();
    let prof = dir.path().join("prof");
    let mut args = vec!["bench", "train"];
    args.extend_from_slice(QUICK);
    args.extend_from_slice(&["--profile", prof.to_str().unwrap()]);
    let out = run_pwm(&args);
    assert!(out.status.success(), "pwm bench train --profile failed:\n{}", text(&out));
    let lines = json_lines(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(lines.len(), 2, "a profile line and the result line:\n{}", text(&out));
    let (summary, result) = (&lines[0], &lines[1]);
    check_line(result, "train", "pwm");
    assert_eq!(summary["profile"], "step");
    assert_eq!(summary["profiled_steps"], 2);
    let ops = summary["top_cpu_ops_inclusive"].as_array().unwrap();
    assert!(ops.iter().any(|o| o["name"].as_str().is_some_and(|n| n.starts_with("aten::"))), "{summary}");
    let trace = prof.join("train-step.trace.json");
    assert_eq!(summary["trace"], trace.display().to_string());
    let chrome: Value = serde_json::from_str(&std::fs::read_to_string(&trace).unwrap()).unwrap();
    assert!(chrome["traceEvents"].as_array().is_some_and(|e| !e.is_empty()));
}

#[test]
fn unknown_benchmarks_and_bad_options_are_clear_errors() {
    let out = run_pwm(&["bench", "nope"]);
    assert!(!out.status.success());
    assert!(text(&out).contains("pretrain, train, forecast, plan"), "{}", text(&out));
    let out = run_pwm(&["bench", "train", "--size", "huge"]);
    assert!(!out.status.success());
    assert!(text(&out).contains("tiny or paper"), "{}", text(&out));
}

#[test]
fn a_closed_stdout_ends_the_benchmark_quietly() {
    // `pwm bench … | head -1`: the reader is gone before the first line is written.
    let mut child = common::pwm()
        .args(["bench", "plan"])
        .args(QUICK)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cannot start pwm");
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "status {:?}:\n{err}", out.status);
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn pytorch_reference_runs_tiny_on_the_cpu_with_the_same_fields() {
    if !python().exists() {
        eprintln!("SKIPPED: {} is missing (run launcher/setup); the PyTorch reference was not run", python().display());
        return;
    }
    let script = repo_file("benches/reference/pwm_reference.py");
    let run = |args: &[&str]| {
        let out = Command::new(python()).arg(&script).args(args).output().expect("cannot start the venv python");
        assert!(out.status.success(), "pwm_reference.py {args:?} failed:\n{}", text(&out));
        json_lines(&String::from_utf8_lossy(&out.stdout))
    };
    let check = run(&["selfcheck"]);
    assert_eq!(check[0]["ok"], true, "{}", check[0]);
    for bench in ["pretrain", "train", "forecast", "plan"] {
        let mut args = vec![bench];
        args.extend_from_slice(QUICK);
        let lines = run(&args);
        assert_eq!(lines.len(), 1, "{bench}: {lines:?}");
        check_line(&lines[0], bench, "torch");
        // Same model and sequence as pwm's benchmark.
        let mut pargs = vec!["bench", bench];
        pargs.extend_from_slice(QUICK);
        let out = run_pwm(&pargs);
        let pwm_line = &json_lines(&String::from_utf8_lossy(&out.stdout))[0];
        for k in ["params", "seq_len", "batch"] {
            assert_eq!(lines[0][k], pwm_line[k], "{bench}: `{k}` differs between torch and pwm");
        }
    }
}
