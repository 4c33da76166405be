//! Multi-process tests of the communicator under `mpirun -np 2` (CPU, MPI back-end).
//!
//! Each test launches this very test binary under mpirun with `PWM_DIST_SCENARIO` set and the
//! filter `rank_entry_point`, so each rank runs [`rank_entry_point`] as the MPI program; run
//! normally (no scenario set) that entry point does nothing. Tests skip, with a printed reason,
//! only when `mpirun` is not on PATH. Built without the `mpi` feature, the collectives test
//! checks instead that a 2-rank launch fails with a clear error.

use pwm::config::DistConfig;
use pwm::dist::{self, Communicator};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tch::{Device, Kind, Tensor};

const SCENARIO: &str = "PWM_DIST_SCENARIO";

fn have_mpirun() -> bool {
    let found = Command::new("mpirun").arg("--version").stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok();
    if !found {
        eprintln!("skipped: mpirun is not on PATH (install openmpi-bin)");
    }
    found
}

struct Outcome {
    code: Option<i32>,
    output: String,
    elapsed: Duration,
}

/// Runs `scenario` on 2 ranks; kills mpirun if it is still running after `limit`.
fn mpirun2(scenario: &str, limit: Duration) -> Outcome {
    let exe = std::env::current_exe().unwrap();
    let t0 = Instant::now();
    let mut child = Command::new("mpirun")
        .args(["--allow-run-as-root", "--oversubscribe", "-np", "2", "-x", SCENARIO, "-x", "RUST_BACKTRACE"])
        .arg(exe)
        .args(["rank_entry_point", "--exact", "--nocapture", "--test-threads=1"])
        .env(SCENARIO, scenario)
        .env("RUST_BACKTRACE", "0")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cannot start mpirun");
    let (mut out, mut err) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let readers = [
        std::thread::spawn(move || std::io::read_to_string(&mut out).unwrap_or_default()),
        std::thread::spawn(move || std::io::read_to_string(&mut err).unwrap_or_default()),
    ];
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let elapsed = t0.elapsed();
    let output = readers.into_iter().map(|r| r.join().unwrap()).collect::<Vec<_>>().join("\n--- stderr ---\n");
    assert!(status.is_some(), "scenario {scenario}: mpirun still running after {limit:?}; output:\n{output}");
    Outcome { code: status.unwrap().code(), output, elapsed }
}

fn config(timeout_s: f64) -> DistConfig {
    DistConfig { timeout_s, ..Default::default() }
}

/// The MPI program of the tests (a no-op unless launched by one of them).
#[test]
fn rank_entry_point() {
    let Ok(scenario) = std::env::var(SCENARIO) else { return };
    let timeout = if matches!(scenario.as_str(), "collectives" | "error") { 30.0 } else { 2.0 };
    let comm = match dist::from_environment(&config(timeout)) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("rank setup failed: {e:#}");
            std::process::exit(3);
        }
    };
    assert_eq!(comm.world_size(), 2);
    let rank = comm.rank();
    match scenario.as_str() {
        "collectives" => {
            println!("rank {rank}: {}", dist::check_collectives(comm.as_ref(), Device::Cpu).unwrap());
            let recs = dist::bench_comm(comm.as_ref(), Device::Cpu, &[1 << 16, 1 << 20], 3).unwrap();
            assert!(recs.iter().all(|r| r["backend"] == "mpi" && r["world_size"] == 2 && r["busbw_GBps"].as_f64().unwrap() > 0.0));
            if rank == 0 {
                for r in recs {
                    println!("{r}");
                }
            }
            println!("RANK_DONE {rank}");
        }
        "hang" | "die" => {
            comm.barrier().unwrap();
            if rank == 1 {
                if scenario == "die" {
                    // SIGKILL cannot be caught: the rank vanishes as in a crash or an OOM kill.
                    let _ = Command::new("kill").args(["-KILL", &std::process::id().to_string()]).status();
                }
                std::thread::sleep(Duration::from_secs(120));
            }
            let mut grads = Tensor::ones([1000], (Kind::Float, Device::Cpu));
            dist::all_reduce_buckets(comm.as_ref(), &mut grads, 1 << 20).unwrap();
            println!("rank {rank}: all-reduce returned, which it must not");
        }
        "error" => {
            if rank == 1 {
                dist::fail_job(comm.as_ref(), &anyhow::anyhow!("data shard 7 is missing"));
            }
            comm.barrier().unwrap();
            println!("rank {rank}: barrier returned, which it must not");
        }
        other => panic!("unknown scenario {other}"),
    }
}

