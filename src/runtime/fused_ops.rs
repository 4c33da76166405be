//! Fused CUDA kernels compiled into the binary (`csrc/fused_qk.cu`, wrapped as libtorch autograd
//! functions by `csrc/fused_ops.cpp`; tch can launch neither custom kernels nor custom backward
//! passes).
//!
//! [`qk_norm_rotary`] is the per-head LayerNorm + partial rotary of attention's q and k in one
//! kernel each way; [`add3`] the residual sum `attn + mlp + x` of a block in one kernel, and
//! [`add3_layer_norm`] the same sum with the next LayerNorm (inference);
//! [`qkv_decode`] a decode step's q, k and v from the packed projection, written straight into
//! the KV cache; [`adamw_step`] a whole AdamW step over a shard of the flat buffer in one pass
//! (`csrc/fused_adamw.cu`). The caller keeps the unfused composition of the same ops (the
//! reference, and what the CPU and builds without nvcc run); [`fused_available`] says which one
//! a device gets.

use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

#[cfg(pwm_fused_kernels)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    extern "C" {
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_qk_norm_rotary(
            x: *mut c_void,
            weight: *mut c_void,
            bias: *mut c_void,
            cos: *mut c_void,
            sin: *mut c_void,
            eps: f64,
            heads: i64,
            rotary_dim: i64,
            out: *mut *mut c_void,
            err: *mut c_char,
            err_len: usize,
        ) -> c_int;
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_qkv_decode(
            qkv: *mut c_void,
            q_weight: *mut c_void,
            q_bias: *mut c_void,
            k_weight: *mut c_void,
            k_bias: *mut c_void,
            cos: *mut c_void,
            sin: *mut c_void,
            positions: *mut c_void,
            eps: f64,
            heads: i64,
            rotary_dim: i64,
            k_cache: *mut c_void,
            v_cache: *mut c_void,
            gelu_in: *mut c_void,
            gelu_out: *mut c_void,
            out: *mut *mut c_void,
            err: *mut c_char,
            err_len: usize,
        ) -> c_int;
        pub fn pwm_qk_vector_passes() -> i64;
        pub fn pwm_fused_column_sum() -> *mut c_void;
        pub fn pwm_add3(a: *mut c_void, b: *mut c_void, c: *mut c_void, out: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_add3_layer_norm_train(a: *mut c_void, b: *mut c_void, c: *mut c_void, weight: *mut c_void, bias: *mut c_void, eps: f64, x_out: *mut *mut c_void, h_out: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_residual_norm_backwards() -> i64;
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_add3_layer_norm(
            a: *mut c_void,
            b: *mut c_void,
            c: *mut c_void,
            weight: *mut c_void,
            bias: *mut c_void,
            eps: f64,
            x_out: *mut c_void,
            h_out: *mut c_void,
            err: *mut c_char,
            err_len: usize,
        ) -> c_int;
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_adamw_step(
            grad: *mut c_void,
            master: *mut c_void,
            exp_avg: *mut c_void,
            exp_avg_sq: *mut c_void,
            param_out: *mut c_void,
            decay_end: i64,
            lr: f64,
            beta1: f64,
            beta2: f64,
            eps: f64,
            weight_decay: f64,
            bias_correction1: f64,
            bias_correction2_sqrt: f64,
            grad_scale: f64,
            max_blocks: i64,
            err: *mut c_char,
            err_len: usize,
        ) -> c_int;
    }
}

/// The largest head dim the kernels take.
pub const MAX_HEAD_DIM: i64 = 256;

/// Whether this build has the fused kernels (nvcc was found when it was compiled).
pub fn compiled() -> bool {
    cfg!(pwm_fused_kernels)
}

/// Whether tensors on `device` can use the fused kernels: a CUDA device and a build with them.
pub fn fused_available(device: Device) -> bool {
    compiled() && device.is_cuda()
}

/// Whether [`qk_norm_rotary`] takes these inputs: the device has the kernels, `x` and the
/// LayerNorm weight share an fp32/bf16/fp16 dtype, and the head dim is at most [`MAX_HEAD_DIM`].
pub fn qk_norm_rotary_supported(x: &Tensor, weight: &Tensor, head_dim: i64) -> bool {
    let kind = x.kind();
    fused_available(x.device()) && matches!(kind, Kind::Float | Kind::BFloat16 | Kind::Half) && weight.kind() == kind && head_dim <= MAX_HEAD_DIM
}

