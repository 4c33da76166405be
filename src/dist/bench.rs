//! `pwm bench comm`: all-reduce bandwidth of the chosen back-end, reported as nccl-tests does.
//!
//! algbw = bytes / time; busbw = algbw · 2(W−1)/W, the bytes each rank's link must carry in a
//! ring all-reduce, comparable across world sizes and with the link's peak. Time is the mean
//! over `iters` calls after one warm-up call, the slowest rank's (every rank measures; the
//! maximum is taken), with a device synchronisation before the clock stops on CUDA. The
//! warm-up result is checked (each element must equal the world size), so a fast but wrong
//! back-end cannot report a number.

use super::Communicator;
use anyhow::{ensure, Context, Result};
use serde_json::{json, Value};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// 1 MiB to 1 GiB in steps of ×4.
pub fn default_bench_sizes() -> Vec<usize> {
    (0..6).map(|i| (1usize << 20) << (2 * i)).collect()
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Benchmarks an f32 all-reduce for each size in `sizes_bytes` (rounded down to whole f32s);
/// returns one JSON record per size (every rank gets the same records). Rank 0 prints a
/// progress line per size on stderr; the caller prints the records.
pub fn bench_comm(comm: &dyn Communicator, device: Device, sizes_bytes: &[usize], iters: usize) -> Result<Vec<Value>> {
    ensure!(iters > 0, "bench comm: iters must be positive");
    let world = comm.world_size();
    let mut out = Vec::with_capacity(sizes_bytes.len());
    for &bytes in sizes_bytes {
        let numel = (bytes / 4).max(1);
        let bytes = numel * 4;
        let mut t = Tensor::f_ones([numel as i64], (Kind::Float, device)).with_context(|| format!("bench comm: cannot allocate {bytes} bytes on {device:?}"))?;
        comm.all_reduce_sum(&mut t)?;
        let expect = world as f64;
        let (lo, hi) = (t.f_min()?.double_value(&[]), t.f_max()?.double_value(&[]));
        ensure!(lo == expect && hi == expect, "bench comm: all-reduce of ones over {world} ranks gave values in [{lo}, {hi}], expected {expect}");
        let _ = t.f_zero_()?; // zeros stay finite however many sums follow
        comm.barrier()?;
        sync(device);
        let t0 = Instant::now();
        for _ in 0..iters {
            comm.all_reduce_sum(&mut t)?;
        }
        sync(device);
        let mine = t0.elapsed().as_secs_f64() / iters as f64;
        let times = comm.all_gather_bytes(&mine.to_le_bytes())?;
        // A nanosecond floor keeps the single-process numbers finite (JSON has no infinity).
        let secs = times.iter().filter_map(|b| b.as_slice().try_into().ok().map(f64::from_le_bytes)).fold(mine, f64::max).max(1e-9);
        let algbw = bytes as f64 / secs / 1e9;
        let busbw = algbw * 2.0 * (world - 1) as f64 / world as f64;
        let rec = json!({
            "bench": "comm", "op": "all_reduce", "backend": comm.backend(), "device": format!("{device:?}"),
            "world_size": world, "dtype": "f32", "bytes": bytes, "iters": iters,
            "time_us": secs * 1e6, "algbw_GBps": algbw, "busbw_GBps": busbw, "correct": true,
        });
        if comm.rank() == 0 {
            eprintln!("comm all_reduce {:>11} B  {:>10.1} us  algbw {:>8.3} GB/s  busbw {:>8.3} GB/s", bytes, secs * 1e6, algbw, busbw);
        }
        out.push(rec);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dist::SingleProcess;

    #[test]
    fn single_process_bench_reports_fields() -> Result<()> {
        let r = bench_comm(&SingleProcess, Device::Cpu, &[1 << 12, 1 << 14], 2)?;
        assert_eq!(r.len(), 2);
        assert_eq!(r[1]["bytes"], 1 << 14);
        assert_eq!(r[0]["busbw_GBps"], 0.0);
        assert!(r[0]["time_us"].as_f64().unwrap() >= 0.0);
        assert_eq!(default_bench_sizes().last(), Some(&(1usize << 30)));
        Ok(())
    }
}