#[test]
fn two_ranks_compute_every_collective_exactly() {
    if !have_mpirun() {
        return;
    }
    let o = mpirun2("collectives", Duration::from_secs(120));
    eprintln!("collectives: ended in {:?} with code {:?}", o.elapsed, o.code);
    if cfg!(feature = "mpi") {
        assert_eq!(o.code, Some(0), "output:\n{}", o.output);
        for r in 0..2 {
            assert!(o.output.contains(&format!("rank {r}: mpi: all collectives correct on 2 ranks")), "output:\n{}", o.output);
            assert!(o.output.contains(&format!("RANK_DONE {r}")), "output:\n{}", o.output);
        }
        assert!(o.output.contains("\"bench\":\"comm\""), "no benchmark records:\n{}", o.output);
    } else {
        assert_ne!(o.code, Some(0), "a 2-rank launch without the mpi feature must fail:\n{}", o.output);
        assert!(o.output.contains("built without MPI"), "output:\n{}", o.output);
    }
}

#[cfg(feature = "mpi")]
#[test]
fn a_hung_rank_makes_the_others_exit_with_a_clear_error() {
    if !have_mpirun() {
        return;
    }
    let o = mpirun2("hang", Duration::from_secs(60));
    let line = "rank 0: collective all_reduce (bucket 1 of 1) did not complete within 2 s; a rank died or hung";
    assert_ne!(o.code, Some(0), "output:\n{}", o.output);
    assert!(o.output.contains(line), "missing the watchdog line; output:\n{}", o.output);
    // 2 s timeout + watchdog period + mpirun start/teardown (generous for a loaded CI machine).
    assert!(o.elapsed < Duration::from_secs(20), "took {:?}; output:\n{}", o.elapsed, o.output);
    eprintln!("hang: ended in {:?} with code {:?}", o.elapsed, o.code);
}

#[cfg(feature = "mpi")]
#[test]
fn a_killed_rank_ends_the_job_with_a_clear_error() {
    if !have_mpirun() {
        return;
    }
    let o = mpirun2("die", Duration::from_secs(60));
    assert_ne!(o.code, Some(0), "output:\n{}", o.output);
    // Either mpirun noticed the death and tore the job down, or rank 0's watchdog fired first.
    let clear = o.output.contains("did not complete within 2 s") || o.output.contains("signal 9") || o.output.contains("Killed");
    assert!(clear, "no clear error; output:\n{}", o.output);
    assert!(!o.output.contains("all-reduce returned"), "output:\n{}", o.output);
    assert!(o.elapsed < Duration::from_secs(20), "took {:?}; output:\n{}", o.elapsed, o.output);
    eprintln!("die: ended in {:?} with code {:?}", o.elapsed, o.code);
}

#[cfg(feature = "mpi")]
#[test]
fn an_error_on_one_rank_ends_the_job_at_once() {
    if !have_mpirun() {
        return;
    }
    let o = mpirun2("error", Duration::from_secs(60));
    assert_ne!(o.code, Some(0), "output:\n{}", o.output);
    assert!(o.output.contains("rank 1: error: data shard 7 is missing"), "output:\n{}", o.output);
    assert!(!o.output.contains("barrier returned"), "output:\n{}", o.output);
    // MPI_Abort, not the 30 s watchdog, ended it.
    assert!(o.elapsed < Duration::from_secs(20), "took {:?}; output:\n{}", o.elapsed, o.output);
    eprintln!("error: ended in {:?} with code {:?}", o.elapsed, o.code);
}

#[test]
fn single_process_without_launcher() {
    if dist::launcher_world_size().is_some() {
        return; // under mpirun: rank_entry_point's business
    }
    let comm = dist::from_environment(&config(5.0)).unwrap();
    assert_eq!((comm.backend(), comm.rank(), comm.world_size()), ("single", 0, 1));
    let _: &dyn Communicator = comm.as_ref();
}
