//! Reliability at the edges, through the real binary: each test injects one fault (a second
//! trainer, a foreign directory, a changed weight, an edited manifest, a full disk, ...) and
//! checks the guarantee README's "Reliability" section states.

mod common;
use common::*;
use std::path::Path;
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

fn train_args(cfg: &Path, run: &Path, sets: &[&str]) -> Vec<String> {
    let mut args = vec!["train".to_string(), "--config".into(), cfg.display().to_string(), "--run-dir".into(), run.display().to_string()];
    for s in sets {
        args.push("--set".into());
        args.push(s.to_string());
    }
    args
}

fn train(cfg: &Path, run: &Path, sets: &[&str]) -> Output {
    pwm().args(train_args(cfg, run, sets)).output().unwrap()
}

fn ok(o: Output) -> String {
    let t = text(&o);
    assert!(o.status.success(), "pwm failed:\n{t}");
    t
}

/// The one error line of a failed run (asserting it failed, with no panic).
fn refused(o: Output) -> String {
    let t = text(&o);
    assert!(!o.status.success(), "expected a refusal:\n{t}");
    assert!(!t.contains("panicked") && !t.contains("RUST_BACKTRACE"), "{t}");
    let err = String::from_utf8_lossy(&o.stderr);
    err.lines().rfind(|l| l.starts_with("error:")).unwrap_or_else(|| panic!("no error line:\n{t}")).to_string()
}

fn wait_until(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap().trim().to_string()
}

/// A long run in the background (killed by the caller).
fn spawn_long_run(cfg: &Path, run: &Path) -> Child {
    pwm().args(train_args(cfg, run, &["train.steps=1000000", "train.log_every=100000"])).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap()
}

#[test]
fn a_run_directory_has_one_owner() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 4, 0, "");
    let run = d.path().join("r");
    let mut first = spawn_long_run(&cfg, &run);
    let lock = run.join("pwm.lock");
    wait_until("the first run's lock and config", Duration::from_secs(120), || {
        run.join("config.toml").exists() && std::fs::read_to_string(&lock).is_ok_and(|s| s.contains("pid"))
    });
    let config_before = std::fs::read(run.join("config.toml")).unwrap();

    let err = refused(train(&cfg, &run, &["optim.lr=1e-2"]));
    assert!(err.contains("in use") && err.contains(&format!("pid {}", first.id())) && err.contains(&host()), "{err}");
    assert_eq!(std::fs::read(run.join("config.toml")).unwrap(), config_before, "the second trainer wrote config.toml");

    // SIGKILL leaves a record but no lock: the next start takes over and says so.
    let pid = first.id();
    first.kill().unwrap();
    first.wait().unwrap();
    let t = ok(train(&cfg, &run, &[]));
    assert!(t.contains("stale run lock") && t.contains(&format!("pid {pid}")), "{t}");
    assert_eq!(std::fs::read_to_string(&lock).unwrap(), "", "a clean exit releases the record");

    // A directory that is not a pwm run directory but holds files pwm writes is refused as is.
    let foreign = d.path().join("foreign");
    std::fs::create_dir_all(foreign.join("checkpoints")).unwrap();
    std::fs::write(foreign.join("config.toml"), "title = \"someone else's\"\n").unwrap();
    let err = refused(train(&cfg, &foreign, &[]));
    assert!(err.contains("not a pwm run directory") && err.contains("config.toml"), "{err}");
    assert_eq!(std::fs::read_to_string(foreign.join("config.toml")).unwrap(), "title = \"someone else's\"\n");
    assert!(!foreign.join("metrics.jsonl").exists() && !foreign.join("pwm.lock").exists());
}

fn step_dir(run: &Path, step: u64) -> std::path::PathBuf {
    run.join(format!("checkpoints/step-{step:08}"))
}

#[test]
fn every_checkpoint_read_is_verified() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 12, 4, "");
    let run = d.path().join("r");
    ok(train(&cfg, &run, &["train.stop_at=8"]));

    // An edited data position in the manifest is caught by the manifest's own checksum.
    let manifest = step_dir(&run, 8).join("manifest.json");
    let original = std::fs::read_to_string(&manifest).unwrap();
    assert!(original.contains("\"cursor\": 64"), "{original}");
    std::fs::write(&manifest, original.replace("\"cursor\": 64", "\"cursor\": 72")).unwrap();
    let inspect = run_pwm(&["ckpt", "inspect", step_dir(&run, 8).to_str().unwrap()]);
    let err = refused(inspect);
    assert!(err.contains("manifest.json") && err.contains("changed after it was written"), "{err}");
    let err = refused(train(&cfg, &run, &["checkpoint.on_corrupt=refuse"]));
    assert!(err.contains("step-00000008") && err.contains("changed"), "{err}");

    // A missing manifest under "refuse" refuses; under "fallback" it is named and skipped.
    std::fs::remove_file(&manifest).unwrap();
    let err = refused(train(&cfg, &run, &["checkpoint.on_corrupt=refuse"]));
    assert!(err.contains("step-00000008") && err.contains("no readable manifest"), "{err}");
    std::fs::write(&manifest, &original).unwrap();

    // Checkpoints are ordered by the step their manifest records, not by directory name.
    std::fs::rename(step_dir(&run, 4), step_dir(&run, 50)).unwrap();
    let t = ok(train(&cfg, &run, &["train.stop_at=10"]));
    assert!(t.contains("resumed from") && t.contains("step-00000008 (step 8)"), "{t}");

    std::fs::remove_file(step_dir(&run, 10).join("manifest.json")).unwrap();
    let t = ok(train(&cfg, &run, &["train.stop_at=9"]));
    assert!(t.contains("skipping damaged checkpoint") && t.contains("step-00000010") && t.contains("(step 8)"), "{t}");
}

