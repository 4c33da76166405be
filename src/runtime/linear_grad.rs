//! A linear layer whose backward adds the weight gradient into the weight's `.grad` in the
//! gradient GEMM itself (`csrc/linear_grad.cpp`; Megatron-LM's gradient-accumulation fusion).
//!
//! Once the engine has bound every `.grad` into its flat gradient buffer, a plain `linear`'s
//! backward writes dW to a temporary and autograd's AccumulateGrad adds it into the buffer: an
//! extra pass over every weight, reading two and writing one copy of it, each backward. With
//! the shim the GEMM accumulates (`grad.addmm_(dyᵀ, x)`, summed in fp32 and rounded once) and
//! returns no weight gradient; AccumulateGrad, which still runs after it, adds nothing but calls
//! the weight's post-accumulate-grad hook, so the data-parallel reducer's bucket bookkeeping
//! (`dist::overlap`) sees the same events (the tests below pin that). A weight without a `.grad` yet,
//! or with one of another dtype or layout, gets its gradient the usual way.
//!
//! On CUDA the same layer pads a wide output whose width is not a multiple of 8 (the LM head's
//! 66 690-word vocabulary) to one: the forward multiplies by the weight with zero rows appended
//! (a copy) and returns the product's leading columns, rows 16 bytes apart, and the backward
//! pads the incoming gradient with zero columns. cuBLAS runs its fast kernels only where a
//! GEMM's extents and leading dimensions are multiples of 8 (`PWM_ALIGN_ROWS=0` keeps plain
//! rows).
//!
//! tch can define no autograd function, hence the shim. `PWM_GRAD_INTO_SLOT=0` turns it off
//! (the A/B switch of the benchmarks); a build without the shim runs `linear`.

use super::env_switch;
use anyhow::{bail, Result};
use tch::Tensor;

#[cfg(pwm_linear_grad)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    extern "C" {
        pub fn pwm_linear_into_grad(x: *mut c_void, weight: *mut c_void, bias: *mut c_void, out_align: i64, out: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        #[allow(clippy::too_many_arguments)]
        pub fn pwm_shared_input_linears(x: *mut c_void, weights: *const *mut c_void, biases: *const *mut c_void, w_out: *mut c_void, b_out: *mut c_void, outs: *mut *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_linear_into_grad_count() -> i64;
        pub fn pwm_shared_input_backward_count() -> i64;
        pub fn pwm_linear_grad_use_column_sum(f: *mut c_void);
        pub fn pwm_linear_grad_use_gelu_gemms(forward: *mut c_void, backward: *mut c_void);
        pub fn pwm_bias_sums_in_place() -> i64;
        pub fn pwm_linear_padded_gradients_in_place() -> i64;
    }
}

/// Whether this build has the shim (`csrc/linear_grad.cpp` compiled).
pub fn compiled() -> bool {
    cfg!(pwm_linear_grad)
}

/// Whether layers should call [`linear`]: the shim is compiled in and not switched off
/// (`PWM_GRAD_INTO_SLOT=0`).
pub fn enabled() -> bool {
    compiled() && env_switch("PWM_GRAD_INTO_SLOT", true)
}

/// How many backward passes of this process added a weight gradient into its `.grad` in place
/// (0 without the shim): what tests assert to know the fused path ran.
pub fn accumulated_in_place() -> i64 {
    #[cfg(pwm_linear_grad)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_linear_into_grad_count() };
    #[cfg(not(pwm_linear_grad))]
    0
}

/// How many bias gradients of this process the GPU column-sum kernel added into `.grad` in
/// place (0 without the shim or the kernels).
pub fn bias_sums_in_place() -> i64 {
    #[cfg(pwm_linear_grad)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_bias_sums_in_place() };
    #[cfg(not(pwm_linear_grad))]
    0
}

/// How many padded-row backward passes (the LM head's) of this process took their gradient's
/// own padded storage instead of a zero-padded copy (the fused cross-entropy's gradient,
/// [`super::cross_entropy`]; 0 without the shim).
pub fn padded_gradients_in_place() -> i64 {
    #[cfg(pwm_linear_grad)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_linear_padded_gradients_in_place() };
    #[cfg(not(pwm_linear_grad))]
    0
}

