//! Self-checks of a communicator, runnable on any launch: [`check_collectives`] (every
//! collective against values each rank can compute for itself) and [`nccl_self_test`] (NCCL on
//! one GPU, including the stream-ordering proof the engine relies on).

use super::cuda_rt::cuda;
use super::nccl_lib::nccl;
use super::{all_gather_flat, all_reduce_buckets, reduce_scatter_flat, shard_size, watchdog, Communicator, NcclComm, SingleProcess};
use anyhow::{bail, ensure, Context, Result};
use std::time::{Duration, Instant};
use tch::{Device, Kind, Tensor};

fn expect_equal(what: &str, got: &Tensor, want: &Tensor) -> Result<()> {
    let (g, w) = (got.f_to_device(Device::Cpu)?.f_to_kind(Kind::Double)?, want.f_to_device(Device::Cpu)?.f_to_kind(Kind::Double)?);
    ensure!(g.size() == w.size(), "{what}: shape {:?}, expected {:?}", g.size(), w.size());
    if !g.equal(&w) {
        let bad = g.f_ne_tensor(&w)?.f_nonzero()?;
        let i = bad.int64_value(&[0, 0]);
        let (gv, wv) = (g.f_view([-1])?.double_value(&[i]), w.f_view([-1])?.double_value(&[i]));
        bail!("{what}: {} wrong elements, first at {i}: got {gv}, expected {wv}", bad.size()[0]);
    }
    Ok(())
}

/// Runs every collective of `comm` on tensors on `device` and checks each result exactly;
/// returns a one-line summary. Every rank must call it (it is collective).
pub fn check_collectives(comm: &dyn Communicator, device: Device) -> Result<String> {
    let (w, r) = (comm.world_size() as i64, comm.rank() as i64);
    let opt = |k: Kind| (k, device);
    let tri = w * (w - 1) / 2; // sum of ranks

    // all-reduce, every supported kind: arange + 1000·rank sums to W·arange + 1000·Σrank.
    for kind in [Kind::Float, Kind::Double, Kind::Int64, Kind::BFloat16, Kind::Half] {
        let n = if matches!(kind, Kind::BFloat16 | Kind::Half) { 16 } else { 1000 };
        let scale = if matches!(kind, Kind::BFloat16 | Kind::Half) { 1 } else { 1000 };
        let base = Tensor::f_arange(n, opt(kind))?;
        let mut t = (&base + scale * r).f_to_kind(kind)?;
        comm.all_reduce_sum(&mut t)?;
        expect_equal(&format!("all_reduce {kind:?}"), &t, &(&base * w + scale * tri))?;
    }
    // The deferred all-reduce (gradient buckets during backward) gives the same sums once
    // waited for; a strided view takes its blocking fallback.
    let base = Tensor::f_arange(1000, opt(Kind::Float))?;
    let mut t = &base + 1000 * r;
    comm.all_reduce_sum_deferred(&mut t)?;
    comm.wait_deferred()?;
    expect_equal("all_reduce_sum_deferred", &t, &(&base * w + 1000 * tri))?;
    // A non-contiguous view is reduced through a staged copy and written back into place.
    let grid = Tensor::f_zeros([4, 3], opt(Kind::Float))?.f_add_scalar(r + 1)?;
    let mut col = grid.f_narrow(1, 1, 1)?;
    comm.all_reduce_sum(&mut col)?;
    let want = Tensor::f_from_slice(&[r + 1, w * (w + 1) / 2, r + 1])?.f_repeat([4])?.f_view([4, 3])?;
    expect_equal("all_reduce of a strided view", &grid, &want)?;
    // Buckets: 1000 f32 in buckets of 64 elements (16 buckets, the last one short).
    let base = Tensor::f_arange(1000, opt(Kind::Float))?;
    let mut flat = &base + r;
    all_reduce_buckets(comm, &mut flat, 256)?;
    expect_equal("all_reduce_buckets", &flat, &(&base * w + tri))?;

    // reduce-scatter: input[i] = i + rank; this rank's chunk sums to W·(r·S + j) + Σrank.
    let s = 37;
    let input = Tensor::f_arange(w * s, opt(Kind::Float))?.f_add_scalar(r)?;
    let mut out = Tensor::f_zeros([s], opt(Kind::Float))?;
    comm.reduce_scatter_sum(&input, &mut out)?;
    expect_equal("reduce_scatter", &out, &((Tensor::f_arange(s, opt(Kind::Float))? + r * s) * w + tri))?;
    // all-gather, f32 and bf16 (moved as raw 16-bit words): chunk q is rank q's input.
    for kind in [Kind::Float, Kind::BFloat16] {
        let mine = (Tensor::f_arange(s, opt(Kind::Float))? + 100 * r).f_to_kind(kind)?;
        let mut all = Tensor::f_zeros([w * s], opt(kind))?;
        comm.all_gather(&mine, &mut all)?;
        let want = Tensor::f_arange(w * s, opt(Kind::Float))?;
        let want = (&want.f_remainder(s)? + (want.f_floor_divide_scalar(s)? * 100)).f_to_kind(kind)?;
        expect_equal(&format!("all_gather {kind:?}"), &all, &want)?;
    }
    // broadcast from the last rank.
    let root = comm.world_size() - 1;
    let mut b = Tensor::f_full([5, 7], (r * 10) as f64, opt(Kind::Float))?;
    comm.broadcast(&mut b, root)?;
    expect_equal("broadcast", &b, &Tensor::f_full([5, 7], (root * 10) as f64, opt(Kind::Float))?)?;

    // ZeRO-1 over an odd-sized buffer: N = 11 elements padded to W·S.
    let n = 11;
    let sh = shard_size(n, comm.world_size()) as i64;
    let grads = Tensor::f_zeros([w * sh], opt(Kind::Float))?;
    grads.f_narrow(0, 0, n as i64)?.f_copy_(&(Tensor::f_arange(n as i64, opt(Kind::Float))? + r))?;
    let mut shard = Tensor::f_zeros([sh], opt(Kind::Float))?;
    reduce_scatter_flat(comm, &grads, &mut shard)?;
    let mut params = Tensor::f_full([w * sh], -1.0, opt(Kind::Float))?;
    params.f_narrow(0, r * sh, sh)?.f_copy_(&shard)?;
    all_gather_flat(comm, &mut params)?;
    let want = Tensor::f_zeros([w * sh], opt(Kind::Float))?;
    want.f_narrow(0, 0, n as i64)?.f_copy_(&(Tensor::f_arange(n as i64, opt(Kind::Float))? * w + tri))?;
    expect_equal("ZeRO-1 reduce_scatter_flat + all_gather_flat", &params, &want)?;

    // Host payloads.
    let sums = comm.all_reduce_f64(&[r as f64, 1.0, 0.25])?;
    ensure!(sums == vec![tri as f64, w as f64, 0.25 * w as f64], "all_reduce_f64: got {sums:?}");
    let payloads = comm.all_gather_bytes(&vec![r as u8; r as usize])?;
    for (q, p) in payloads.iter().enumerate() {
        ensure!(*p == vec![q as u8; q], "all_gather_bytes: rank {q}'s payload came back as {p:?}");
    }
    ensure!(payloads.len() == w as usize, "all_gather_bytes: {} payloads for {w} ranks", payloads.len());
    comm.barrier()?;
    Ok(format!("{}: all collectives correct on {w} ranks ({device:?})", comm.backend()))
}

