//! `pwm bench tokenizer` and its PyTorch reference (benches/reference/tokenizer_reference.py)
//! print lines with the same fields and the same network facts at both resolutions, and the
//! reference's selfcheck passes: pwm's config, bench weights and a `pwm train` checkpoint load
//! into the PyTorch network by name and shape, and it gives pwm's codes and decoded pixels.
//! (Benchmarks, not timed tests: no speed is checked.)

mod common;

use common::{python, repo_file, run_pwm, text};
use serde_json::Value;
use std::collections::BTreeSet;
use std::process::Command;

const QUICK: &[&str] = &["--device", "cpu", "--size", "tiny", "--steps", "1", "--warmup", "0", "--batch", "2", "--threads", "1"];

fn json_lines(out: &str) -> Vec<Value> {
    out.lines().filter(|l| l.starts_with('{')).map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}"))).collect()
}

fn reference(args: &[&str]) -> Vec<Value> {
    let out = Command::new(python()).arg(repo_file("benches/reference/tokenizer_reference.py")).args(args).output().expect("cannot start the venv python");
    assert!(out.status.success(), "tokenizer_reference.py {args:?} failed:\n{}", text(&out));
    json_lines(&String::from_utf8_lossy(&out.stdout))
}

#[test]
fn pwm_and_pytorch_tokenizer_benches_measure_the_same_network() {
    let out = run_pwm(&[&["bench", "tokenizer"], QUICK].concat());
    assert!(out.status.success(), "pwm bench tokenizer failed:\n{}", text(&out));
    let pwm = json_lines(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(pwm.iter().map(|l| l["res"].as_str().unwrap()).collect::<Vec<_>>(), ["16x32", "32x64"], "{pwm:?}");
    for l in &pwm {
        for k in ["encode_ms", "decode_ms", "images_per_s", "peak_mem_bytes"] {
            assert!(l[k].as_f64().is_some_and(|v| v > 0.0), "`{k}` in {l}");
        }
    }
    if !python().exists() {
        eprintln!("SKIPPED: {} is missing (run launcher/setup); the PyTorch reference was not run", python().display());
        return;
    }
    let torch = reference(&[&["tokenizer"], QUICK].concat());
    assert_eq!(torch.len(), pwm.len(), "{torch:?}");
    let keys = |l: &Value| l.as_object().unwrap().keys().cloned().collect::<BTreeSet<_>>();
    for (p, t) in pwm.iter().zip(&torch) {
        let mut tk = keys(t);
        tk.remove("torch"); // the library version
        assert_eq!(keys(p), tk, "field names differ");
        for k in ["branch", "res", "image_size", "batch", "codes_per_image", "context_frames", "params", "params_total", "dtype", "size", "steps", "warmup", "threads"] {
            assert_eq!(p[k], t[k], "`{k}` differs between pwm and torch");
        }
    }
    let check = reference(&["selfcheck", "--pwm", env!("CARGO_BIN_EXE_pwm")]);
    assert_eq!(check[0]["ok"], true, "{}", check[0]);
}