#[test]
fn every_value_is_validated() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 10, 0, "");
    let cases: &[(&str, &str)] = &[
        ("model.num_heads=0", "model.num_heads"),
        ("model.hidden_size=0", "model.hidden_size"),
        ("model.num_heads=3", "model.num_heads"),
        ("model.seq_len=0", "model.seq_len"),
        ("model.dropout=1.5", "model.dropout"),
        ("model.dropout=-0.1", "model.dropout"),
        ("train.batch_size=1000000000", "train.batch_size"),
        ("run.threads=100000", "run.threads"),
        ("logging.level=\"verbose\"", "logging.level"),
        ("logging.profile_steps=[5, 50]", "logging.profile_steps"),
    ];
    for (set, key) in cases {
        let o = train(&cfg, &d.path().join("x"), &[set]);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(!o.status.success(), "{set} should be refused");
        assert!(err.contains(key) && err.contains("engine.toml"), "{set}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{set}: not one line: {err}");
        assert!(!err.contains("panicked"), "{set}: {err}");
    }
    let empty = d.path().join("empty.toml");
    std::fs::write(&empty, "# nothing here\n").unwrap();
    let o = train(&empty, &d.path().join("y"), &[]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success() && err.contains("empty.toml") && err.contains("empty") && err.trim().lines().count() == 1, "{err}");
    assert!(!d.path().join("y").exists(), "an empty config trained the defaults");
}

#[test]
fn resume_reports_changes_refuses_meaningless_ones_and_rewinds_cleanly() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 12, 4, "");
    let run = d.path().join("r");
    ok(train(&cfg, &run, &["checkpoint.keep=2"]));
    assert!(step_dir(&run, 8).exists() && step_dir(&run, 12).exists() && !step_dir(&run, 4).exists());

    // A head count keeps every shape, yet the weights mean something else: refused unless allowed.
    let err = refused(train(&cfg, &run, &["checkpoint.keep=2", "model.num_heads=4", "train.steps=14"]));
    assert!(err.contains("`model.num_heads` 2 -> 4") && err.contains("checkpoint.allow_changes"), "{err}");
    // A learning-rate change is logged with the old and new values (the run is complete, so
    // nothing trains).
    let t = ok(train(&cfg, &run, &["checkpoint.keep=2", "optim.lr=0.002"]));
    assert!(t.contains("config changed") && t.contains("`optim.lr` 0.003 -> 0.002"), "{t}");

    // Rewind to step 8 and stop at 10: the rewound-to checkpoint survives pruning, the newer
    // ones are set aside, and a plain start resumes the rewound branch.
    let rewind = ["checkpoint.keep=2", "checkpoint.resume_step=8", "train.stop_at=10"];
    let t = ok(train(&cfg, &run, &rewind));
    assert!(t.contains("moved the newer checkpoints"), "{t}");
    assert!(step_dir(&run, 8).exists() && step_dir(&run, 10).exists() && !step_dir(&run, 12).exists());
    let t = ok(train(&cfg, &run, &["checkpoint.keep=2"]));
    assert!(t.contains("step-00000010 (step 10)"), "{t}");
}

#[test]
fn replayed_steps_are_logged_once_and_small_edges_are_clear() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 8, 4, "");
    let run = d.path().join("r");
    ok(train(&cfg, &run, &[]));
    // Rewinding to step 4 replays steps 5..8: metrics.jsonl and TensorBoard hold each step once.
    ok(train(&cfg, &run, &["checkpoint.resume_step=4"]));
    let steps: Vec<u64> = losses(&run).into_iter().map(|(s, _)| s).collect();
    assert_eq!(steps, (1..=8).collect::<Vec<_>>());
    let out = run_python("tensorboard_read.py", &[run.join("tb").to_str().unwrap()]);
    // TensorBoard's reader warns on stderr when it purges; the JSON is the line on stdout.
    let v: serde_json::Value = serde_json::from_str(out.lines().find(|l| l.starts_with('{')).unwrap()).unwrap();
    let tb_steps: Vec<u64> = v["scalars"]["train/loss"].as_array().unwrap().iter().map(|e| e[0].as_u64().unwrap()).collect();
    assert_eq!(tb_steps, (1..=8).collect::<Vec<_>>());

    // train.steps below the checkpoint's step is a clear refusal; equal to it, nothing to train.
    let err = refused(train(&cfg, &run, &["train.steps=4"]));
    assert!(err.contains("step 8, past train.steps = 4"), "{err}");
    let t = ok(train(&cfg, &run, &[]));
    assert!(t.contains("nothing to train") && !t.contains("NaN"), "{t}");

    // `pwm ckpt inspect | head`: a reader that closes the pipe early is no panic.
    let mut child = pwm().args(["ckpt", "inspect", run.to_str().unwrap()]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success() && !err.contains("panicked"), "{err}");
}