/// Hands the shim the GPU kernels it cannot link itself (it builds without CUDA), once: the bias
/// gradients' column sums (`csrc/column_sum.cu`) and the GEMMs with the MLP's GELU in their
/// epilogues ([`super::gelu_gemm`]). `PWM_BIAS_COLUMN_SUM=0` and `PWM_GELU_EPILOGUE=0` make them
/// decline every call (libtorch's ops then), without a restart.
#[cfg(pwm_linear_grad)]
fn hand_over_kernels() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let entry = super::fused_ops::column_sum_entry();
        if !entry.is_null() {
            // SAFETY: a function pointer of the type the shim expects (`ColumnSum`), valid for
            // the life of the process.
            unsafe { shim::pwm_linear_grad_use_column_sum(entry) };
        }
        let (forward, backward) = super::gelu_gemm::entries();
        if !forward.is_null() && !backward.is_null() {
            // SAFETY: function pointers of the types the shim expects (`GeluLinear`,
            // `DgeluLinear`), valid for the life of the process.
            unsafe { shim::pwm_linear_grad_use_gelu_gemms(forward, backward) };
        }
    });
}

/// Elements between the starts of two output rows that cuBLAS's fastest 16-bit kernels need:
/// 16 bytes.
const ALIGNED_ROW_ELEMENTS: i64 = 8;

/// Narrower outputs keep plain rows: their GEMMs are small whatever the kernel, and their
/// consumers (the waypoint head's few columns) need not meet a padded stride.
const MIN_PADDED_WIDTH: i64 = 1024;

/// Whether [`linear`] gives outputs on CUDA 16-byte aligned rows (`PWM_ALIGN_ROWS`, default on;
/// `0` for the benchmarks' A/B).
pub fn aligns_rows() -> bool {
    env_switch("PWM_ALIGN_ROWS", true)
}

/// How many backward passes of [`shared_input`] nodes this process ran (0 without the shim).
pub fn shared_input_backwards() -> i64 {
    #[cfg(pwm_linear_grad)]
    // SAFETY: reads an atomic counter.
    return unsafe { shim::pwm_shared_input_backward_count() };
    #[cfg(not(pwm_linear_grad))]
    0
}

/// `x Wᵀ + b` of `x` `[..., in]`, `weight` `[out, in]`, `bias` `[out]`, whose backward adds dW
/// into `weight.grad()` in place where that is defined (see the module docs). On CUDA, an
/// output of at least 1024 columns that are not a multiple of 8 (the LM head's vocabulary) gets
/// 16-byte aligned rows ([`linear_with_row_alignment`], unless [`aligns_rows`] is off);
/// otherwise the forward is libtorch's `linear`.
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let wide = weight.size().first().is_some_and(|&out| out >= MIN_PADDED_WIDTH);
    let align = if wide && weight.device().is_cuda() && aligns_rows() { ALIGNED_ROW_ELEMENTS } else { 1 };
    linear_with_row_alignment(x, weight, bias, align)
}

/// [`linear`] with `out` padded to a multiple of `align` inside (module docs): the result is
/// `[..., out]` with rows `align`-rounded elements apart, not contiguous, when `out` is not a
/// multiple already. Values and gradients are those of `linear`.
pub fn linear_with_row_alignment(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, align: i64) -> Result<Tensor> {
    let w = weight.size();
    if w.len() != 2 || x.dim() == 0 || x.size().last() != Some(&w[1]) {
        bail!("linear: input {:?} does not match a weight of shape {w:?} (expected [..., {}])", x.size(), w.get(1).copied().unwrap_or(0));
    }
    if align < 1 {
        bail!("linear: row alignment must be at least 1 element, got {align}");
    }
    call(x, weight, bias, align)
}

