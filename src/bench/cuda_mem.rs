//! Peak memory of a benchmark.
//!
//! - CUDA: the peak of libtorch's caching allocator (`allocated_bytes` of the aggregate pool,
//!   exactly what `torch.cuda.max_memory_allocated()` reports on the Python side), read through
//!   the small C++ shim `csrc/cuda_stats.cpp` that build.rs compiles against the libtorch
//!   headers. If the shim is missing from the build or the allocator cannot answer, the
//!   fallback is `cudaMemGetInfo` (device memory in use at the end of the run: the allocator's
//!   reserved pool plus the CUDA context — an upper bound of the peak, not the same quantity).
//! - CPU: the peak resident set (VmHWM of /proc/self/status), reset before the measured steps by
//!   writing 5 to /proc/self/clear_refs.
//!
//! Each reading says which method produced it (`peak_mem_method` in the JSON lines).

use serde_json::{json, Value};
use tch::Device;

#[cfg(pwm_cuda_stats)]
mod shim {
    use std::ffi::c_int;
    extern "C" {
        pub fn pwm_cuda_memory_stats(device: c_int, out: *mut i64) -> c_int;
        pub fn pwm_cuda_reset_peak_stats(device: c_int) -> c_int;
    }
}

/// Allocator statistics of a CUDA device: (allocated now, allocated peak, reserved now,
/// reserved peak), in bytes; None when unavailable.
#[cfg(pwm_cuda_stats)]
pub fn allocator_stats(device: usize) -> Option<[i64; 4]> {
    let mut out = [0i64; 4];
    // SAFETY: the shim writes exactly four int64 values into `out` and catches every C++
    // exception itself.
    let rc = unsafe { shim::pwm_cuda_memory_stats(device as std::ffi::c_int, out.as_mut_ptr()) };
    (rc == 0).then_some(out)
}

#[cfg(not(pwm_cuda_stats))]
pub fn allocator_stats(_device: usize) -> Option<[i64; 4]> {
    None
}

/// Resets the allocator's peak statistics; false when unavailable.
#[cfg(pwm_cuda_stats)]
fn reset_allocator_peak(device: usize) -> bool {
    // SAFETY: plain C call; the shim catches every C++ exception.
    unsafe { shim::pwm_cuda_reset_peak_stats(device as std::ffi::c_int) == 0 }
}

#[cfg(not(pwm_cuda_stats))]
fn reset_allocator_peak(_device: usize) -> bool {
    false
}

/// Device memory in use (total − free) from `cudaMemGetInfo`, through the CUDA runtime that
/// libtorch loaded.
fn device_used_bytes() -> Option<i64> {
    type MemGetInfo = unsafe extern "C" fn(*mut usize, *mut usize) -> std::ffi::c_int;
    for name in ["libcudart.so.13", "libcudart.so.12", "libcudart.so"] {
        // SAFETY: loading the CUDA runtime only runs its initialisers; the process has it
        // loaded already when libtorch uses CUDA.
        let Ok(lib) = (unsafe { libloading::Library::new(name) }) else { continue };
        // SAFETY: the symbol has the C signature of the CUDA runtime API.
        let f: libloading::Symbol<MemGetInfo> = unsafe { lib.get(b"cudaMemGetInfo\0") }.ok()?;
        let (mut free, mut total) = (0usize, 0usize);
        // SAFETY: two valid out pointers.
        let rc = unsafe { f(&mut free, &mut total) };
        return (rc == 0).then(|| total.saturating_sub(free) as i64);
    }
    None
}

/// Peak resident set of this process (VmHWM), in bytes.
pub fn host_peak_bytes() -> Option<i64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: i64 = status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb * 1024)
}

/// Measures peak memory over a benchmark: the whole run from [`MemProbe::start`] (warm-up
/// included: what decides an out-of-memory) and the measured steps alone (after
/// [`MemProbe::after_warmup`]: the steady state).
pub struct MemProbe {
    device: Device,
    /// Whether the peak could be reset at the start (else it covers the whole process).
    reset: bool,
    /// Peak of the warm-up, read just before the reset of [`MemProbe::after_warmup`].
    warmup_peak: Option<i64>,
}

impl MemProbe {
    /// Resets the peak counters of `device`.
    pub fn start(device: Device) -> Self {
        Self { device, reset: reset_peak(device), warmup_peak: None }
    }

    /// Records the peak so far and resets the counters for the measured steps.
    pub fn after_warmup(&mut self) {
        self.warmup_peak = self.read().0;
        reset_peak(self.device);
    }

    /// (peak bytes, method) of the counters as they stand.
    fn read(&self) -> (Option<i64>, &'static str) {
        match self.device {
            Device::Cuda(i) => match allocator_stats(i) {
                Some([_, peak, _, _]) => (Some(peak), "caching allocator allocated_bytes peak (as torch.cuda.max_memory_allocated)"),
                None => (device_used_bytes(), "cudaMemGetInfo: device memory in use at the end (allocator pool + CUDA context); allocator statistics unavailable"),
            },
            _ => (host_peak_bytes(), if self.reset { "VmHWM (peak RSS of the process, reset before the benchmark)" } else { "VmHWM (peak RSS since process start)" }),
        }
    }

    /// The JSON fields `peak_mem_bytes` (whole run), `peak_mem_steady_bytes` (measured steps),
    /// `peak_mem_method` and, on CUDA with the shim, `peak_reserved_bytes`.
    pub fn finish(&self) -> Value {
        let (steady, method) = self.read();
        let whole = match (self.warmup_peak, steady) {
            (Some(w), Some(s)) => Some(w.max(s)),
            (w, s) => w.or(s),
        };
        let mut v = json!({ "peak_mem_bytes": whole, "peak_mem_steady_bytes": steady, "peak_mem_method": method });
        if let (Device::Cuda(i), Some(o)) = (self.device, v.as_object_mut()) {
            if let Some([_, _, _, reserved_peak]) = allocator_stats(i) {
                o.insert("peak_reserved_bytes".into(), json!(reserved_peak));
            }
        }
        v
    }
}

/// Resets the peak counters of `device`; false when that is not possible.
fn reset_peak(device: Device) -> bool {
    match device {
        Device::Cuda(i) => reset_allocator_peak(i),
        _ => std::fs::write("/proc/self/clear_refs", "5").is_ok(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shim_links_and_answers_without_a_gpu() {
        // On a machine without a GPU the shim (when built) must return "unavailable", not crash.
        if !tch::Cuda::is_available() {
            assert!(allocator_stats(0).is_none());
            assert!(!reset_allocator_peak(0));
        }
        let mut p = MemProbe::start(Device::Cpu);
        let _big = vec![1u8; 64 << 20];
        p.after_warmup();
        let v = p.finish();
        assert!(v["peak_mem_bytes"].as_i64().unwrap() >= v["peak_mem_steady_bytes"].as_i64().unwrap());
        assert!(v["peak_mem_bytes"].as_i64().unwrap() > 64 << 20);
    }
}