/// `rotary(LayerNorm(split_heads(x)))` in one fused kernel, differentiable in `x`, `weight` and
/// `bias`: `x_BLD` is a q or k projection `[B, L, H*Dh]`, `weight`/`bias` the LayerNorm's `[Dh]`,
/// `cos`/`sin` `[B|1, 1, L, R]` (as `model::rotary::angles` makes them). Returns `[B, H, L, Dh]`
/// contiguous. Errors (never panics) on shapes, dtypes or devices the kernels do not take.
#[allow(clippy::too_many_arguments)]
pub fn qk_norm_rotary(x_BLD: &Tensor, weight: &Tensor, bias: &Tensor, cos: &Tensor, sin: &Tensor, eps: f64, heads: i64, rotary_dim: i64) -> Result<Tensor> {
    if !fused_available(x_BLD.device()) {
        bail!("fused qk-norm rotary: no fused kernels for {:?} (compiled in: {})", x_BLD.device(), compiled());
    }
    call(x_BLD, weight, bias, cos, sin, eps, heads, rotary_dim)
}

/// How many passes of [`qk_norm_rotary`] (forwards and backwards) ran the kernels' vector form
/// in this process (`csrc/fused_qk_vec.cuh`; `PWM_QK_VECTOR=0` turns it off): lets a test see
/// that the paper's head shapes take it. 0 without the kernels.
pub fn qk_vector_passes() -> i64 {
    #[cfg(pwm_fused_kernels)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_qk_vector_passes() };
    #[cfg(not(pwm_fused_kernels))]
    0
}

/// The entry point of the bias gradients' column-sum kernel (`csrc/column_sum.cu`), which
/// [`super::linear_grad`] hands to its shim: null without the kernels.
pub(crate) fn column_sum_entry() -> *mut std::ffi::c_void {
    #[cfg(pwm_fused_kernels)]
    // SAFETY: returns a function pointer; calls nothing.
    return unsafe { shim::pwm_fused_column_sum() };
    #[cfg(not(pwm_fused_kernels))]
    std::ptr::null_mut()
}

/// Whether [`add3`] takes these summands: the device has the kernels, one shape and one
/// fp32/bf16/fp16 dtype.
pub fn add3_supported(a: &Tensor, b: &Tensor, c: &Tensor) -> bool {
    let kind = a.kind();
    fused_available(a.device()) && matches!(kind, Kind::Float | Kind::BFloat16 | Kind::Half) && [b, c].iter().all(|t| t.kind() == kind && t.size() == a.size())
}

/// `a + b + c` in one kernel, summed in fp32 and rounded once, differentiable in all three.
pub fn add3(a: &Tensor, b: &Tensor, c: &Tensor) -> Result<Tensor> {
    if !fused_available(a.device()) {
        bail!("fused residual sum: no fused kernels for {:?} (compiled in: {})", a.device(), compiled());
    }
    #[cfg(pwm_fused_kernels)]
    {
        let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
        // SAFETY: as in `call`.
        owned_result("fused residual sum", a, |out, err, len| unsafe { shim::pwm_add3(p(a), p(b), p(c), out, err, len) })
    }
    #[cfg(not(pwm_fused_kernels))]
    {
        let _ = (b, c);
        unreachable!("fused_available is false without the kernels")
    }
}

/// The widest row [`add3_layer_norm`] takes (`kAdd3NormMaxDim` in `csrc/fused_add.h`).
pub const ADD3_NORM_MAX_DIM: i64 = 4096;

/// Whether inference steps fuse a block's residual sum with the next LayerNorm
/// ([`add3_layer_norm`]): on unless `PWM_RESIDUAL_NORM=0` (the A/B switch). On an H200
/// (2026-12-24, benches/RESULTS.md round 16) it took planning from 85.0 to 81.8 ms alone.
pub fn residual_norm_enabled() -> bool {
    super::env_switch("PWM_RESIDUAL_NORM", true)
}