#[cfg(pwm_linear_grad)]
fn call(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, align: i64) -> Result<Tensor> {
    use std::ffi::c_void;
    hand_over_kernels();
    let p = |t: &Tensor| t.as_ptr() as *mut c_void;
    let mut err = [0u8; 512];
    let mut out: *mut c_void = std::ptr::null_mut();
    // SAFETY: x, weight and bias are live tensor handles the shim only reads (a null bias is
    // "none").
    let rc = unsafe { shim::pwm_linear_into_grad(p(x), p(weight), bias.map_or(std::ptr::null_mut(), p), align, &mut out, err.as_mut_ptr() as *mut _, err.len()) };
    if rc != 0 || out.is_null() {
        bail!("linear ({:?} × {:?}ᵀ): {}", x.size(), weight.size(), super::shim_message(&err));
    }
    // SAFETY: on success the shim hands over a new `at::Tensor*`; the returned `Tensor` owns it.
    Ok(unsafe { Tensor::from_ptr(out as *mut _) })
}

#[cfg(not(pwm_linear_grad))]
fn call(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, _align: i64) -> Result<Tensor> {
    Ok(x.f_linear(weight, bias)?)
}

/// Whether a block's four input projections run as one [`shared_input`] node where a gradient
/// is recorded: [`enabled`] and `PWM_SHARED_INPUT_GRAD` not `0` (the benchmarks' A/B).
pub fn shared_input_enabled() -> bool {
    enabled() && env_switch("PWM_SHARED_INPUT_GRAD", true)
}

/// Whether that node also runs the rest of the MLP (GELU and fc2, [`shared_input`]'s `mlp`):
/// [`shared_input_enabled`] and `PWM_SHARED_INPUT_MLP` not `0` (the benchmarks' A/B).
pub fn shared_input_mlp_enabled() -> bool {
    shared_input_enabled() && env_switch("PWM_SHARED_INPUT_MLP", true)
}

/// `x W_iᵀ + b_i` of four layers `(W_i, b_i)` that read one `x` `[..., in]` (a Phi block's q, k,
/// v and fc1), as one autograd node: its backward adds the four input gradients inside the
/// GEMMs that form them (`addmm_`, beta = 1) where autograd would sum four products in three more
/// passes, and adds each dW into its weight's `.grad` as [`linear`] does. Values and gradients
/// are those of four `linear`s.
///
/// With `mlp` = fc2's `(W, b)` the fourth output is the MLP's, `fc2(gelu_tanh(fc1(x)))`, and on
/// CUDA the GELU and its derivative run in the epilogues of the GEMMs either side of it
/// ([`super::gelu_gemm`]); values and gradients are those of the composition up to rounding.
pub fn shared_input(x: &Tensor, layers: [(&Tensor, &Tensor); 4], mlp: Option<(&Tensor, &Tensor)>) -> Result<[Tensor; 4]> {
    for (i, (w, b)) in layers.iter().enumerate() {
        let s = w.size();
        if s.len() != 2 || x.dim() == 0 || x.size().last() != Some(&s[1]) || b.size() != [s[0]] {
            bail!("shared-input linears: input {:?} does not match layer {i}'s weight {s:?} and bias {:?}", x.size(), b.size());
        }
    }
    if let Some((w, b)) = mlp {
        let (s, fc1) = (w.size(), layers[3].0.size()[0]);
        if s.len() != 2 || s[1] != fc1 || b.size() != [s[0]] {
            bail!("shared-input linears: the MLP's second layer (weight {s:?}, bias {:?}) does not take fc1's {fc1} outputs", b.size());
        }
    }
    shared_input_call(x, layers, mlp)
}

