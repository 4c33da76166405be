//! Attention of a decode step: a chunk of a few query rows (one text token, a 30-token frame,
//! the action queries) against the whole KV-cache capacity with an additive mask, as the
//! fixed-shape steps of [`crate::model::decode`] run it. `csrc/decode_attention.cu` splits the
//! keys into 64-key blocks, one CTA per block and head, and merges the blocks by their
//! log-sum-exp; blocks at or past the filled length (a device scalar) do no work. At batch 1
//! that puts hundreds of CTAs on the cache where the masked SDPA runs one tile of queries per
//! head across all of it.
//!
//! Forward only (decoding runs under `no_grad`). On by default where it runs (a CUDA build with
//! the fused kernels, bf16): its GPU test (`tests/decode_attention.rs`) passed on an H100 and it
//! made planning and forecasting faster (benches/RESULTS.md, round 10). `PWM_DECODE_KERNEL=0`
//! switches it off, for A/B runs. Elsewhere (CPU, fp32, builds without nvcc) the caller keeps
//! the masked SDPA, which [`supported`] tells apart.
//!
//! Legend: B batch, H heads, T query rows, M cache capacity, Dh head dim.

use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

#[cfg(pwm_fused_kernels)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    extern "C" {
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_decode_attention(q: *mut c_void, k: *mut c_void, v: *mut c_void, mask: *mut c_void, kv_end: *mut c_void, scale: f64, tensor_cores: c_int, dest: *mut c_void, out: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
    }
}

/// Head dims the kernel is compiled for.
pub const HEAD_DIMS: [i64; 2] = [32, 64];
/// The most query rows a step may have (`kDecodeMaxRows` in `csrc/decode_attention.h`).
pub const MAX_ROWS: i64 = 32;

/// Whether decode steps on `device` use the kernel: a CUDA device with the fused kernels, and
/// `PWM_DECODE_KERNEL` not set to `0` (module docs).
pub fn enabled(device: Device) -> bool {
    super::fused_ops::fused_available(device) && super::env_switch("PWM_DECODE_KERNEL", true)
}

/// Whether [`attend`] takes queries `q_BHTDh`: [`enabled`] on their device, bf16, a head dim of
/// [`HEAD_DIMS`] and at most [`MAX_ROWS`] rows.
pub fn supported(q_BHTDh: &Tensor) -> bool {
    let s = q_BHTDh.size();
    s.len() == 4 && q_BHTDh.kind() == Kind::BFloat16 && HEAD_DIMS.contains(&s[3]) && (1..=MAX_ROWS).contains(&s[2]) && enabled(q_BHTDh.device())
}

/// Whether a decode step should take the kernel: [`supported`], and more than one row. A
/// one-row step (a text token) runs faster on cuDNN's SDPA, which has a single-query path
/// (H200, round 12: 40.9 against 46.3 ms for a plan's 20 answer tokens), while for 7 and 28 rows
/// the kernel wins (2.7 against 3.4 ms for the action queries, 30.3 against 38.2 ms for 11
/// frames; benches/RESULTS.md).
///
/// `PWM_DECODE_ONE_ROW=1` sends one-row steps to the kernel too (the A/B of the tensor-core
/// kernel at one row).
pub fn preferred(q_BHTDh: &Tensor) -> bool {
    q_BHTDh.size().get(2).is_some_and(|&t| t > 1 || one_row_enabled()) && supported(q_BHTDh)
}

/// Whether the split kernel runs on the tensor cores (`mma.sync`: S = Q Kᵀ and O = P V as
/// 16 × 8 tiles, P rounded to bf16 as flash attention does) rather than the CUDA cores: on
/// unless `PWM_DECODE_MMA=0` (the A/B switch). The CUDA-core kernel's frame steps read 13.5 MB
/// of keys and values a layer at 0.5 TB/s, bound by its multiply-adds; on the tensor cores a
/// frame step's layer takes 12.8 against 27 µs, planning 69.4 against 73.6 ms and forecasting
/// 503 against 422 frames/s (H200, benches/RESULTS.md round 19). One-row steps stay on cuDNN
/// (35.8 against 33.6 ms for the answer's 20 tokens with them on the kernel, round 18).
pub fn tensor_cores_enabled() -> bool {
    super::env_switch("PWM_DECODE_MMA", true)
}

/// Whether one-row steps take the kernel (`PWM_DECODE_ONE_ROW=1`, see [`preferred`]).
pub fn one_row_enabled() -> bool {
    super::env_switch("PWM_DECODE_ONE_ROW", false)
}

/// Attention of `q` `[B, H, T, Dh]` over the cache `k`, `v` `[B, H, M, Dh]` with the additive
/// `mask` `[B|1, 1, T, M]` (all bf16 on one CUDA device), scores scaled by `scale`; `kv_end` is
/// an int64 scalar on that device, the first key column no row sees (the mask must hide every
/// column at or past it; the kernel skips them). The result is a `[B, H, T, Dh]` view of a
/// `[B, T, H, Dh]` tensor, so merging the heads after it copies nothing.
pub fn attend(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor, kv_end: &Tensor, scale: f64) -> Result<Tensor> {
    check(q)?;
    call(q, k, v, mask, kv_end, scale, None)
}

/// [`attend`] written into `dest_BTD`, bf16 `[B, T, H * Dh]` with its last dim contiguous (its
/// rows may lie wider apart: the leading columns of a block's output-GEMM input,
/// `model::block`), so no copy follows the kernel.
pub fn attend_into(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor, kv_end: &Tensor, scale: f64, dest_BTD: &Tensor) -> Result<()> {
    check(q)?;
    call(q, k, v, mask, kv_end, scale, Some(dest_BTD)).map(drop)
}

fn check(q: &Tensor) -> Result<()> {
    if !supported(q) {
        bail!("decode attention: no kernel for {:?} {:?} {:?} (CUDA bf16 [B, H, T <= {MAX_ROWS}, Dh], head dims {HEAD_DIMS:?}, PWM_DECODE_KERNEL not 0)", q.size(), q.kind(), q.device());
    }
    Ok(())
}

#[cfg(pwm_fused_kernels)]
fn call(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor, kv_end: &Tensor, scale: f64, dest: Option<&Tensor>) -> Result<Tensor> {
    use std::ffi::c_int;
    let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
    let dest = dest.map_or(std::ptr::null_mut(), p);
    // SAFETY: live tensor handles the shim only reads (but `dest`, which it checks and writes);
    // it checks shapes, dtypes and devices.
    super::fused_ops::owned_result("decode attention", q, |out, err, len| unsafe { shim::pwm_decode_attention(p(q), p(k), p(v), p(mask), p(kv_end), scale, c_int::from(tensor_cores_enabled()), dest, out, err, len) })
}

#[cfg(not(pwm_fused_kernels))]
fn call(_q: &Tensor, _k: &Tensor, _v: &Tensor, _mask: &Tensor, _kv_end: &Tensor, _scale: f64, _dest: Option<&Tensor>) -> Result<Tensor> {
    bail!("this build has no fused kernels (nvcc was not found or csrc/decode_attention.cu did not compile; see the build warnings)")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_and_fp32_keep_the_masked_sdpa() {
        let q = Tensor::zeros([1, 2, 3, 64], (Kind::BFloat16, Device::Cpu));
        assert!(!supported(&q));
        assert!(!supported(&q.to_kind(Kind::Float)));
        let err = attend(&q, &q, &q, &q, &Tensor::from(3i64), 0.125).unwrap_err().to_string();
        assert!(err.contains("no kernel for [1, 2, 3, 64]"), "{err}");
    }
}