/// Whether [`add3_layer_norm`] takes these summands and a LayerNorm `weight`: one
/// fp32/bf16/fp16 dtype on a device with the kernels, `a` and `c` of one shape and `b` of that
/// shape or one row `[D]` (a bias, added to every row), a width up to [`ADD3_NORM_MAX_DIM`] and
/// a weight of that width, with no gradient to record.
pub fn add3_layer_norm_supported(a: &Tensor, b: &Tensor, c: &Tensor, weight: &Tensor) -> bool {
    let dim = a.size().last().copied().unwrap_or(0);
    let b_fits = b.size() == a.size() || (b.size() == [dim] && a.dim() > 1);
    add3_supported(a, c, c)
        && b_fits
        && b.kind() == a.kind()
        && (1..=ADD3_NORM_MAX_DIM).contains(&dim)
        && weight.size() == [dim]
        && weight.kind() == a.kind()
        // No gradient to record: grad mode off, or nothing requiring one (a bias `b` is a
        // variable, which says `requires_grad` even under `no_grad`).
        && !(super::grad_mode_enabled() && [a, b, c, weight].iter().any(|t| t.requires_grad()))
}

/// Whether training fuses a block's residual sum with the next LayerNorm
/// ([`add3_layer_norm_train`]): on unless `PWM_TRAIN_RESIDUAL_NORM=0` (the A/B switch).
pub fn train_residual_norm_enabled() -> bool {
    super::env_switch("PWM_TRAIN_RESIDUAL_NORM", true)
}

/// Whether [`add3_layer_norm_train`] takes these summands and a LayerNorm `weight`: bf16 or
/// fp16 on a device with the kernels, three summands of one shape, and a width that is a
/// multiple of 8 up to [`ADD3_NORM_MAX_DIM`] with a weight of that width and dtype.
pub fn add3_layer_norm_train_supported(a: &Tensor, b: &Tensor, c: &Tensor, weight: &Tensor) -> bool {
    let dim = a.size().last().copied().unwrap_or(0);
    matches!(a.kind(), Kind::BFloat16 | Kind::Half) && add3_supported(a, b, c) && dim % 8 == 0 && (8..=ADD3_NORM_MAX_DIM).contains(&dim) && weight.size() == [dim] && weight.kind() == a.kind()
}

/// How many backward passes of [`add3_layer_norm_train`] this process ran (0 without the
/// kernels): lets a test see that training took the fused node.
pub fn residual_norm_backwards() -> i64 {
    #[cfg(pwm_fused_kernels)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_residual_norm_backwards() };
    #[cfg(not(pwm_fused_kernels))]
    0
}

