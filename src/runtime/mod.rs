//! Process plumbing, a leaf every layer may use: the device (`run.device`, the CUDA device's
//! name), the parameter dtype, threads and determinism, per-step seeding and a well-mixed hash,
//! the preemption signal flag, peak host memory, CUDA graphs ([`cuda_graph`]), gradient-ready
//! hooks ([`grad_hooks`]), the fused CUDA kernels compiled into the binary ([`fused_ops`]) and
//! attention for prefix-shaped layouts without a mask ([`prefix_attention`], and the bounded
//! flash kernel [`bounded_attention`]), and the decode steps' split-key attention
//! ([`decode_attention`]), greedy text head ([`greedy_head`]) and few-row GEMM ([`row_gemv`]),
//! and the linear layer whose backward accumulates into the flat gradient buffer
//! ([`linear_grad`]), with the MLP's GELU in its GEMMs' epilogues ([`gelu_gemm`]), and the
//! losses' per-row cross-entropy in one kernel each way ([`cross_entropy`]), and the gate that
//! orders the next forward after an optimizer step still running beside it ([`param_gate`]).

pub mod bounded_attention;
pub mod cross_entropy;
pub mod cuda_graph;
pub mod decode_attention;
pub mod fused_ops;
pub mod gelu_gemm;
pub mod grad_hooks;
pub mod greedy_head;
pub mod linear_grad;
pub mod param_gate;
pub mod prefix_attention;
pub mod row_gemv;

use crate::config::{DeviceSetting, Precision, RunConfig};
use anyhow::{bail, Result};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use tch::{Device, Kind, Tensor};

