//! The few-row GEMMs of a decode step: `x Wᵀ + b` for 1 to [`MAX_ROWS`] rows of `x` on the CUDA
//! cores (`csrc/row_gemv.cu`: each weight row streamed once with x in shared memory, a grid
//! resident all at once) and for 9 to [`MMA_MAX_ROWS`] on the tensor cores (`csrc/row_mma.cu`:
//! W loaded straight into the A operand of `mma.sync`, K split over CTAs where the weight has
//! few rows). A one-row step of the paper-scale model spends most of its time in its two packed
//! GEMMs a layer (q|k|v|fc1 and dense|fc2, 101 MB of weights), which cuBLAS streamed at 3.4 and
//! 2.7 TB/s on an H200 (benches/RESULTS.md, round 22); a frame step (28 to 30 rows) runs the
//! same two at about 3 TB/s.
//!
//! The result is `linear`'s in bf16 up to the order of the fp32 sums. Forward only (decoding
//! runs under `no_grad`). Where they can run (CUDA with the fused kernels, bf16, contiguous rows;
//! x within 48 KiB of shared memory for the first, a width that is a multiple of 256 and a
//! multiple of 32 weight rows for the second) the model's steps ([`linear`]) take:
//! - the CUDA-core kernel for 1 or 2 rows ([`PREFERRED_ROWS`]), by default (`PWM_ROW_GEMV=0`
//!   keeps cuBLAS). Measured on an H100 (benches/RESULTS.md, round 23): a plan's 20 text steps
//!   1.6 ms faster, but the 7-row action step 0.9 ms slower (62 µs a GEMM: at 7 rows the
//!   multiply-adds, not the loads, bound it), so steps of 3 to 8 rows stay on cuBLAS, though
//!   [`row_gemv`] still takes them;
//! - the tensor-core kernel for 9 to 32 rows only with `PWM_ROW_MMA=1`: in round 23 it ran a
//!   frame step's GEMMs at about 30 µs where cuBLAS took 24 (a plan 3.4 ms slower), so it stays
//!   opt-in (benches/RESULTS.md says what it would need).
//!
//! Elsewhere the caller runs `linear`.
//!
//! Legend: R rows of x, K width, N weight rows.

use anyhow::{bail, Result};
use std::sync::atomic::{AtomicUsize, Ordering};
use tch::{Kind, Tensor};

#[cfg(pwm_fused_kernels)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    extern "C" {
        pub fn pwm_row_gemv(x: *mut c_void, w: *mut c_void, bias: *mut c_void, out: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
    }
}

/// The most rows of x one call takes (`kRowGemvMaxRows` in `csrc/row_gemv.h`).
pub const MAX_ROWS: i64 = 8;
/// The most rows a model step sends to the CUDA-core kernel (the module docs say why).
pub const PREFERRED_ROWS: i64 = 2;
/// The most rows of x the tensor-core kernel takes (`kRowMmaMaxRows`).
pub const MMA_MAX_ROWS: i64 = 32;
/// x's bytes must fit this much shared memory (`kRowGemvSharedBytes`).
const SHARED_BYTES: i64 = 48 * 1024;

static CALLS: AtomicUsize = AtomicUsize::new(0);

/// How many times the kernel ran in this process (graph replays do not call it again): lets a
/// test see that a model's steps took it rather than `linear`.
pub fn calls() -> usize {
    CALLS.load(Ordering::Relaxed)
}

/// Whether few-row steps on `device` use the CUDA-core kernel: the fused kernels there, unless
/// `PWM_ROW_GEMV=0` (the A/B switch).
pub fn enabled(device: tch::Device) -> bool {
    super::fused_ops::fused_available(device) && super::env_switch("PWM_ROW_GEMV", true)
}

/// Whether steps of 9 to [`MMA_MAX_ROWS`] rows on `device` use the tensor-core kernel: the
/// fused kernels there, and `PWM_ROW_MMA=1` (off by default until measured).
pub fn mma_enabled(device: tch::Device) -> bool {
    super::fused_ops::fused_available(device) && super::env_switch("PWM_ROW_MMA", false)
}

/// Whether `x_RK Wᵀ` runs on a kernel: up to [`MAX_ROWS`] rows, [`enabled`] and operands the
/// CUDA-core kernel can stream (`streamable`); 9 to [`MMA_MAX_ROWS`], [`mma_enabled`] and
/// operands the tensor-core kernel takes; no gradient recorded (cheapest tests first: every
/// packed GEMM asks).
pub fn supported(x_RK: &Tensor, w_NK: &Tensor) -> bool {
    let rows = x_RK.size().first().copied().unwrap_or(0);
    let kernel = if rows <= MAX_ROWS {
        enabled(x_RK.device()) && streamable(x_RK, w_NK, MAX_ROWS)
    } else {
        mma_enabled(x_RK.device()) && mma_operands(x_RK, w_NK)
    };
    kernel && !super::grad_mode_enabled()
}

/// The operands of the tensor-core kernel: bf16 `x` of 9 to [`MMA_MAX_ROWS`] rows and `w` of
/// the same width, a multiple of 256; a multiple of 32 weight rows, at most 131072; contiguous
/// rows a multiple of 8 elements apart, 16-byte aligned.
fn mma_operands(x_RK: &Tensor, w_NK: &Tensor) -> bool {
    let (s, ws) = (x_RK.size(), w_NK.size());
    let rows_ok = |t: &Tensor| t.stride()[1] == 1 && t.stride()[0] % 8 == 0 && (t.data_ptr() as usize).is_multiple_of(16);
    s.len() == 2
        && ws.len() == 2
        && ws[1] == s[1]
        && (MAX_ROWS + 1..=MMA_MAX_ROWS).contains(&s[0])
        && s[1] % 256 == 0
        && ws[0] % 32 == 0
        && ws[0] <= 131_072
        && x_RK.kind() == Kind::BFloat16
        && w_NK.kind() == Kind::BFloat16
        && rows_ok(x_RK)
        && rows_ok(w_NK)
}