fn have_mpirun() -> bool {
    let found = std::process::Command::new("mpirun").arg("--version").output().is_ok_and(|o| o.status.success());
    if !found {
        eprintln!("skipped: mpirun is not on PATH (install openmpi-bin)");
    }
    found
}

/// Two ranks (MPMD) of `pwm train`, each with its own --set options.
fn mpirun_two(cfg: &Path, run: &Path, rank0: &str, rank1: &str) -> Output {
    let mut cmd = std::process::Command::new("mpirun");
    cmd.args(["--allow-run-as-root", "--oversubscribe", "-x", "RUST_LOG"]);
    for (i, set) in [rank0, rank1].iter().enumerate() {
        if i == 1 {
            cmd.arg(":");
        }
        cmd.args(["-np", "1"]).arg(pwm_binary()).args(train_args(cfg, run, &[*set, "dist.timeout_s=60"]));
    }
    cmd.env("RUST_LOG", "info").output().unwrap()
}

#[test]
fn ranks_with_different_configs_stop_before_they_start() {
    if !have_mpirun() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 4, 0, "");
    for (a, b, key) in [("model.hidden_size=32", "model.hidden_size=64", "`model.hidden_size` is 64 on rank 1 but 32 on rank 0"), ("optim.lr=0.003", "optim.lr=0.001", "`optim.lr` is 0.001 on rank 1 but 0.003 on rank 0")] {
        let o = mpirun_two(&cfg, &d.path().join("r"), a, b);
        let t = text(&o);
        assert!(!o.status.success(), "{a} / {b} trained:\n{t}");
        assert!(t.contains("different configs") && t.contains(key), "{a} / {b}:\n{t}");
        assert!(!t.contains("free()") && !t.contains("died or hung"), "{t}");
    }
}

#[test]
fn a_failed_save_on_a_full_disk_cleans_up_and_the_next_start_works() {
    let ok_unshare = std::process::Command::new("unshare").args(["-m", "true"]).status().is_ok_and(|s| s.success());
    if !ok_unshare {
        eprintln!("skipped: needs `unshare -m` (root or user namespaces) to mount a small tmpfs as a full disk");
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 12, 4, "");
    let disk = d.path().join("disk");
    std::fs::create_dir_all(&disk).unwrap();
    let script = repo_file("tests/faults/disk_full.sh");
    let o = std::process::Command::new("unshare").args(["-m", "bash"]).arg(&script).arg(&disk).arg(pwm_binary()).arg(&cfg).output().unwrap();
    let t = text(&o);
    if o.status.code() == Some(77) {
        eprintln!("skipped: {t}");
        return;
    }
    assert!(o.status.success(), "disk-full trial failed:\n{t}");
    assert!(t.contains("save failed: No space left on device") && t.contains("no temporaries left") && t.contains("refused before the first step") && t.contains("resumed and finished"), "{t}");
}

const SIGBUS_SCENARIO: &str = "PWM_SIGBUS_SCENARIO";

/// Run by `a_truncated_mapped_file_is_named_not_a_bare_sigbus` in a child process.
#[test]
fn sigbus_entry_point() {
    let Ok(path) = std::env::var(SIGBUS_SCENARIO) else { return };
    let file = pwm::io::safetensors::SafetensorsFile::open(Path::new(&path)).unwrap();
    std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(0).unwrap();
    let _ = file.raw("a"); // touches the vanished pages
    std::process::exit(0);
}

#[test]
fn a_truncated_mapped_file_is_named_not_a_bare_sigbus() {
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("shard-00000.safetensors");
    pwm::io::safetensors::save(&path, &[("a".into(), tch::Tensor::zeros([1 << 16], (tch::Kind::Float, tch::Device::Cpu)))], None).unwrap();
    let o = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["sigbus_entry_point", "--exact", "--nocapture", "--test-threads=1"])
        .env(SIGBUS_SCENARIO, &path)
        .output()
        .unwrap();
    let t = text(&o);
    assert_eq!(o.status.code(), Some(135), "{t}");
    assert!(t.contains("SIGBUS") && t.contains(path.to_str().unwrap()) && t.contains("truncated"), "{t}");
}
