//! The greedy text head of a decode step: the next token of each batch row as the argmax of its
//! logits over a contiguous slice of the LM head's rows (the text ids), in two kernels
//! (`csrc/greedy_head.cu`) that never write the logits. At batch 1 the head is a GEMV over
//! 206 MB of weights, which cuBLAS streams at about half the card's bandwidth (benches/RESULTS.md).
//!
//! The pick is `argmax` of the logits rounded to bf16, ties to the lower id, as `linear` then
//! `argmax` computes it; the dot products are summed in another order than cuBLAS's, so a
//! near-tie can go to the other of two logits one bf16 step apart. Forward only (decoding runs
//! under `no_grad`). On where it runs (CUDA with the fused kernels, bf16, up to [`MAX_BATCH`]
//! rows) unless `PWM_GREEDY_HEAD=0`; elsewhere the caller runs `linear` and `argmax`.
//!
//! Legend: B batch rows, D hidden, n head rows.

use anyhow::{bail, Result};
use tch::Tensor;

#[cfg(pwm_fused_kernels)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    extern "C" {
        pub fn pwm_greedy_head(h: *mut c_void, w: *mut c_void, bias: *mut c_void, lo: i64, out: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
    }
}

/// The most batch rows one call takes (`kGreedyMaxBatch` in `csrc/greedy_head.h`).
pub const MAX_BATCH: i64 = 8;

/// Whether decode steps on `device` use the kernel: the fused kernels there, and
/// `PWM_GREEDY_HEAD` not `0` (the A/B switch).
pub fn enabled(device: tch::Device) -> bool {
    super::fused_ops::fused_available(device) && super::env_switch("PWM_GREEDY_HEAD", true)
}

/// Whether the kernel scores `h_BD` against the head rows `w_nD`: the fused kernels on their
/// (CUDA) device, `PWM_GREEDY_HEAD` not `0`, and operands it can stream
/// (`row_gemv::streamable`: bf16, 1 to [`MAX_BATCH`] rows, a width that is a multiple of 8 with
/// the batch's rows fitting 48 KiB of shared memory, contiguous aligned rows).
pub fn supported(h_BD: &Tensor, w_nD: &Tensor) -> bool {
    super::row_gemv::streamable(h_BD, w_nD, MAX_BATCH) && enabled(h_BD.device())
}

/// `lo + argmax(h_BD w_nDᵀ + bias_n)` per row, int64 `[B]`, on the device (module docs).
pub fn next_ids(h_BD: &Tensor, w_nD: &Tensor, bias_n: &Tensor, lo: i64) -> Result<Tensor> {
    if !supported(h_BD, w_nD) {
        bail!("greedy head: no kernel for h {:?} {:?} and w {:?} on {:?} (CUDA bf16, 1 to {MAX_BATCH} rows, width a multiple of 8, PWM_GREEDY_HEAD not 0)", h_BD.size(), h_BD.kind(), w_nD.size(), h_BD.device());
    }
    call(h_BD, w_nD, bias_n, lo)
}

#[cfg(pwm_fused_kernels)]
fn call(h: &Tensor, w: &Tensor, bias: &Tensor, lo: i64) -> Result<Tensor> {
    let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
    // SAFETY: live tensor handles the shim only reads; it checks shapes, dtypes and devices.
    super::fused_ops::owned_result("greedy head", h, |out, err, len| unsafe { shim::pwm_greedy_head(p(h), p(w), p(bias), lo, out, err, len) })
}

#[cfg(not(pwm_fused_kernels))]
fn call(_h: &Tensor, _w: &Tensor, _bias: &Tensor, _lo: i64) -> Result<Tensor> {
    bail!("this build has no fused kernels (nvcc was not found or csrc/greedy_head.cu did not compile; see the build warnings)")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn the_cpu_is_refused_with_the_shapes_named() {
        let h = Tensor::zeros([1, 16], (Kind::BFloat16, Device::Cpu));
        let w = Tensor::zeros([40, 16], (Kind::BFloat16, Device::Cpu));
        assert!(!supported(&h, &w));
        let err = next_ids(&h, &w, &w.get(0), 3).unwrap_err().to_string();
        assert!(err.contains("no kernel for h [1, 16]") && err.contains("w [40, 16]"), "{err}");
    }
}