/// The text of a NUL-terminated message a C++ shim wrote into `buf` (csrc/shim_error.h), for
/// the error the Rust side reports.
pub(crate) fn shim_message(buf: &[u8]) -> String {
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

/// A performance A/B switch read from the environment at each use (tests and benchmarks flip
/// them within one process): unset gives `default`, `0` turns it off, any other value on.
/// `PWM_CUDA_GRAPHS`, `PWM_PACK_MLP`, `PWM_PACK_OUTPUT`, `PWM_DECODE_KERNEL`, `PWM_DECODE_MMA`,
/// `PWM_DECODE_QKV`, `PWM_DECODE_GELU`, `PWM_RESIDUAL_NORM`, `PWM_TRAIN_RESIDUAL_NORM`,
/// `PWM_GREEDY_HEAD`, `PWM_ROW_GEMV`, `PWM_GRAD_INTO_SLOT`, `PWM_SHARED_INPUT_GRAD`,
/// `PWM_SHARED_INPUT_MLP`, `PWM_ALIGN_ROWS`, `PWM_PREFILL_SPANS`, `PWM_FUSED_CE` and
/// `PWM_DEFER_GRAD_ZERO` default to
/// on, `PWM_DECODE_ONE_ROW` and `PWM_ROW_MMA` to off (docs/ATTENTION.md). The kernels' own switches
/// (`PWM_GELU_EPILOGUE`, `PWM_PDL`, `PWM_BIAS_COLUMN_SUM`, ...) are read in `csrc/`.
pub fn env_switch(name: &str, default: bool) -> bool {
    std::env::var(name).map_or(default, |v| v != "0")
}

/// `t`, a host tensor, on `device`. On CUDA the copy does not block: it queues on the current
/// stream and the host carries on. A blocking copy (libtorch's default) waits until the device
/// has drained the stream, and the GPU then idles while the host catches up with its launches:
/// each training forward made one such copy (the bounded kernel's key bounds), 0.6-0.7 ms of
/// idle device a step in round 34's trace (benches/RESULTS.md). The source is pageable memory,
/// which CUDA copies to a staging buffer before `cudaMemcpyAsync` returns, so `t` may be dropped
/// at once; pinned memory would skip that copy, but tch can only ask for it through a
/// deprecated argument that libtorch warns about at every call.
pub fn upload(t: &Tensor, device: Device) -> Result<Tensor> {
    if !device.is_cuda() || t.device() != Device::Cpu {
        return Ok(t.f_to_device(device)?);
    }
    Ok(t.f_to_device_(device, t.kind(), true, false)?)
}

/// Whether autograd records operations on this thread now (`torch.is_grad_enabled()`), which
/// tch does not expose: torch-sys's setter returns the previous mode, so set it and put it back.
/// A variable's own `requires_grad` stays true under `no_grad`, so "would this record a
/// gradient" is this and the flag together.
pub fn grad_mode_enabled() -> bool {
    // SAFETY: `at_grad_set_enabled` sets the thread-local grad mode and returns the previous one
    // (-1 if libtorch raised, taken as "enabled": callers then take their autograd-safe path).
    unsafe {
        let previous = torch_sys::at_grad_set_enabled(0);
        if previous < 0 {
            return true;
        }
        torch_sys::at_grad_set_enabled(previous);
        previous != 0
    }
}

/// Resolves `run.device` for the process with local rank `local_rank` (one GPU per process).
pub fn select_device(run: &RunConfig, local_rank: usize) -> Result<Device> {
    resolve_device(run.device, local_rank)
}

/// The device of `setting` for the process with local rank `local_rank`.
pub fn resolve_device(setting: DeviceSetting, local_rank: usize) -> Result<Device> {
    let ordinal = match setting {
        DeviceSetting::Cpu => return Ok(Device::Cpu),
        DeviceSetting::Cuda => local_rank,
        DeviceSetting::CudaOrdinal(n) if local_rank == 0 => n,
        DeviceSetting::CudaOrdinal(n) => bail!("run.device = \"cuda:{n}\" pins one GPU, but this is local rank {local_rank}; use run.device = \"cuda\" (one GPU per local rank) with several processes per node"),
    };
    if !tch::Cuda::is_available() {
        let linked = env!("PWM_LINKED_CUDA") == "1";
        bail!(
            "run.device = \"{setting}\" but CUDA is not usable here ({}); run `pwm env` for details, or use --set run.device=cpu",
            if linked { "libtorch_cuda is linked but no GPU/driver was found" } else { "this binary was built against a libtorch without CUDA" }
        );
    }
    let n = tch::Cuda::device_count() as usize;
    if ordinal >= n {
        bail!("{} needs GPU {ordinal}, but only {n} are visible", if setting == DeviceSetting::Cuda { format!("local rank {local_rank}") } else { format!("run.device = \"{setting}\"") });
    }
    Ok(Device::Cuda(ordinal))
}

/// Parameter dtype for `run.precision` on `device` (`auto`: bf16 on CUDA, fp32 on CPU).
pub fn param_kind(run: &RunConfig, device: Device) -> Kind {
    match (run.precision, device) {
        (Precision::Bf16, _) | (Precision::Auto, Device::Cuda(_)) => Kind::BFloat16,
        (Precision::Fp16, _) => Kind::Half,
        (Precision::Fp32 | Precision::Auto, _) => Kind::Float,
    }
}

/// Applies threads and determinism settings.
pub fn configure_backend(run: &RunConfig, device: Device) {
    if run.threads > 0 {
        tch::set_num_threads(run.threads as i32);
    }
    if let Device::Cuda(_) = device {
        // Both choose kernels by timing them, which can differ from run to run.
        tch::Cuda::cudnn_set_benchmark(!run.deterministic);
        gelu_gemm::set_tuning(!run.deterministic);
    }
}

/// Seeds libtorch's generators for one micro-batch so that dropout and sampling are a pure
/// function of (run seed, step, micro-batch, rank): resuming at any step reproduces the RNG
/// stream without saving generator state.
pub fn seed_micro_batch(seed: u64, step: u64, micro: usize, rank: usize) {
    let mut x = seed ^ 0x9E37_79B9_7F4A_7C15;
    for v in [step, micro as u64, rank as u64] {
        x = splitmix64(x ^ v);
    }
    let s = (x >> 1) as i64;
    tch::manual_seed(s);
}

/// One round of SplitMix64, a well-mixed 64-bit hash.
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Set by SIGTERM or SIGUSR1 (cluster preemption); the loop saves at the next step boundary.
pub fn preemption_flag() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGUSR1] {
        signal_hook::flag::register(sig, Arc::clone(&flag))?;
    }
    Ok(flag)
}

pub fn is_set(flag: &AtomicBool) -> bool {
    flag.load(Ordering::Relaxed)
}

/// Peak resident memory of this process in GiB (CPU runs), from /proc.
pub fn peak_host_mem_gib() -> f64 {
    let Ok(status) = std::fs::read_to_string("/proc/self/status") else { return 0.0 };
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map(|kb| kb / (1024.0 * 1024.0))
        .unwrap_or(0.0)
}

/// Name of the first CUDA device. tch exposes no device-property call, and the NVIDIA driver
/// tool is present wherever a GPU is, so ask it (used only for logs and the MFU peak table).
pub fn cuda_device_name() -> Option<String> {
    let out = std::process::Command::new("nvidia-smi").args(["--query-gpu=name", "--format=csv,noheader"]).output().ok()?;
    let name = String::from_utf8_lossy(&out.stdout).lines().next()?.trim().to_string();
    (!name.is_empty()).then_some(name)
}
