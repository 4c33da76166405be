//! Attention with a per-row key bound: row `i` of sample `b` sees exactly the keys
//! `0 .. bounds[b][i]`, which is the PWM mask of a prefix-shaped layout (every row sees a
//! prefix: up to its frame span's end, or up to itself). `csrc/bounded_attention.cu` is a
//! flash-style kernel pair (forward and backward) that skips every key tile above a tile's
//! bounds and masks only the tiles that cross one; `csrc/fused_ops.cpp` wraps it as a libtorch
//! autograd function (docs/ATTENTION.md).
//!
//! The caller keeps the masked SDPA (the reference, and what the CPU, other dtypes and builds
//! without nvcc run); [`supported`] says which one a tensor gets.
//!
//! Legend: B batch, H heads, L tokens, Dh head dim.

use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

#[cfg(pwm_fused_kernels)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    extern "C" {
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_bounded_attention(q: *mut c_void, k: *mut c_void, v: *mut c_void, bounds: *mut c_void, scale: f64, out: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
    }
}

/// Head dims the kernels are compiled for.
pub const HEAD_DIMS: [i64; 2] = [32, 64];

/// Whether [`attend`] takes activations of `kind` with head dim `head_dim` on `device`: a CUDA
/// device with the fused kernels, bf16 and a head dim of [`HEAD_DIMS`].
pub fn supported(device: Device, kind: Kind, head_dim: i64) -> bool {
    super::fused_ops::fused_available(device) && kind == Kind::BFloat16 && HEAD_DIMS.contains(&head_dim)
}

/// The bounds of a batch as the kernel reads them: row `i` of a sample sees keys `0 .. bound`,
/// from its spans (`(start, len)` runs whose rows see up to the run's end; every other row is
/// causal and sees up to itself). `[B, L]` int32 on the host; errors on a span outside `len`.
pub fn bounds_of(spans: &[Vec<(usize, usize)>], len: usize) -> Result<Tensor> {
    let mut bounds = Vec::with_capacity(spans.len() * len);
    for (b, runs) in spans.iter().enumerate() {
        let mut row: Vec<i32> = (1..=len as i32).collect();
        for &(start, n) in runs {
            if n == 0 || start + n > len {
                bail!("bounded attention: sample {b} has span ({start}, {n}) outside its {len} tokens");
            }
            row[start..start + n].fill((start + n) as i32);
        }
        bounds.extend(row);
    }
    Ok(Tensor::from_slice(&bounds).f_view([spans.len() as i64, len as i64])?)
}

/// Attention of `q`, `k`, `v` `[B, H, L, Dh]` (bf16, one CUDA device) where row `i` of sample
/// `b` sees keys `0 .. bounds[b][i]` (`bounds` int32 `[B, L]` on that device, each in `1 ..= L`),
/// with scores scaled by `scale`. Differentiable in q, k, v. The result is a `[B, H, L, Dh]`
/// view of a `[B, L, H, Dh]` tensor, so merging the heads after it copies nothing.
pub fn attend(q: &Tensor, k: &Tensor, v: &Tensor, bounds: &Tensor, scale: f64) -> Result<Tensor> {
    let s = q.size();
    if s.len() != 4 || k.size() != s || v.size() != s {
        bail!("bounded attention: q, k, v must be [B, H, L, Dh] of one shape, got {s:?}, {:?}, {:?}", k.size(), v.size());
    }
    if bounds.size() != [s[0], s[2]] || bounds.kind() != Kind::Int {
        bail!("bounded attention: bounds must be int32 [B, L] = [{}, {}], got {:?} {:?}", s[0], s[2], bounds.size(), bounds.kind());
    }
    if !supported(q.device(), q.kind(), s[3]) {
        bail!("bounded attention: no kernel for {:?} {:?} with head dim {} (CUDA bf16, head dims {HEAD_DIMS:?})", q.device(), q.kind(), s[3]);
    }
    call(q, k, v, bounds, scale)
}

#[cfg(pwm_fused_kernels)]
fn call(q: &Tensor, k: &Tensor, v: &Tensor, bounds: &Tensor, scale: f64) -> Result<Tensor> {
    let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
    // SAFETY: live tensor handles the shim only reads; it checks shapes, dtypes and devices.
    super::fused_ops::owned_result("bounded attention", q, |out, err, len| unsafe { shim::pwm_bounded_attention(p(q), p(k), p(v), p(bounds), scale, out, err, len) })
}

#[cfg(not(pwm_fused_kernels))]
fn call(_q: &Tensor, _k: &Tensor, _v: &Tensor, _bounds: &Tensor, _scale: f64) -> Result<Tensor> {
    bail!("this build has no fused kernels (nvcc was not found or csrc/bounded_attention.cu did not compile; see the build warnings)")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_are_the_span_ends_and_causal_elsewhere() {
        let b = bounds_of(&[vec![(1, 3)], vec![]], 5).unwrap();
        let got: Vec<i32> = Vec::<i32>::try_from(b.flatten(0, -1)).unwrap();
        assert_eq!(got, vec![1, 4, 4, 4, 5, 1, 2, 3, 4, 5]);
        assert!(bounds_of(&[vec![(3, 3)]], 5).unwrap_err().to_string().contains("outside its 5 tokens"));
    }
}
