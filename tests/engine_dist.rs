//! Data-parallel training through the real binary under `mpirun` (CPU, MPI back-end):
//! 2 ranks × batch B equal 1 rank × 2B (with and without ZeRO-1, with accumulation), a 2-rank
//! checkpoint resumes on 1 and 3 ranks at the same global batch, and on 2 ranks bit-exactly.

mod common;
use common::*;
use std::path::Path;
use std::process::{Command, Output};

fn have_mpirun() -> bool {
    let ok = Command::new("mpirun").arg("--version").output().is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("skipped: mpirun is not on PATH (install openmpi-bin)");
    }
    ok
}

/// `pwm train` on `np` ranks (np = 1 runs without a launcher).
fn train(np: usize, cfg: &Path, run: &Path, sets: &[String]) -> Output {
    let mut args: Vec<String> = vec!["train".into(), "--config".into(), cfg.display().to_string(), "--run-dir".into(), run.display().to_string()];
    for s in sets {
        args.push("--set".into());
        args.push(s.clone());
    }
    let out = if np == 1 {
        pwm().args(&args).output().unwrap()
    } else {
        Command::new("mpirun")
            .args(["--allow-run-as-root", "--oversubscribe", "-np", &np.to_string(), "-x", "RUST_LOG"])
            .arg(env!("CARGO_BIN_EXE_pwm"))
            .args(&args)
            .env("RUST_LOG", "info")
            .output()
            .unwrap()
    };
    assert!(out.status.success(), "np={np} {sets:?} failed:\n{}", text(&out));
    out
}

fn sets(batch: usize, extra: &[&str]) -> Vec<String> {
    let mut v = vec![format!("train.batch_size={batch}"), "model.dropout=0.0".to_string()];
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

/// Fraction of model elements of two checkpoints that differ by more than 1e-5 (relative to
/// the tensor's largest value).
///
/// Why not "all elements": the key bias of attention has an exactly zero true gradient (softmax
/// is invariant to it), so its gradient is pure rounding noise, and Adam turns noise of either
/// sign into ±lr steps. Those few elements legitimately differ between any two summation orders;
/// every other element agrees to ~1e-7.
fn fraction_differing(a: &Path, b: &Path) -> f64 {
    fraction_differing_at(a, b, 1e-5)
}

/// As [`fraction_differing`], with relative tolerance `rel` (0: any difference counts).
fn fraction_differing_at(a: &Path, b: &Path, rel: f64) -> f64 {
    let fa = pwm::io::safetensors::SafetensorsFile::open(&a.join("model.safetensors")).unwrap();
    let fb = pwm::io::safetensors::SafetensorsFile::open(&b.join("model.safetensors")).unwrap();
    let (mut bad, mut all) = (0i64, 0i64);
    for n in fa.names() {
        let (x, y) = (fa.tensor(&n).unwrap(), fb.tensor(&n).unwrap());
        let tol = rel * x.abs().max().double_value(&[]).max(1e-6);
        bad += (&x - &y).abs().gt(tol).sum(tch::Kind::Int64).int64_value(&[]);
        all += x.numel() as i64;
    }
    bad as f64 / all as f64
}

/// Losses and gradient norms of a run, per logged step.
fn curves(run: &Path) -> Vec<(f64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["loss"].as_f64().unwrap(), v["grad_norm"].as_f64().unwrap())
        })
        .collect()
}

#[test]
fn two_ranks_equal_one_rank_with_twice_the_batch() {
    if !have_mpirun() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 6, 0, "");
    let one = d.path().join("one");
    train(1, &cfg, &one, &sets(4, &[]));
    for (name, extra) in [("ddp", vec![]), ("zero1", vec!["dist.zero1=true"])] {
        let two = d.path().join(name);
        train(2, &cfg, &two, &sets(2, &extra));
        let frac = fraction_differing(&one.join("checkpoints/step-00000006"), &two.join("checkpoints/step-00000006"));
        assert!(frac < 0.01, "{name}: {:.2}% of parameters differ between 2 ranks × 2 and 1 rank × 4", frac * 100.0);
        let (ca, cb) = (curves(&one), curves(&two));
        assert_eq!(ca.len(), cb.len());
        for ((la, ga), (lb, gb)) in ca.iter().zip(&cb) {
            assert!((la - lb).abs() < 1e-5 * la.abs() && (ga - gb).abs() < 1e-5 * ga.abs(), "{name}: loss {la} vs {lb}, grad norm {ga} vs {gb}");
        }
    }
}

