//! The MLP's GELU inside cuBLASLt's GEMM epilogues (`csrc/gelu_gemm.cpp`, CUDA libtorch only):
//! fc1's GEMM writes `gelu(x W1ᵀ + b1)` and the pre-activation alongside, and the backward's
//! GEMM forming fc2's input gradient applies GELU's derivative as it writes (with
//! `PWM_GELU_BGRAD=1` it sums fc1's bias gradient too, where cuBLASLt offers that: correct but
//! 7 ms a step slower on an H200, so off by default). The training node
//! of a block's input projections and MLP ([`super::linear_grad::shared_input`]) receives both
//! entry points at first use; they decline operands they do not take (then the node runs
//! `gelu` and `gelu_backward` as kernels of their own), and `PWM_GELU_EPILOGUE=0` makes them
//! decline everything (the benchmarks' A/B).
//!
//! Each shape's cuBLASLt algorithm is the fastest of the heuristic's first eight, timed on the
//! card at first use ([`set_tuning`]); the deterministic mode (`run.deterministic`) keeps the
//! heuristic's first choice instead, the same in every process.

#[cfg(pwm_gelu_gemm)]
mod shim {
    use std::ffi::c_void;
    extern "C" {
        pub fn pwm_fused_gelu_linear() -> *mut c_void;
        pub fn pwm_fused_dgelu_linear() -> *mut c_void;
        pub fn pwm_gelu_epilogue_gemms() -> i64;
        pub fn pwm_gelu_gemm_tuning(on: i32);
        pub fn pwm_gelu_bgrad_gemms() -> i64;
    }
}

/// Whether this build has the epilogue GEMMs (`csrc/gelu_gemm.cpp` compiled).
pub fn compiled() -> bool {
    cfg!(pwm_gelu_gemm)
}

/// The forward and backward entry points (`GeluLinear`, `DgeluLinear` in
/// `csrc/linear_grad.cpp`), or nulls in a build without them.
pub(crate) fn entries() -> (*mut std::ffi::c_void, *mut std::ffi::c_void) {
    #[cfg(pwm_gelu_gemm)]
    // SAFETY: each returns a function pointer; calls nothing.
    return unsafe { (shim::pwm_fused_gelu_linear(), shim::pwm_fused_dgelu_linear()) };
    #[cfg(not(pwm_gelu_gemm))]
    (std::ptr::null_mut(), std::ptr::null_mut())
}

/// Whether each shape's algorithm is chosen by timing the candidates at first use (default on;
/// off: the heuristic's first choice). Like cuDNN's benchmark mode, timing can choose
/// differently from run to run, and so change the last bits of the MLP's gradients.
pub fn set_tuning(on: bool) {
    #[cfg(pwm_gelu_gemm)]
    // SAFETY: sets an atomic flag.
    unsafe {
        shim::pwm_gelu_gemm_tuning(i32::from(on))
    };
    #[cfg(not(pwm_gelu_gemm))]
    let _ = on;
}

/// How many backward GEMMs of this process also formed fc1's bias gradient in their epilogue
/// (`DGELU_BGRAD`: with `PWM_GELU_BGRAD=1`, where cuBLASLt has an algorithm for it; 0 without
/// the epilogue GEMMs).
pub fn bgrad_gemms() -> i64 {
    #[cfg(pwm_gelu_gemm)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_gelu_bgrad_gemms() };
    #[cfg(not(pwm_gelu_gemm))]
    0
}

/// How many GEMMs of this process ran with a GELU epilogue (0 without them): what tests assert
/// to know the fused path ran.
pub fn epilogue_gemms() -> i64 {
    #[cfg(pwm_gelu_gemm)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_gelu_epilogue_gemms() };
    #[cfg(not(pwm_gelu_gemm))]
    0
}