/// The operands the weight-streaming kernels (this one and `greedy_head`, `csrc/row_dot.cuh`)
/// take: bf16 `x` of 1 to `max_rows` rows and `w` of the same width, a multiple of 8, each with
/// contiguous rows a multiple of 8 elements apart and 16-byte aligned, x within 48 KiB.
pub(crate) fn streamable(x_RK: &Tensor, w_NK: &Tensor, max_rows: i64) -> bool {
    let (s, ws) = (x_RK.size(), w_NK.size());
    let rows_ok = |t: &Tensor, n: i64| t.stride()[1] == 1 && (n == 1 || t.stride()[0] % 8 == 0) && (t.data_ptr() as usize).is_multiple_of(16);
    s.len() == 2
        && ws.len() == 2
        && ws[1] == s[1]
        && (1..=max_rows).contains(&s[0])
        && s[1] % 8 == 0
        && s[0] * s[1] * 2 <= SHARED_BYTES
        && x_RK.kind() == Kind::BFloat16
        && w_NK.kind() == Kind::BFloat16
        && rows_ok(x_RK, s[0])
        && rows_ok(w_NK, ws[0])
}

/// `x Wᵀ + b` for x of any leading shape `[.., K]`: a kernel where [`supported`] and preferred
/// (1 to [`PREFERRED_ROWS`] or 9 to [`MMA_MAX_ROWS`] rows; the bias, if any, a contiguous bf16
/// `[N]`), else `linear`.
pub fn linear(x: &Tensor, w_NK: &Tensor, bias_N: Option<&Tensor>) -> Result<Tensor> {
    if !enabled(x.device()) && !mma_enabled(x.device()) {
        return Ok(x.f_linear(w_NK, bias_N)?);
    }
    let s = x.size();
    let (k, rows) = (s[s.len() - 1], s[..s.len() - 1].iter().product::<i64>());
    let bias_ok = bias_N.is_none_or(|b| b.kind() == Kind::BFloat16 && b.size() == [w_NK.size()[0]] && b.is_contiguous());
    let preferred = rows <= PREFERRED_ROWS || (MAX_ROWS < rows && rows <= MMA_MAX_ROWS);
    if bias_ok && preferred && x.is_contiguous() {
        let x_RK = x.f_view([rows, k])?;
        if supported(&x_RK, w_NK) {
            let mut out = s.clone();
            *out.last_mut().expect("x has a last dim") = w_NK.size()[0];
            return Ok(call(&x_RK, w_NK, bias_N)?.f_view(out.as_slice())?);
        }
    }
    Ok(x.f_linear(w_NK, bias_N)?)
}

/// `x_RK Wᵀ + b` on the kernel, `[R, N]`; an error naming the shapes where not [`supported`].
pub fn row_gemv(x_RK: &Tensor, w_NK: &Tensor, bias_N: Option<&Tensor>) -> Result<Tensor> {
    if !supported(x_RK, w_NK) {
        bail!(
            "few-row GEMM: no kernel for x {:?} {:?} and w {:?} on {:?} (CUDA bf16 under no_grad with contiguous rows: 1 to {MAX_ROWS} rows of a width that is a multiple of 8 within 48 KiB unless PWM_ROW_GEMV=0, or 9 to {MMA_MAX_ROWS} rows of a width that is a multiple of 256 and a multiple of 32 weight rows with PWM_ROW_MMA=1)",
            x_RK.size(),
            x_RK.kind(),
            w_NK.size(),
            x_RK.device()
        );
    }
    call(x_RK, w_NK, bias_N)
}

#[cfg(pwm_fused_kernels)]
fn call(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
    let b = bias.map_or(std::ptr::null_mut(), p);
    CALLS.fetch_add(1, Ordering::Relaxed);
    // SAFETY: live tensor handles (or null for no bias) the shim only reads; it checks shapes,
    // dtypes and devices.
    super::fused_ops::owned_result("few-row GEMM", x, |out, err, len| unsafe { shim::pwm_row_gemv(p(x), p(w), b, out, err, len) })
}

#[cfg(not(pwm_fused_kernels))]
fn call(_x: &Tensor, _w: &Tensor, _bias: Option<&Tensor>) -> Result<Tensor> {
    bail!("this build has no fused kernels (nvcc was not found or csrc/row_gemv.cu did not compile; see the build warnings)")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn the_cpu_runs_linear_and_the_kernel_call_names_the_shapes() {
        let x = Tensor::randn([1, 2, 16], (Kind::Float, Device::Cpu));
        let w = Tensor::randn([24, 16], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([24], (Kind::Float, Device::Cpu));
        let y = linear(&x, &w, Some(&b)).unwrap();
        assert_eq!(y.size(), vec![1, 2, 24]);
        assert!(y.allclose(&x.linear(&w, Some(&b)), 1e-6, 1e-6, false));
        let xb = x.view([2, 16]).to_kind(Kind::BFloat16);
        assert!(!supported(&xb, &w.to_kind(Kind::BFloat16)));
        let err = row_gemv(&xb, &w.to_kind(Kind::BFloat16), None).unwrap_err().to_string();
        assert!(err.contains("no kernel for x [2, 16]") && err.contains("w [24, 16]"), "{err}");
    }
}
