//! Exact attention for prefix-shaped layouts (every row sees keys `0 ..= i` plus, inside its
//! frame span, the span's later keys) without a mask tensor: `csrc/prefix_attention.cpp`, a
//! libtorch autograd function of causal flash calls merged by logsumexp (docs/ATTENTION.md).
//! tch can define neither autograd functions nor call the flash kernels with an external output
//! and logsumexp, hence the shim.
//!
//! The caller keeps the masked SDPA (the reference, and what a build without the shim runs);
//! [`available`] says which one a tensor gets.
//!
//! Legend: B batch, H heads, L tokens, Dh head dim, n spans of one group, F their length.

use anyhow::{bail, Result};
use tch::{Kind, Tensor};

#[cfg(pwm_prefix_attention)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    extern "C" {
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_prefix_attention(
            q: *mut c_void,
            k: *mut c_void,
            v: *mut c_void,
            groups: *mut *mut c_void,
            n_groups: i64,
            scale: f64,
            out: *mut *mut c_void,
            err: *mut c_char,
            err_len: usize,
        ) -> c_int;
    }
}

/// Whether this build has the shim (`csrc/prefix_attention.cpp` compiled).
pub fn compiled() -> bool {
    cfg!(pwm_prefix_attention)
}

/// Whether [`attend`] takes `q`: a build with the shim and a dtype the flash kernels take
/// (fp32, bf16, fp16; on CUDA fp32 runs the memory-efficient kernel).
pub fn available(q: &Tensor) -> bool {
    compiled() && matches!(q.kind(), Kind::Float | Kind::BFloat16 | Kind::Half)
}

/// Attention of `q`, `k`, `v` `[B, H, L, Dh]` where row `i` sees keys `0 ..= i` and, for a row of
/// a span, the span's later keys. `groups`: per span length F, an int64 `[n, F]` tensor on q's
/// device of flattened row indices `b * L + start + r` (r = 0 .. F ascending), every row in at
/// most one span, F ≥ 2. `scale` multiplies the scores (1/sqrt(Dh) for SDPA's default).
/// Differentiable in q, k, v. `max_row` is the largest index, known on the host where the
/// groups were built: checking it here means the shim never reads a device value (a GPU stall
/// per layer).
pub fn attend(q: &Tensor, k: &Tensor, v: &Tensor, groups: &[Tensor], max_row: i64, scale: f64) -> Result<Tensor> {
    let s = q.size();
    if s.len() != 4 || k.size() != s || v.size() != s {
        bail!("prefix attention: q, k, v must be [B, H, L, Dh] of one shape, got {s:?}, {:?}, {:?}", k.size(), v.size());
    }
    if max_row >= s[0] * s[2] {
        bail!("prefix attention: span row {max_row} lies outside the {} rows of a [B, H, L, Dh] = {s:?} input", s[0] * s[2]);
    }
    if !available(q) {
        bail!("prefix attention: not available for {:?} (shim compiled in: {})", q.kind(), compiled());
    }
    call(q, k, v, groups, scale)
}

#[cfg(pwm_prefix_attention)]
fn call(q: &Tensor, k: &Tensor, v: &Tensor, groups: &[Tensor], scale: f64) -> Result<Tensor> {
    use std::ffi::c_void;
    let p = |t: &Tensor| t.as_ptr() as *mut c_void;
    let mut ptrs: Vec<*mut c_void> = groups.iter().map(p).collect();
    let mut err = [0u8; 512];
    let mut out: *mut c_void = std::ptr::null_mut();
    // SAFETY: q, k, v and every group are live tensor handles the shim only reads; `ptrs` holds
    // `groups.len()` of them.
    let rc = unsafe { shim::pwm_prefix_attention(p(q), p(k), p(v), ptrs.as_mut_ptr(), ptrs.len() as i64, scale, &mut out, err.as_mut_ptr() as *mut _, err.len()) };
    if rc != 0 || out.is_null() {
        bail!("prefix attention ({:?} {:?}): {}", q.size(), q.kind(), super::shim_message(&err));
    }
    // SAFETY: on success the shim hands over a new `at::Tensor*`; the returned `Tensor` owns it.
    Ok(unsafe { Tensor::from_ptr(out as *mut _) })
}

#[cfg(not(pwm_prefix_attention))]
fn call(_q: &Tensor, _k: &Tensor, _v: &Tensor, _groups: &[Tensor], _scale: f64) -> Result<Tensor> {
    bail!("this build has no prefix attention (csrc/prefix_attention.cpp did not compile; see the build warnings)")
}