#[test]
fn reducing_buckets_during_backward_changes_no_bit() {
    if !have_mpirun() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 4, 0, "");
    // Small buckets (many of them) and accumulation: only the last backward of a step reduces.
    let base = ["dist.bucket_mb=0.004", "train.grad_accum=2"];
    let after = d.path().join("after");
    train(2, &cfg, &after, &sets(2, &base));
    let during = d.path().join("during");
    let out = train(2, &cfg, &during, &sets(2, &[base[0], base[1], "dist.overlap_grad_reduce=true"]));
    let t = text(&out);
    assert!(t.contains("gradient buckets are reduced during backward"), "{t}");
    // "… N of M gradient buckets were reduced during backward", once per rank.
    let overlapped: Vec<usize> = t
        .lines()
        .filter_map(|l| l.find(" gradient buckets were reduced during backward").map(|end| l[..end].split_whitespace().rev().nth(2).unwrap().parse().unwrap()))
        .collect();
    assert_eq!(overlapped.len(), 2, "one report per rank:\n{t}");
    assert!(overlapped.iter().all(|&n| n > 0), "no bucket was reduced during backward:\n{t}");
    assert_eq!(losses(&after), losses(&during), "same losses, bit for bit");
    let frac = fraction_differing_at(&after.join("checkpoints/step-00000004"), &during.join("checkpoints/step-00000004"), 0.0);
    assert_eq!(frac, 0.0, "weights must be bit-identical");
}

#[test]
fn two_rank_checkpoint_resumes_on_one_two_and_three_ranks() {
    if !have_mpirun() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 8, 4, "");
    // Global batch 6 throughout: 2 × 3, 1 × 6, 3 × 2.
    let full = d.path().join("full");
    train(2, &cfg, &full, &sets(3, &["dist.zero1=true"]));
    let reference = losses(&full);
    for (np, b) in [(2usize, 3usize), (1, 6), (3, 2)] {
        let run = d.path().join(format!("np{np}"));
        train(2, &cfg, &run, &sets(3, &["dist.zero1=true", "train.stop_at=4"]));
        let out = train(np, &cfg, &run, &sets(b, &["dist.zero1=true"]));
        let t = text(&out);
        assert!(t.contains("resumed from") && t.contains("step-00000004"), "{t}");
        let got = losses(&run);
        assert_eq!(got.len(), 8);
        for ((s, a), (_, b)) in reference.iter().zip(&got).skip(4) {
            if np == 2 {
                assert_eq!(a, b, "step {s}: resume on the same world size must be bit-exact");
            } else {
                assert!((a - b).abs() < 1e-4 * a.abs(), "np={np} step {s}: {a} vs {b}");
            }
        }
    }
}

/// Waits until `run`'s metrics.jsonl has at least `n` lines.

/// Process ids of the `pwm` processes that descend from `root`.
fn pwm_descendants(root: u32) -> Vec<u32> {
    let out = Command::new("ps").args(["-eo", "pid=,ppid=,comm="]).output().unwrap();
    let rows: Vec<(u32, u32, String)> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?, it.next()?.to_string()))
        })
        .collect();
    let mut family = vec![root];
    let mut found = Vec::new();
    while let Some(p) = family.pop() {
        for (pid, ppid, comm) in &rows {
            if *ppid == p {
                family.push(*pid);
                if comm == "pwm" {
                    found.push(*pid);
                }
            }
        }
    }
    found
}

#[test]
fn sigterm_on_one_rank_checkpoints_every_rank_and_exits_zero() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 100000, 0, "");
    for np in [1usize, 2] {
        if np == 2 && !have_mpirun() {
            return;
        }
        let run = d.path().join(format!("np{np}"));
        let mut args: Vec<String> = vec!["train".into(), "--config".into(), cfg.display().to_string(), "--run-dir".into(), run.display().to_string()];
        args.extend(["--set".into(), "train.batch_size=2".into()]);
        let child = if np == 1 {
            pwm().args(&args).stderr(std::process::Stdio::piped()).spawn().unwrap()
        } else {
            Command::new("mpirun")
                .args(["--allow-run-as-root", "--oversubscribe", "-np", "2"])
                .arg(env!("CARGO_BIN_EXE_pwm"))
                .args(&args)
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        };
        wait_for_logged_steps(&run, 3, 30);
        let target = if np == 1 { child.id() } else { *pwm_descendants(child.id()).last().expect("a rank process") };
        assert!(Command::new("kill").args(["-TERM", &target.to_string()]).status().unwrap().success());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "np={np}: exit {:?}\n{err}", out.status);
        assert!(err.contains("preemption signal"), "np={np}: {err}");
        let store = pwm::checkpoint::CheckpointStore::new(&run, 2);
        let (step, dir) = store.list().unwrap().first().cloned().expect("a committed checkpoint");
        pwm::checkpoint::verify(&dir).unwrap();
        assert!((3..100000).contains(&step));
        // The same command resumes (stop it right after via stop_at).
        let mut again = args.clone();
        again.extend(["--set".into(), format!("train.stop_at={}", step + 2)]);
        let o = if np == 1 { pwm().args(&again).output().unwrap() } else { train(2, &cfg, &run, &again[5..].iter().filter(|s| *s != "--set").cloned().collect::<Vec<_>>()) };
        assert!(text(&o).contains(&format!("step-{step:08}")), "np={np}: {}", text(&o));
    }
}
