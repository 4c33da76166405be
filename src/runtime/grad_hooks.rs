//! Post-accumulate-grad hooks through the C++ shim `csrc/grad_hooks.cpp` (tch 0.24 exposes no
//! autograd hooks).
//!
//! [`GradReadyHooks::install`] puts a hook on each of a list of parameters; during every
//! `backward()` that follows, autograd calls `on_ready(i)` right after it has added that
//! backward's gradient into parameter `i`'s `.grad`. Dropping the guard removes the hooks. The
//! data-parallel trainer uses this to start reducing a gradient bucket as soon as the last of
//! its parameters is done, while backward goes on with the layers below.
//!
//! When the callback runs: only inside a `backward()` call, either on the calling thread (CPU
//! graphs) or on libtorch's autograd thread for the device while the calling thread waits for
//! it. The callback therefore never runs concurrently with the code that installed it, nor with
//! itself; that is what makes handing it a non-`Send` closure sound (see `install`).
//!
//! Builds without the shim report [`GradReadyHooks::available`] false.

use anyhow::Result;
use tch::Tensor;

#[cfg(pwm_grad_hooks)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    pub type Ready = unsafe extern "C" fn(ctx: *mut c_void, index: i64);
    extern "C" {
        pub fn pwm_grad_hook_set(tensor: *mut c_void, f: Ready, ctx: *mut c_void, index: i64, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_grad_hook_clear(tensor: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_grad_set(tensor: *mut c_void, grad: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
    }
}

/// The callback and the first panic it raised (a panic must not unwind into C++).
struct ReadyCtx<'a> {
    on_ready: Box<dyn FnMut(usize) + 'a>,
    panicked: bool,
}

/// Hooks installed on parameters; removed on drop.
pub struct GradReadyHooks<'a> {
    params: Vec<&'a Tensor>,
    // Boxed so its address stays put while C++ holds it.
    ctx: Box<ReadyCtx<'a>>,
}

#[cfg(pwm_grad_hooks)]
unsafe extern "C" fn trampoline(ctx: *mut std::ffi::c_void, index: i64) {
    // SAFETY: `ctx` is the `ReadyCtx` of a live `GradReadyHooks` (the hooks are removed before
    // it is freed), and callbacks never run concurrently (module doc).
    let ctx = unsafe { &mut *(ctx as *mut ReadyCtx) };
    if ctx.panicked {
        return;
    }
    if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (ctx.on_ready)(index as usize))).is_err() {
        ctx.panicked = true;
    }
}

impl<'a> GradReadyHooks<'a> {
    /// Whether this build has the hook shim.
    pub fn available() -> bool {
        cfg!(pwm_grad_hooks)
    }

    /// Installs a hook on every tensor of `params` (leaves that require grad) calling
    /// `on_ready(index into params)`. Fails without the shim.
    pub fn install(params: Vec<&'a Tensor>, on_ready: impl FnMut(usize) + 'a) -> Result<Self> {
        let hooks = GradReadyHooks { params: Vec::with_capacity(params.len()), ctx: Box::new(ReadyCtx { on_ready: Box::new(on_ready), panicked: false }) };
        hooks.attach(params)
    }

    #[cfg(pwm_grad_hooks)]
    fn attach(mut self, params: Vec<&'a Tensor>) -> Result<Self> {
        let ctx = &mut *self.ctx as *mut ReadyCtx as *mut std::ffi::c_void;
        for (i, p) in params.into_iter().enumerate() {
            let mut err = [0u8; 512];
            // SAFETY: `p` is a live tensor handle; the shim only reads it and attaches the hook.
            let rc = unsafe { shim::pwm_grad_hook_set(p.as_ptr() as *mut _, trampoline, ctx, i as i64, err.as_mut_ptr() as *mut _, err.len()) };
            if rc != 0 {
                // `self` removes what was installed so far when it drops.
                anyhow::bail!("cannot install a gradient hook on parameter {i}: {}", super::shim_message(&err));
            }
            self.params.push(p);
        }
        Ok(self)
    }

