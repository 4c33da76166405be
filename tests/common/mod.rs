//! Helpers shared by the integration tests: the built binary, the venv's Python, tiny configs,
//! and the GPU tests' device and lock.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `pwm` binary under test: the one cargo built, or `PWM_TEST_BINARY` (to run a test
/// against another build, e.g. to see a guarantee fail on a build without its fix).
pub fn pwm_binary() -> PathBuf {
    std::env::var_os("PWM_TEST_BINARY").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_pwm")))
}

/// The `pwm` binary under test, as a command.
pub fn pwm() -> Command {
    let mut c = Command::new(pwm_binary());
    c.env("RUST_LOG", "info").env_remove("PWM_FAILPOINT");
    c
}

/// Runs `pwm` with `args`, returning the output.
pub fn run_pwm(args: &[&str]) -> Output {
    pwm().args(args).output().expect("cannot start pwm")
}

pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The project venv's Python (made by launcher/setup).
pub fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")
}

pub fn repo_file(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Runs a script of tests/python with the venv's Python; panics with its output on failure.
pub fn run_python(script: &str, args: &[&str]) -> String {
    let out = Command::new(python()).arg(repo_file(&format!("tests/python/{script}"))).args(args).output().expect("cannot start the venv python (run launcher/setup)");
    let t = text(&out);
    assert!(out.status.success(), "{script} failed:\n{t}");
    t
}

/// A tiny engine config (seconds on a CPU) written to `dir/engine.toml`.
pub fn tiny_engine_config(dir: &Path, steps: u64, every: u64, extra: &str) -> PathBuf {
    let p = dir.join("engine.toml");
    let body = format!(
        r#"
[run]
name = "t"
schedule = "engine"
seed = 3
precision = "fp32"
threads = 1
[train]
steps = {steps}
batch_size = 4
grad_accum = 2
log_every = 1
[optim]
lr = 3e-3
min_lr = 1e-4
warmup_steps = 3
decay = "cosine"
clip_norm = 0.5
[checkpoint]
every = {every}
keep = 10
[logging]
tensorboard = true
progress = false
[model]
hidden_size = 32
num_layers = 1
num_heads = 2
seq_len = 16
dropout = 0.1
[data]
eval_samples = 4
{extra}
"#
    );
    std::fs::write(&p, body).unwrap();
    p
}

/// Losses of `metrics.jsonl`, in file order, as (step, loss).
pub fn losses(run_dir: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
        })
        .collect()
}

/// Waits until `run`'s `metrics.jsonl` has `n` lines (logged steps), for at most `secs` seconds.
pub fn wait_for_logged_steps(run: &Path, n: usize, secs: u64) {
    let until = std::time::Instant::now() + std::time::Duration::from_secs(secs);
    while std::time::Instant::now() < until {
        let lines = std::fs::read_to_string(run.join("metrics.jsonl")).map(|t| t.lines().count()).unwrap_or(0);
        if lines >= n {
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    panic!("run {} did not reach {n} logged steps in {secs} s", run.display());
}

/// One test at a time, for the GPU tests: they seed and draw from libtorch's global generators
/// (and some set environment switches), and the test harness runs them on parallel threads, so
/// without this lock one test's draws interleave with another's and two "identical" builds
/// differ (what failed the model comparisons on the first H100 runs; CPU-only CI never saw it,
/// the GPU tests return before drawing there).
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The GPU of the fused-kernel tests, or None (with the reason printed: the test then passes
/// without running, as on CI) where there is no CUDA device or the build has no kernels.
pub fn kernel_gpu() -> Option<tch::Device> {
    if !tch::Cuda::is_available() {
        eprintln!("skipped: no CUDA device");
        return None;
    }
    if !pwm::runtime::fused_ops::compiled() {
        eprintln!("skipped: this build has no fused kernels (nvcc was not found at build time; see the build warnings)");
        return None;
    }
    Some(tch::Device::Cuda(0))
}