/// Training: `x = a + b + c` and `h = LayerNorm(x)` with `weight`, `bias` and `eps`, as one
/// autograd node with one kernel each way (`csrc/fused_add.cu`): the backward hands each summand
/// the whole gradient at `x` (from x's other reader plus the norm's) and gives the norm's weight
/// and bias gradients, recomputing the statistics from `x`. Returns `(x, h)`; values and
/// gradients are those of [`add3`] then `layer_norm` up to fp32 rounding.
pub fn add3_layer_norm_train(a: &Tensor, b: &Tensor, c: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<(Tensor, Tensor)> {
    if !add3_layer_norm_train_supported(a, b, c, weight) {
        bail!("training residual sum + LayerNorm: no kernel for {:?} {:?}, {:?}, {:?} and a weight {:?} (bf16 or fp16 summands of one shape on a device with the kernels, a width that is a multiple of 8 up to {ADD3_NORM_MAX_DIM})", a.size(), a.kind(), b.size(), c.size(), weight.size());
    }
    #[cfg(pwm_fused_kernels)]
    {
        use std::ffi::c_void;
        let p = |t: &Tensor| t.as_ptr() as *mut c_void;
        let (mut x, mut h): (*mut c_void, *mut c_void) = (std::ptr::null_mut(), std::ptr::null_mut());
        let mut err = [0u8; 512];
        // SAFETY: live tensor handles the shim only reads; on success it writes two new handles.
        let rc = unsafe { shim::pwm_add3_layer_norm_train(p(a), p(b), p(c), p(weight), p(bias), eps, &mut x, &mut h, err.as_mut_ptr() as *mut _, err.len()) };
        if rc != 0 || x.is_null() || h.is_null() {
            bail!("training residual sum + LayerNorm ({:?} {:?}): {}", a.size(), a.kind(), super::shim_message(&err));
        }
        // SAFETY: each is a new `at::Tensor*` the shim handed over; each `Tensor` owns one.
        Ok(unsafe { (Tensor::from_ptr(x as *mut _), Tensor::from_ptr(h as *mut _)) })
    }
    #[cfg(not(pwm_fused_kernels))]
    {
        let _ = (bias, eps);
        unreachable!("add3_layer_norm_train_supported is false without the kernels")
    }
}

static ADD3_LAYER_NORM_CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// How many times [`add3_layer_norm`] ran in this process (graph replays do not call it again):
/// lets a test see that a model's steps took the fused kernel rather than its composition.
pub fn add3_layer_norm_calls() -> usize {
    ADD3_LAYER_NORM_CALLS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Inference only: `x = a + b + c` (as [`add3`]; `b` may be one row `[D]`, added to every row)
/// and `h = LayerNorm(x)` with `weight`, `bias` and `eps` over the last dimension, in one
/// kernel; returns `(x, h)`. Call it under `no_grad`.
pub fn add3_layer_norm(a: &Tensor, b: &Tensor, c: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<(Tensor, Tensor)> {
    if !fused_available(a.device()) {
        bail!("fused residual sum + LayerNorm: no fused kernels for {:?} (compiled in: {})", a.device(), compiled());
    }
    #[cfg(pwm_fused_kernels)]
    {
        let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
        let (x, h) = (a.f_empty_like()?, a.f_empty_like()?);
        let mut err = [0u8; 512];
        // SAFETY: live tensor handles; the shim checks shapes, dtypes, devices and contiguity
        // before it writes into x and h.
        let rc = unsafe { shim::pwm_add3_layer_norm(p(a), p(b), p(c), p(weight), p(bias), eps, p(&x), p(&h), err.as_mut_ptr() as *mut _, err.len()) };
        if rc != 0 {
            bail!("fused residual sum + LayerNorm ({:?} {:?}): {}", a.size(), a.kind(), super::shim_message(&err));
        }
        ADD3_LAYER_NORM_CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok((x, h))
    }
    #[cfg(not(pwm_fused_kernels))]
    {
        let _ = (b, c, weight, bias, eps);
        unreachable!("fused_available is false without the kernels")
    }
}

/// Runs a shim entry point that returns a new `at::Tensor*` through its `out` argument and
/// turns a failure into an error naming `what` and `x`'s shape and dtype.
#[cfg(pwm_fused_kernels)]
pub(crate) fn owned_result(what: &str, x: &Tensor, f: impl FnOnce(*mut *mut std::ffi::c_void, *mut std::ffi::c_char, usize) -> std::ffi::c_int) -> Result<Tensor> {
    let mut err = [0u8; 512];
    let mut out: *mut std::ffi::c_void = std::ptr::null_mut();
    let rc = f(&mut out, err.as_mut_ptr() as *mut _, err.len());
    if rc != 0 || out.is_null() {
        bail!("{what} ({:?} {:?}): {}", x.size(), x.kind(), super::shim_message(&err));
    }
    // SAFETY: on success the shim hands over a new `at::Tensor*`; the returned `Tensor` owns it
    // (freed by its drop).
    Ok(unsafe { Tensor::from_ptr(out as *mut _) })
}

#[cfg(pwm_fused_kernels)]
#[allow(clippy::too_many_arguments)]
fn call(x: &Tensor, weight: &Tensor, bias: &Tensor, cos: &Tensor, sin: &Tensor, eps: f64, heads: i64, rotary_dim: i64) -> Result<Tensor> {
    let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
    let what = format!("fused qk-norm rotary (heads {heads}, rotary dim {rotary_dim})");
    // SAFETY: all five are live tensor handles the shim only reads.
    owned_result(&what, x, |out, err, len| unsafe { shim::pwm_qk_norm_rotary(p(x), p(weight), p(bias), p(cos), p(sin), eps, heads, rotary_dim, out, err, len) })
}

#[cfg(not(pwm_fused_kernels))]
#[allow(clippy::too_many_arguments)]
fn call(_x: &Tensor, _weight: &Tensor, _bias: &Tensor, _cos: &Tensor, _sin: &Tensor, _eps: f64, _heads: i64, _rotary_dim: i64) -> Result<Tensor> {
    bail!("this build has no fused kernels (nvcc was not found or csrc/fused_qk.cu did not compile; see the build warnings)")
}

/// The inputs of [`qkv_decode`]: one layer's packed projection output and what it goes through.
pub struct DecodeQkv<'a> {
    /// The packed q|k|v projection `[B, T, 3 H*Dh]`: the width contiguous, rows evenly spaced
    /// (contiguous, or the leading columns of a wider packed GEMM's output).
    pub qkv: &'a Tensor,
    /// The q and k LayerNorms' (weight, bias), `[Dh]` each.
    pub q_norm: (&'a Tensor, &'a Tensor),
    pub k_norm: (&'a Tensor, &'a Tensor),
    pub eps: f64,
    /// Rotary angles `[B|1, 1, T, R]`.
    pub cos: &'a Tensor,
    pub sin: &'a Tensor,
    pub heads: i64,
    pub rotary_dim: i64,
    /// Where the step's rows go in the cache: int64 `[T]` on the device.
    pub positions: &'a Tensor,
    /// The layer's caches `[B, H, M, Dh]`, contiguous, written in place.
    pub k_cache: &'a Tensor,
    pub v_cache: &'a Tensor,
    /// The MLP's fc1 output and where its GELU (tanh) goes, `[B, T, F]` each (width contiguous,
    /// rows evenly spaced: columns of a packed block's GEMMs), done in the same launch; `None`
    /// leaves the GELU to the caller.
    pub gelu: Option<(&'a Tensor, &'a Tensor)>,
}

/// Whether decode steps use [`qkv_decode`]: on unless `PWM_DECODE_QKV=0` (the A/B switch). On
/// an H200 (2026-12-24, benches/RESULTS.md round 16) it took planning from 85.0 to 77.2 ms
/// alone, and to 75.3 ms with the fused residual norm.
pub fn qkv_decode_enabled() -> bool {
    super::env_switch("PWM_DECODE_QKV", true)
}

/// Whether [`qkv_decode`] takes a `[B, T, 3 H*Dh]` projection of `qkv`'s dtype with head dim
/// `head_dim`: the fused kernels on its device, fp32/bf16/fp16, its width contiguous and its
/// rows evenly spaced (as [`DecodeQkv::qkv`] says).
pub fn qkv_decode_supported(qkv: &Tensor, head_dim: i64) -> bool {
    let (size, stride) = (qkv.size(), qkv.stride());
    let rows_ok = size.len() == 3 && stride[2] == 1 && stride[1] >= size[2] && (size[0] == 1 || stride[0] == size[1] * stride[1]);
    fused_available(qkv.device()) && matches!(qkv.kind(), Kind::Float | Kind::BFloat16 | Kind::Half) && rows_ok && head_dim <= MAX_HEAD_DIM
}

static QKV_DECODE_CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// How many times [`qkv_decode`] was called in this process (a captured CUDA graph's replays
/// do not call it again): lets a test see that a model's decode steps took the kernel.
pub fn qkv_decode_calls() -> usize {
    QKV_DECODE_CALLS.load(std::sync::atomic::Ordering::Relaxed)
}

/// A decode step's attention inputs in one kernel: returns q = rotary(LayerNorm_q(q part))
/// `[B, H, T, Dh]`, and writes rotary(LayerNorm_k(k part)) and the v part into the caches at the
/// step's positions (where the composition runs two qk kernels and two `index_copy_`), and the
/// MLP's GELU where [`DecodeQkv::gelu`] asks for it. Forward
/// only: call it under `no_grad`. Errors (never panics) on inputs the kernel does not take.
pub fn qkv_decode(a: &DecodeQkv) -> Result<Tensor> {
    if !fused_available(a.qkv.device()) {
        bail!("fused decode q/k/v: no fused kernels for {:?} (compiled in: {})", a.qkv.device(), compiled());
    }
    #[cfg(pwm_fused_kernels)]
    {
        let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
        let what = format!("fused decode q/k/v (qkv {:?}, heads {})", a.qkv.size(), a.heads);
        // SAFETY: live tensor handles; the shim checks shapes, dtypes, devices and contiguity
        // before it writes into the caches.
        let q = owned_result(&what, a.qkv, |out, err, len| unsafe {
            shim::pwm_qkv_decode(
                p(a.qkv), p(a.q_norm.0), p(a.q_norm.1), p(a.k_norm.0), p(a.k_norm.1), p(a.cos), p(a.sin), p(a.positions), a.eps, a.heads, a.rotary_dim,
                p(a.k_cache), p(a.v_cache), a.gelu.map_or(std::ptr::null_mut(), |g| p(g.0)), a.gelu.map_or(std::ptr::null_mut(), |g| p(g.1)), out, err, len,
            )
        })?;
        QKV_DECODE_CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok(q)
    }
    #[cfg(not(pwm_fused_kernels))]
    unreachable!("fused_available is false without the kernels")
}

/// The scalars of one AdamW step, as `optim::AdamW::step` computes them.
#[derive(Debug, Clone, Copy)]
pub struct AdamWScalars {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// `1 − β1ᵗ`.
    pub bias_correction1: f64,
    /// `√(1 − β2ᵗ)`.
    pub bias_correction2_sqrt: f64,
    /// Elements `[0, decay_end)` of the shard are weight-decayed.
    pub decay_end: i64,
    /// The factor the gradient is multiplied by as it is read (unscaling and clipping).
    pub grad_scale: f64,
    /// At most this many blocks of 1024 threads (one a multiprocessor) when > 0, leaving the
    /// rest of the card to other streams (`optim::pipeline`); 0 fills the card.
    pub max_blocks: i64,
}

/// Whether [`adamw_step`] takes this gradient and master: a CUDA device with the kernels, an
/// fp32 master and an fp32/bf16/fp16 gradient.
pub fn adamw_supported(grad: &Tensor, master: &Tensor) -> bool {
    fused_available(master.device()) && master.kind() == Kind::Float && matches!(grad.kind(), Kind::Float | Kind::BFloat16 | Kind::Half)
}

/// One AdamW step in one kernel: updates `master`, `exp_avg` and `exp_avg_sq` (fp32, `[n]`) in
/// place from `grad` (`[n]`), and writes the new master, rounded, into `param_out` (the
/// parameters' own `[n]` slice, when the master is a separate copy). All contiguous on one CUDA
/// device. The same maths as the composition in `optim::adamw`, within fp32 rounding.
pub fn adamw_step(grad: &Tensor, master: &Tensor, exp_avg: &Tensor, exp_avg_sq: &Tensor, param_out: Option<&Tensor>, s: &AdamWScalars) -> Result<()> {
    if !fused_available(master.device()) {
        bail!("fused AdamW: no fused kernels for {:?} (compiled in: {})", master.device(), compiled());
    }
    #[cfg(pwm_fused_kernels)]
    {
        let p = |t: &Tensor| t.as_ptr() as *mut std::ffi::c_void;
        let mut err = [0u8; 512];
        // SAFETY: live tensor handles; the shim checks devices, dtypes, lengths and contiguity
        // before it writes through them.
        let rc = unsafe {
            shim::pwm_adamw_step(
                p(grad), p(master), p(exp_avg), p(exp_avg_sq), param_out.map_or(std::ptr::null_mut(), p), s.decay_end,
                s.lr, s.beta1, s.beta2, s.eps, s.weight_decay, s.bias_correction1, s.bias_correction2_sqrt, s.grad_scale,
                s.max_blocks, err.as_mut_ptr() as *mut _, err.len(),
            )
        };
        if rc != 0 {
            bail!("fused AdamW ({} elements, gradient {:?}): {}", master.numel(), grad.kind(), super::shim_message(&err));
        }
        Ok(())
    }
    #[cfg(not(pwm_fused_kernels))]
    {
        let _ = (grad, exp_avg, exp_avg_sq, param_out, s);
        unreachable!("fused_available is false without the kernels")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_never_gets_the_fused_kernels_and_asking_is_an_error() {
        assert!(!fused_available(Device::Cpu));
        let x = Tensor::zeros([1, 2, 8], (Kind::Float, Device::Cpu));
        let w = Tensor::ones([4], (Kind::Float, Device::Cpu));
        assert!(!qk_norm_rotary_supported(&x, &w, 4));
        let cs = Tensor::ones([1, 1, 2, 2], (Kind::Float, Device::Cpu));
        let e = qk_norm_rotary(&x, &w, &w, &cs, &cs, 1e-5, 2, 2).unwrap_err().to_string();
        assert!(e.contains("no fused kernels for Cpu"), "{e}");
        assert!(!add3_supported(&x, &x, &x));
        assert!(add3(&x, &x, &x).unwrap_err().to_string().contains("no fused kernels for Cpu"));
        let n = Tensor::ones([8], (Kind::Float, Device::Cpu));
        assert!(!add3_layer_norm_supported(&x, &x, &x, &n));
        assert!(add3_layer_norm(&x, &x, &x, &n, &n, 1e-5).unwrap_err().to_string().contains("no fused kernels for Cpu"));
        let v = Tensor::zeros([4], (Kind::Float, Device::Cpu));
        assert!(!adamw_supported(&v, &v));
        let s = AdamWScalars { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, bias_correction1: 0.1, bias_correction2_sqrt: 0.03, decay_end: 0, grad_scale: 1.0, max_blocks: 0 };
        assert!(adamw_step(&v, &v, &v, &v, None, &s).unwrap_err().to_string().contains("no fused kernels for Cpu"));
    }
}