#[cfg(pwm_linear_grad)]
fn shared_input_call(x: &Tensor, layers: [(&Tensor, &Tensor); 4], mlp: Option<(&Tensor, &Tensor)>) -> Result<[Tensor; 4]> {
    use std::ffi::c_void;
    let p = |t: &Tensor| t.as_ptr() as *mut c_void;
    hand_over_kernels();
    let (weights, biases) = (layers.map(|(w, _)| p(w)), layers.map(|(_, b)| p(b)));
    let (w_out, b_out) = mlp.map_or((std::ptr::null_mut(), std::ptr::null_mut()), |(w, b)| (p(w), p(b)));
    let mut outs: [*mut c_void; 4] = [std::ptr::null_mut(); 4];
    let mut err = [0u8; 512];
    // SAFETY: live tensor handles the shim only reads (null w_out / b_out: no MLP); on success
    // it writes four new handles.
    let rc = unsafe { shim::pwm_shared_input_linears(p(x), weights.as_ptr(), biases.as_ptr(), w_out, b_out, outs.as_mut_ptr(), err.as_mut_ptr() as *mut _, err.len()) };
    if rc != 0 || outs.iter().any(|o| o.is_null()) {
        bail!("shared-input linears of {:?}: {}", x.size(), super::shim_message(&err));
    }
    // SAFETY: each is a new `at::Tensor*` the shim handed over; each `Tensor` owns one.
    Ok(outs.map(|o| unsafe { Tensor::from_ptr(o as *mut _) }))
}

#[cfg(not(pwm_linear_grad))]
fn shared_input_call(x: &Tensor, layers: [(&Tensor, &Tensor); 4], mlp: Option<(&Tensor, &Tensor)>) -> Result<[Tensor; 4]> {
    let [a, b, c, d] = layers.map(|(w, bias)| x.f_linear(w, Some(bias)));
    let d = match mlp {
        Some((w, bias)) => d?.f_gelu("tanh")?.f_linear(w, Some(bias)),
        None => d,
    };
    Ok([a?, b?, c?, d?])
}

#[cfg(all(test, pwm_linear_grad, pwm_grad_hooks))]
mod tests {
    use super::*;
    use crate::runtime::grad_hooks::{set_grad, GradReadyHooks};
    use tch::{Device, Kind};

    /// Deterministic values of about unit size (not the global RNG, which the test threads share).
    fn randn(shape: &[i64], seed: i64) -> Tensor {
        let n: i64 = shape.iter().product();
        (Tensor::arange(n, (Kind::Double, Device::Cpu)) * (0.7 + seed as f64) + seed as f64).sin().view(shape)
    }