    #[cfg(not(pwm_grad_hooks))]
    fn attach(self, _params: Vec<&'a Tensor>) -> Result<Self> {
        anyhow::bail!("this build has no gradient-hook shim (csrc/grad_hooks.cpp did not compile)")
    }

    /// Whether a callback panicked (the rest of that backward's callbacks were skipped).
    pub fn panicked(&self) -> bool {
        self.ctx.panicked
    }
}

impl Drop for GradReadyHooks<'_> {
    fn drop(&mut self) {
        #[cfg(pwm_grad_hooks)]
        for p in &self.params {
            let mut err = [0u8; 512];
            // SAFETY: as in `install`.
            let rc = unsafe { shim::pwm_grad_hook_clear(p.as_ptr() as *mut _, err.as_mut_ptr() as *mut _, err.len()) };
            if rc != 0 {
                // A hook left behind would call into freed memory at the next backward.
                eprintln!("fatal: cannot remove a gradient hook: {}", super::shim_message(&err));
                std::process::abort();
            }
        }
    }
}

/// Makes `grad` the `.grad` of `param` (same shape, dtype and device), so backward accumulates
/// into it in place from the first pass on (tch can read `.grad` but not set it).
pub fn set_grad(param: &Tensor, grad: &Tensor) -> Result<()> {
    #[cfg(pwm_grad_hooks)]
    {
        let mut err = [0u8; 512];
        // SAFETY: both are live tensor handles; the shim copies the handle of `grad`.
        let rc = unsafe { shim::pwm_grad_set(param.as_ptr() as *mut _, grad.as_ptr() as *mut _, err.as_mut_ptr() as *mut _, err.len()) };
        if rc != 0 {
            anyhow::bail!("cannot set a parameter's gradient: {}", super::shim_message(&err));
        }
        Ok(())
    }
    #[cfg(not(pwm_grad_hooks))]
    {
        let _ = (param, grad);
        anyhow::bail!("this build has no gradient-hook shim (csrc/grad_hooks.cpp did not compile)")
    }
}

#[cfg(all(test, pwm_grad_hooks))]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn hooks_fire_after_accumulation_once_per_backward_and_go_away_on_drop() {
        let a = Tensor::ones([3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let b = Tensor::ones([2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut seen: Vec<(usize, f64)> = Vec::new();
        {
            let (pa, pb) = (&a, &b);
            let _hooks = GradReadyHooks::install(vec![pa, pb], |i| {
                // The gradient is already accumulated when the hook runs.
                let g = if i == 0 { pa.grad() } else { pb.grad() };
                seen.push((i, g.sum(Kind::Double).double_value(&[])));
            })
            .unwrap();
            // `a` is used twice: still one call, after both contributions are summed.
            ((&a * 2.0).sum(Kind::Float) + a.sum(Kind::Float) + (&b * 5.0).sum(Kind::Float)).backward();
            (a.sum(Kind::Float)).backward();
        }
        seen.sort_by(|x, y| x.partial_cmp(y).unwrap());
        assert_eq!(seen, vec![(0, 3.0 * 3.0), (0, 3.0 * 4.0), (1, 2.0 * 5.0)]);
        // Removed: a backward after the drop calls nothing (the closure's borrow has ended).
        a.sum(Kind::Float).backward();
        assert!((a.grad().sum(Kind::Double).double_value(&[]) - 15.0).abs() < 1e-9);
    }

    #[test]
    fn a_set_gradient_is_accumulated_into_in_place() {
        let flat = Tensor::zeros([5], (Kind::Float, Device::Cpu));
        let p = Tensor::ones([2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let view = flat.narrow(0, 1, 4).view([2, 2]);
        set_grad(&p, &view).unwrap();
        (&p * 3.0).sum(Kind::Float).backward();
        assert_eq!(Vec::<f32>::try_from(&flat).unwrap(), vec![0.0, 3.0, 3.0, 3.0, 3.0]);
        assert!(set_grad(&p, &Tensor::zeros([3], (Kind::Float, Device::Cpu))).unwrap_err().to_string().contains("shape"));
    }
}
