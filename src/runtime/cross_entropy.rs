//! Per-row cross-entropy of bf16 logits on CUDA in one kernel each way (`csrc/cross_entropy.cu`,
//! an autograd function in `csrc/cross_entropy_ops.cpp`), for [`crate::loss::per_row_ce`].
//!
//! The composition it replaces casts the logits to fp32 (a copy twice their size, kept for the
//! backward), runs libtorch's log-softmax forward and backward over it and casts the gradient
//! back: four passes over a `[rows, 66 690]` fp32 matrix for each chunk of supervised rows. The
//! kernels read the bf16 logits once forward (keeping one fp32 log-sum-exp a row) and once
//! backward, writing the bf16 gradient with the logits' own row pitch (zeros in the LM head's
//! padded columns). Both compute in fp32. Labels outside the vocabulary give a NaN loss (the
//! composition raises a device-side assert): the engine's non-finite check then stops the run
//! or skips the step (`optim.nonfinite`).
//!
//! On by default (`PWM_FUSED_CE=0` turns it off). Its GPU test (`tests/fused_ops.rs`) passed on
//! an H100 in round 52 (benches/RESULTS.md): per-row losses within 1e-6 and gradients within
//! 6e-8 of the composition over five shapes, the LM head's dx, dW and db within 5e-4 of
//! libtorch's cross-entropy; it took 1.6 ms off the fine-tuning step and 2.5 ms off the
//! pretraining step in that call. The composition stays the CPU path and the reference of the
//! tests.

use anyhow::{bail, Result};
use tch::{Kind, Tensor};

#[cfg(pwm_fused_kernels)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    extern "C" {
        pub fn pwm_cross_entropy_rows(logits: *mut c_void, labels: *mut c_void, ignore_index: i64, out: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_cross_entropy_backwards() -> i64;
    }
}

/// Whether [`cross_entropy_rows`] takes these operands: the switch is on, the device has the
/// fused kernels, the logits are bf16 `[N, V]` with contiguous columns and the labels `[N]`.
pub fn supported(logits_NV: &Tensor, labels_N: &Tensor) -> bool {
    let (ls, ts) = (logits_NV.size(), labels_N.size());
    super::env_switch("PWM_FUSED_CE", true)
        && super::fused_ops::fused_available(logits_NV.device())
        && logits_NV.kind() == Kind::BFloat16
        && ls.len() == 2
        && ts.len() == 1
        && ts[0] == ls[0]
        && ls[1] > 0
        && logits_NV.stride()[1] == 1
}

/// Cross-entropy of each row of `logits_NV` (bf16) against `labels_N`, in fp32 (`[N]`, 0 where
/// the label is `ignore_index`), differentiable in the logits.
pub fn cross_entropy_rows(logits_NV: &Tensor, labels_N: &Tensor, ignore_index: i64) -> Result<Tensor> {
    if !supported(logits_NV, labels_N) {
        bail!(
            "fused cross-entropy: logits {:?} {:?} (strides {:?}) on {:?} and labels {:?}: expected bf16 [N, V] with contiguous columns on a CUDA device with the fused kernels, and labels [N]",
            logits_NV.size(),
            logits_NV.kind(),
            logits_NV.stride(),
            logits_NV.device(),
            labels_N.size()
        );
    }
    #[cfg(pwm_fused_kernels)]
    {
        let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
        // SAFETY: both are live tensor handles the shim only reads; on success it hands over a
        // new tensor that `owned_result` takes ownership of.
        super::fused_ops::owned_result("fused cross-entropy", logits_NV, |out, err, len| unsafe { shim::pwm_cross_entropy_rows(p(logits_NV), p(labels_N), ignore_index, out, err, len) })
    }
    #[cfg(not(pwm_fused_kernels))]
    {
        let _ = ignore_index;
        unreachable!("supported() is false without the kernels")
    }
}

/// Backward passes of the fused cross-entropy so far (0 without the kernels), for the tests.
pub fn backward_calls() -> i64 {
    #[cfg(pwm_fused_kernels)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_cross_entropy_backwards() };
    #[cfg(not(pwm_fused_kernels))]
    0
}