/// Builds a tensor through a long chain of kernels (about `chain` 4096² matrix products), so the
/// last write to it lands long after the host queued everything.
fn slow_producer(chain: usize) -> Result<Tensor> {
    let m = Tensor::f_randn([4096, 4096], (Kind::Float, Device::Cuda(0)))?;
    let mut a = m.shallow_clone();
    for _ in 0..chain {
        // /64 ≈ 1/√4096 keeps the magnitude near one; tanh at the end keeps it finite.
        a = a.f_matmul(&m)?.f_div_scalar(64.0)?;
    }
    Ok(a.f_tanh()?.f_view([-1])?)
}

/// NCCL on GPU 0 with one rank: every collective checked (CPU tensors staged through the GPU),
/// NCCL against the CPU result on the same tensor, and the stream-ordering proof: a tensor
/// written by a long kernel chain is all-gathered (an out-of-place copy, so a read before the
/// chain finishes would show) with no synchronisation in between. A negative control runs the
/// same on a stream that is not ordered with libtorch's and reports whether it saw stale data
/// (it should: that shows the ordering check can fail). Returns a report of several lines.
pub fn nccl_self_test() -> Result<String> {
    let lib = nccl()?;
    let rt = cuda()?;
    ensure!(tch::Cuda::is_available(), "CUDA is not available to libtorch here (no GPU, or a binary without libtorch_cuda)");
    let mut report = vec![format!("library: NCCL {} from {}", lib.version()?, lib.origin)];
    let comm = NcclComm::single(0, 120.0)?;
    let gpu = Device::Cuda(0);
    report.push(check_collectives(&comm, gpu)?);
    report.push(check_collectives(&comm, Device::Cpu).context("CPU tensors staged through NCCL")?);

    // NCCL result against the CPU result on the same tensor.
    for kind in [Kind::Float, Kind::BFloat16] {
        let x = Tensor::f_randn([1 << 20], (Kind::Float, gpu))?.f_to_kind(kind)?;
        let (mut on_gpu, mut on_cpu) = (x.f_detach_copy()?, x.f_to_device(Device::Cpu)?);
        comm.all_reduce_sum(&mut on_gpu)?;
        SingleProcess.all_reduce_sum(&mut on_cpu)?;
        expect_equal(&format!("NCCL vs CPU all_reduce {kind:?}"), &on_gpu, &on_cpu)?;
    }
    report.push("NCCL all-reduce equals the CPU result (f32, bf16)".into());

    // Stream ordering.
    let chain = 40;
    tch::Cuda::synchronize(0);
    let t0 = Instant::now();
    let warm = slow_producer(chain)?;
    tch::Cuda::synchronize(0);
    let chain_ms = t0.elapsed().as_secs_f64() * 1e3;
    let n = warm.numel() as i64;
    let src = Tensor::f_full([n], -1.0, (Kind::Float, gpu))?;
    let mut dst = Tensor::f_full([n], -2.0, (Kind::Float, gpu))?;
    tch::Cuda::synchronize(0);
    let t_queue = Instant::now();
    src.shallow_clone().f_copy_(&slow_producer(chain)?)?;
    comm.all_gather(&src, &mut dst)?; // queued right behind the chain: no synchronisation
    let doubled = dst.f_mul_scalar(2.0)?; // a libtorch kernel right behind NCCL
    let queued_ms = t_queue.elapsed().as_secs_f64() * 1e3;
    tch::Cuda::synchronize(0);
    ensure!(src.f_ne(-1.0)?.f_all()?.int64_value(&[]) == 1, "ordering test: the producer chain did not write its output");
    expect_equal("ordering: NCCL read the producer's output", &dst, &src)?;
    expect_equal("ordering: the next kernel read NCCL's output", &doubled, &src.f_mul_scalar(2.0)?)?;
    report.push(format!(
        "stream ordering: correct ({n} f32 all-gathered behind a {chain_ms:.0} ms kernel chain; host queued everything in {queued_ms:.1} ms)"
    ));

    // The same through the communication stream of the deferred reductions: it must wait for
    // the producer, and the kernel after `wait_deferred` for it.
    let src3 = Tensor::f_full([n], -1.0, (Kind::Float, gpu))?;
    let mut dst3 = Tensor::f_full([n], -2.0, (Kind::Float, gpu))?;
    tch::Cuda::synchronize(0);
    src3.shallow_clone().f_copy_(&slow_producer(chain)?)?;
    comm.all_gather_deferred(&src3, &mut dst3)?;
    comm.wait_deferred()?;
    let doubled3 = dst3.f_mul_scalar(2.0)?;
    tch::Cuda::synchronize(0);
    expect_equal("side-stream ordering: NCCL read the producer's output", &dst3, &src3)?;
    expect_equal("side-stream ordering: the kernel after wait_deferred read NCCL's output", &doubled3, &src3.f_mul_scalar(2.0)?)?;
    report.push("communication stream (deferred reductions): ordered after the producer and before the next kernel".into());

    // Negative control on a non-blocking stream.
    let side = rt.create_non_blocking_stream()?;
    let src2 = Tensor::f_full([n], -1.0, (Kind::Float, gpu))?;
    let mut dst2 = Tensor::f_full([n], -2.0, (Kind::Float, gpu))?;
    tch::Cuda::synchronize(0);
    src2.shallow_clone().f_copy_(&slow_producer(chain)?)?;
    let control = comm.all_gather_on(&src2, &mut dst2, side);
    rt.synchronize(side)?;
    tch::Cuda::synchronize(0);
    rt.destroy_stream(side);
    control?;
    let stale = dst2.f_eq(-1.0)?.f_sum(Kind::Int64)?.int64_value(&[]);
    report.push(if stale > 0 {
        format!("negative control (NCCL on an unordered stream): {stale} of {n} elements stale, so the ordering check can fail")
    } else {
        "negative control (NCCL on an unordered stream): no stale data seen this time (inconclusive)".into()
    });

    // The watchdog reaped every completed NCCL call (its event probes work).
    let dog = watchdog::global().context("NCCL communicator without a watchdog")?;
    let t0 = Instant::now();
    while dog.in_flight() > 0 && t0.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    ensure!(dog.in_flight() == 0, "watchdog still tracks {} finished NCCL calls", dog.in_flight());
    report.push("watchdog: every NCCL call's completion event was seen".into());
    Ok(report.join("\n"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn single_process_passes_the_collective_check() {
        let msg = check_collectives(&SingleProcess, Device::Cpu).unwrap();
        assert!(msg.contains("correct on 1 ranks"), "{msg}");
    }

    #[test]
    fn nccl_self_test_without_gpu_is_an_error_not_a_panic() {
        if tch::Cuda::is_available() {
            return;
        }
        let e = nccl_self_test().unwrap_err();
        eprintln!("expected error: {e:#}");
    }
}