    /// Gradients of `sum(y * r)` for y = linear(x, w, b), through the shim with rows `align`
    /// elements apart, or libtorch's linear (`None`).
    fn grads(align: Option<i64>, preset: Option<(&Tensor, &Tensor)>) -> (Tensor, Tensor, Tensor) {
        let x = randn(&[2, 5, 4], 1).set_requires_grad(true);
        let w = randn(&[3, 4], 2).set_requires_grad(true);
        let b = randn(&[3], 3).set_requires_grad(true);
        let r = randn(&[2, 5, 3], 4);
        if let Some((gw, gb)) = preset {
            set_grad(&w, gw).unwrap();
            set_grad(&b, gb).unwrap();
        }
        let y = match align {
            Some(a) => linear_with_row_alignment(&x, &w, Some(&b), a).unwrap(),
            None => x.linear(&w, Some(&b)),
        };
        assert!(max_diff(&y, &x.linear(&w, Some(&b))) < 1e-12);
        (y * &r).sum(Kind::Double).backward();
        (x.grad(), w.grad(), b.grad())
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn gradients_equal_libtorch_linear_with_and_without_a_preset_grad() {
        let (dx, dw, db) = grads(None, None);
        // No `.grad` yet: dW comes back through autograd (the in-place count of this test's
        // weight cannot be told apart from other tests' here, so only the values are checked).
        let (sx, sw, sb) = grads(Some(1), None);
        assert!(max_diff(&dx, &sx) < 1e-12 && max_diff(&dw, &sw) < 1e-12 && max_diff(&db, &sb) < 1e-12);
        // A `.grad` that already holds values (a view into a flat buffer): dW is added into it,
        // in place, and the buffer around the view is untouched.
        let flat = Tensor::full([20], 0.5, (Kind::Double, Device::Cpu));
        let (gw, gb) = (flat.narrow(0, 1, 12).view([3, 4]), flat.narrow(0, 15, 3));
        let before = accumulated_in_place();
        let (_, sw, sb) = grads(Some(1), Some((&gw, &gb)));
        assert!(accumulated_in_place() > before, "the backward took the in-place path");
        assert_eq!(sw.data_ptr(), gw.data_ptr(), "the weight's .grad is still the flat buffer's view");
        assert!(max_diff(&sw, &(&dw + 0.5)) < 1e-12 && max_diff(&sb, &(&db + 0.5)) < 1e-12);
        let f = Vec::<f64>::try_from(&flat).unwrap();
        assert_eq!((f[0], f[13], f[14], f[18], f[19]), (0.5, 0.5, 0.5, 0.5, 0.5));
    }

    #[test]
    fn rows_padded_to_an_alignment_change_no_value_or_gradient() {
        let (dx, dw, db) = grads(None, None);
        let x = randn(&[2, 5, 4], 1);
        let (w, b) = (randn(&[3, 4], 2), randn(&[3], 3));
        // 3 outputs in rows 8 elements apart: not contiguous, yet equal to `linear`.
        let y = linear_with_row_alignment(&x, &w, Some(&b), 8).unwrap();
        assert_eq!((y.size(), y.stride()), (vec![2, 5, 3], vec![40, 8, 1]));
        assert!(!y.is_contiguous());
        // A width that is a multiple already keeps plain rows.
        let w8 = randn(&[8, 4], 5);
        assert!(linear_with_row_alignment(&x, &w8, None, 8).unwrap().is_contiguous());
        // Gradients, with no `.grad` yet and accumulated into a preset one (the backward copies
        // the contiguous incoming gradient into padded rows for its GEMMs).
        let (sx, sw, sb) = grads(Some(8), None);
        assert!(max_diff(&dx, &sx) < 1e-12 && max_diff(&dw, &sw) < 1e-12 && max_diff(&db, &sb) < 1e-12);
        let flat = Tensor::full([16], 0.25, (Kind::Double, Device::Cpu));
        let (gw, gb) = (flat.narrow(0, 0, 12).view([3, 4]), flat.narrow(0, 12, 3));
        let (px, pw, pb) = grads(Some(8), Some((&gw, &gb)));
        assert_eq!(pw.data_ptr(), gw.data_ptr());
        assert!(max_diff(&dx, &px) < 1e-12 && max_diff(&pw, &(&dw + 0.25)) < 1e-12 && max_diff(&pb, &(&db + 0.25)) < 1e-12);
        assert!(linear_with_row_alignment(&x, &w, None, 0).unwrap_err().to_string().contains("at least 1"));
    }

    /// Linear layers `(W [n, k], b [n])` of `shapes` with seeded values (`seed + i`, `seed + 10 +
    /// i`), those where `preset` says so with a `.grad` of 0.5 to accumulate into.
    fn layers(shapes: &[(i64, i64)], seed: i64, preset: impl Fn(usize) -> bool) -> Vec<(Tensor, Tensor)> {
        let mut out = Vec::new();
        for (i, &(n, k)) in shapes.iter().enumerate() {
            let (w, b) = (randn(&[n, k], seed + i as i64).set_requires_grad(true), randn(&[n], seed + 10 + i as i64).set_requires_grad(true));
            if preset(i) {
                set_grad(&w, &Tensor::full([n, k], 0.5, (Kind::Double, Device::Cpu))).unwrap();
            }
            out.push((w, b));
        }
        out
    }

    /// Backward of Σ_i sum(y_i · r_i) over the `used` outputs (r_i seeded `seed + i`), then the
    /// gradients of x and of each layer's weight (less `preset(i)`, what its `.grad` held before)
    /// and bias, in that order.
    fn backward_grads(x: &Tensor, ys: &[Tensor], used: [bool; 4], seed: i64, layers: &[(Tensor, Tensor)], preset: impl Fn(usize) -> f64) -> Vec<Tensor> {
        let mut loss = Tensor::zeros([], (Kind::Double, Device::Cpu));
        for (i, y) in ys.iter().enumerate().filter(|(i, _)| used[*i]) {
            loss += (y * randn(&y.size(), seed + i as i64)).sum(Kind::Double);
        }
        loss.backward();
        let mut grads = vec![x.grad()];
        for (i, (w, b)) in layers.iter().enumerate() {
            grads.push(if w.grad().defined() { w.grad() - preset(i) } else { w.grad() });
            grads.push(b.grad());
        }
        grads
    }

    #[test]
    fn four_layers_on_one_input_give_four_linears_values_and_gradients() {
        let widths = [3, 3, 2, 5];
        // Layers 1 and 3 accumulate into a preset `.grad` (the flat buffer's case).
        let params = |preset: bool| layers(&widths.map(|n| (n, 4)), 10, |i| preset && i % 2 == 1);
        // `used`: which outputs reach the loss (an unused one gets no gradient at all).
        let run = |shared: bool, used: [bool; 4]| {
            let x = randn(&[2, 3, 4], 1).set_requires_grad(true);
            let ps = params(shared);
            let ys: Vec<Tensor> = if shared {
                shared_input(&x, [0, 1, 2, 3].map(|i| (&ps[i].0, &ps[i].1)), None).unwrap().into()
            } else {
                ps.iter().map(|(w, b)| x.linear(w, Some(b))).collect()
            };
            // The preset 0.5 taken back out, so both paths compare as plain gradients.
            let grads = backward_grads(&x, &ys, used, 30, &ps, |i| if shared && i % 2 == 1 { 0.5 } else { 0.0 });
            (ys, grads)
        };
        for used in [[true; 4], [true, false, true, false], [false, true, false, true]] {
            let before = accumulated_in_place();
            let ((ys, gs), (want_ys, want_gs)) = (run(true, used), run(false, used));
            for (y, w) in ys.iter().zip(&want_ys) {
                assert!(max_diff(y, w) < 1e-12);
            }
            for (k, (g, w)) in gs.iter().zip(&want_gs).enumerate() {
                let preset_layer = k >= 1 && ((k - 1) / 2) % 2 == 1 && (k - 1) % 2 == 0;
                match (g.defined(), w.defined()) {
                    (true, true) => assert!(max_diff(g, w) < 1e-12, "{used:?}: gradient {k}"),
                    // A preset `.grad` stays defined (and unchanged) when its layer is unused.
                    (true, false) => assert!(preset_layer && g.abs().max().double_value(&[]) == 0.0, "{used:?}: gradient {k}"),
                    (g_def, w_def) => assert_eq!(g_def, w_def, "{used:?}: gradient {k}"),
                }
            }
            let used_presets = [1, 3].iter().filter(|&&i| used[i]).count() as i64;
            assert!(accumulated_in_place() >= before + used_presets, "the used preset layers took the in-place path");
        }
        let (w, b) = (randn(&[3, 5], 1), randn(&[3], 2));
        let e = shared_input(&randn(&[2, 4], 3), [(&w, &b); 4], None).unwrap_err().to_string();
        assert!(e.contains("[2, 4]") && e.contains("[3, 5]") && e.contains("layer 0"), "{e}");
    }

    #[test]
    fn the_mlp_inside_the_node_gives_the_compositions_values_and_gradients() {
        // q, k, v of widths 3, 3, 2; fc1 4 → 5, fc2 5 → 6.
        let shapes = [(3, 4), (3, 4), (2, 4), (5, 4), (6, 5)];
        // fc1 and fc2 accumulate into a preset `.grad` (the flat buffer's case).
        let params = |preset: bool| layers(&shapes, 40, |i| preset && i >= 3);
        let run = |shared: bool, used: [bool; 4]| {
            let x = randn(&[2, 3, 4], 1).set_requires_grad(true);
            let ps = params(shared);
            let ys: Vec<Tensor> = if shared {
                shared_input(&x, [0, 1, 2, 3].map(|i| (&ps[i].0, &ps[i].1)), Some((&ps[4].0, &ps[4].1))).unwrap().into()
            } else {
                let mut ys: Vec<Tensor> = ps[..3].iter().map(|(w, b)| x.linear(w, Some(b))).collect();
                ys.push(x.linear(&ps[3].0, Some(&ps[3].1)).gelu("tanh").linear(&ps[4].0, Some(&ps[4].1)));
                ys
            };
            let grads = backward_grads(&x, &ys, used, 60, &ps, |i| if shared && i >= 3 { 0.5 } else { 0.0 });
            (ys, grads)
        };
        for used in [[true; 4], [true, true, true, false], [false, false, false, true]] {
            let ((ys, gs), (want_ys, want_gs)) = (run(true, used), run(false, used));
            assert_eq!(ys[3].size(), [2, 3, 6], "the fourth output is the MLP's");
            for (y, w) in ys.iter().zip(&want_ys) {
                assert!(max_diff(y, w) < 1e-12);
            }
            for (k, (g, w)) in gs.iter().zip(&want_gs).enumerate() {
                match (g.defined(), w.defined()) {
                    (true, true) => assert!(max_diff(g, w) < 1e-12, "{used:?}: gradient {k}"),
                    // A preset `.grad` stays defined (and unchanged) when the MLP is unused.
                    (true, false) => assert!(!used[3] && g.abs().max().double_value(&[]) == 0.0, "{used:?}: gradient {k}"),
                    (g_def, w_def) => assert_eq!(g_def, w_def, "{used:?}: gradient {k}"),
                }
            }
        }
        let ps = params(false);
        let e = shared_input(&randn(&[2, 4], 3), [0, 1, 2, 3].map(|i| (&ps[i].0, &ps[i].1)), Some((&ps[0].0, &ps[0].1))).unwrap_err().to_string();
        assert!(e.contains("second layer") && e.contains("[3, 4]"), "{e}");
    }

    #[test]
    fn the_weight_hook_fires_once_per_backward_after_its_gradient_is_in_place() {
        let w = randn(&[3, 4], 2).set_requires_grad(true);
        let b = randn(&[3], 3).set_requires_grad(true);
        let flat = Tensor::zeros([15], (Kind::Double, Device::Cpu));
        set_grad(&w, &flat.narrow(0, 0, 12).view([3, 4])).unwrap();
        set_grad(&b, &flat.narrow(0, 12, 3)).unwrap();
        let mut seen: Vec<(usize, f64)> = Vec::new();
        {
            let (pw, pb) = (&w, &b);
            let _hooks = GradReadyHooks::install(vec![pw, pb], |i| {
                let g = if i == 0 { pw.grad() } else { pb.grad() };
                seen.push((i, g.abs().sum(Kind::Double).double_value(&[])));
            })
            .unwrap();
            for seed in [5, 6] {
                let x = randn(&[7, 4], seed);
                linear(&x, &w, Some(&b)).unwrap().sum(Kind::Double).backward();
            }
        }
        let weight_calls: Vec<f64> = seen.iter().filter(|(i, _)| *i == 0).map(|(_, s)| *s).collect();
        assert_eq!(weight_calls.len(), 2, "one weight hook a backward: {seen:?}");
        // Called after the accumulation: the gradient is non-zero at the first call, and
        // different (two backwards' sum) at the second.
        assert!(weight_calls[0] > 0.0 && weight_calls[1] != weight_calls[0], "{seen:?}");
        assert_eq!(seen.iter().filter(|(i, _)| *i == 1).count(), 2, "the bias keeps AccumulateGrad's hook: {seen:?}");
    }

    #[test]
    fn a_bias_free_layer_and_a_mismatched_input() {
        let x = randn(&[6, 4], 1).set_requires_grad(true);
        let w = randn(&[3, 4], 2).set_requires_grad(true);
        let y = linear(&x, &w, None).unwrap();
        assert!(max_diff(&y, &x.linear::<Tensor>(&w, None)) < 1e-12);
        y.sum(Kind::Double).backward();
        assert!(max_diff(&w.grad(), &x.sum_dim_intlist(0, true, Kind::Double).expand([3, 4], false)) < 1e-12);
        let e = linear(&randn(&[6, 5], 1), &w, None).unwrap_err().to_string();
        assert!(e.contains("[6, 5]") && e.contains("[3, 4]") && e.contains("[..., 4]"), "{e}");
    }
}
