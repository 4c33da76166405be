//! Zeroing only the gradients that no GEMM overwrites.
//!
//! Each step starts by zeroing the flat gradient buffer, and at the paper size nearly all of it
//! (3 GB of bf16, 0.88 ms of an H100's step: benches/RESULTS.md, round 52) holds weight
//! gradients that `runtime::linear_grad`'s GEMMs then add into. Here the slots those GEMMs
//! wrote, only in place, in the last step are *deferred* instead: `csrc/deferred_zero.h`
//! registers them, the first GEMM of the step that writes each one overwrites it (beta = 0, the
//! same sum rounded once), and [`DeferredZero::settle`], after each backward, zeroes the
//! deferred slots nothing wrote (a head a task did not use). Every other slot (norms,
//! embeddings, the small biases, anything autograd accumulates) is zeroed as before, in a few
//! runs of the buffer.
//!
//! Every slot is registered, deferred or not, and the first in-place write of a step overwrites
//! a registered slot either way (the same sum, and the same cuBLAS kernels, which are chosen
//! by beta): the first step after a start or a resume, which zeroes every slot since nothing
//! is learned yet, runs the kernels of every later step, so a resumed run stays bit for bit on
//! the uninterrupted one.
//!
//! Only a caller that settles after every backward defers anything: a registration found still
//! open at the next step's start is settled then and teaches nothing, so such a caller keeps
//! eager zeroing. `PWM_DEFER_GRAD_ZERO=0` zeroes everything eagerly (the A/B of
//! benches/RESULTS.md).

use super::flat::ParamSlot;
use crate::runtime::{env_switch, linear_grad};
use anyhow::Result;
use tch::Tensor;

/// A run of neighbouring deferrable slots spanning fewer elements than this is zeroed with its
/// neighbours rather than deferred: where it sits between slots that must be zeroed (the paper
/// model's biases between its norms) it would split their memset in two, and a launch costs
/// more than memsetting a few hundred KB. The layers' weights lie next to each other in the
/// buffer (decayed slots first, in name order): one long run.
const MIN_DEFERRED_RUN: i64 = 1 << 16;

/// Whether steps defer the zeroing of their GEMM-written gradients: the linear-grad shim is in
/// use and `PWM_DEFER_GRAD_ZERO` is not `0`.
pub fn enabled() -> bool {
    linear_grad::enabled() && env_switch("PWM_DEFER_GRAD_ZERO", true)
}

/// The deferral state of one flat gradient buffer whose slots are all bound.
#[derive(Debug)]
pub struct DeferredZero {
    /// Each slot's gradient view (the `.grad` the model's variable holds), made once.
    views: Vec<Tensor>,
    /// Whether each slot was written this step only in place by the shim, as of the last settle.
    in_place: Vec<bool>,
    /// A registration is open (begun, not yet settled).
    open: bool,
    /// The first step that deferred anything was logged.
    announced: bool,
}

impl DeferredZero {
    pub fn new(grad: &Tensor, slots: &[ParamSlot]) -> Self {
        let views = slots.iter().map(|s| grad.narrow(0, s.offset, s.numel).view(s.shape.as_slice())).collect();
        Self { views, in_place: vec![false; slots.len()], open: false, announced: false }
    }

    /// Starts a step: zeroes every slot that is not deferred (runs of neighbouring slots, with
    /// the holes between them, in one memset each) and registers every slot, marking the
    /// deferred ones.
    pub fn begin_step(&mut self, grad: &Tensor, slots: &[ParamSlot]) -> Result<()> {
        if self.open {
            // The caller did not settle after its backward: it gets eager zeroing from now on.
            self.settle()?;
            self.in_place.iter_mut().for_each(|w| *w = false);
        }
        let defer = worth_deferring(slots, &self.in_place);
        if !self.announced && defer.contains(&true) {
            self.announced = true;
            let elements: i64 = slots.iter().zip(&defer).filter(|(_, &d)| d).map(|(s, _)| s.numel).sum();
            let total: i64 = slots.iter().map(|s| s.numel).sum();
            tracing::info!(
                slots = defer.iter().filter(|&&d| d).count(),
                of = slots.len(),
                share = format!("{:.1} %", 100.0 * elements as f64 / total.max(1) as f64),
                "gradients their GEMMs overwrite are no longer zeroed before each step (PWM_DEFER_GRAD_ZERO=0: zero all)"
            );
        }
        tch::no_grad(|| {
            for (i, j) in runs(&defer, false) {
                let (start, end) = (slots[i].offset, slots[j].offset + slots[j].numel);
                let _ = grad.narrow(0, start, end - start).zero_();
            }
        });
        shim::watch(&self.views, &defer)?;
        self.open = true;
        Ok(())
    }

    /// After a backward: zeroes the deferred slots nothing wrote and learns which slots to defer
    /// next step. Returns how many it zeroed. Does nothing when no registration is open.
    pub fn settle(&mut self) -> Result<i64> {
        if !self.open {
            return Ok(0);
        }
        self.open = false;
        let (in_place, zeroed) = shim::settle(&self.views)?;
        self.in_place = in_place;
        Ok(zeroed)
    }

    /// How many slots the next step defers (for the tests and the logs).
    pub fn deferred_slots(&self) -> usize {
        self.in_place.iter().filter(|&&w| w).count()
    }
}

impl Drop for DeferredZero {
    /// Unregisters an open registration: the shim's entries hold the views, and with them the
    /// whole gradient buffer.
    fn drop(&mut self) {
        if let Err(e) = self.settle() {
            tracing::warn!("deferred gradient zeroing: {e:#}");
        }
    }
}

/// Which of `slots` to defer, given which may be (`deferrable`): the runs of neighbouring
/// deferrable slots spanning at least [`MIN_DEFERRED_RUN`] elements.
fn worth_deferring(slots: &[ParamSlot], deferrable: &[bool]) -> Vec<bool> {
    let mut defer = deferrable.to_vec();
    for (i, j) in runs(deferrable, true) {
        if slots[j].offset + slots[j].numel - slots[i].offset < MIN_DEFERRED_RUN {
            defer[i..=j].iter_mut().for_each(|d| *d = false);
        }
    }
    defer
}

/// The maximal runs `(first, last)` of neighbouring indices whose flag is `want`.
fn runs(flags: &[bool], want: bool) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < flags.len() {
        if flags[i] != want {
            i += 1;
            continue;
        }
        let mut j = i;
        while j + 1 < flags.len() && flags[j + 1] == want {
            j += 1;
        }
        out.push((i, j));
        i = j + 1;
    }
    out
}

/// How many in-place gradient writes of this process overwrote a registered gradient (beta = 0;
/// 0 without the shim): what tests assert to know the deferral ran.
pub fn overwrites() -> i64 {
    shim::overwrites()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slot(offset: i64, numel: i64) -> ParamSlot {
        ParamSlot { name: format!("s{offset}"), offset, numel, shape: vec![numel], decay: true, var: Tensor::zeros([1], (tch::Kind::Float, tch::Device::Cpu)) }
    }

    #[test]
    fn short_runs_of_deferrable_slots_are_zeroed_with_their_neighbours() {
        let big = MIN_DEFERRED_RUN;
        // [small deferrable, norm, big deferrable, two smalls that together reach the minimum, norm]
        let slots = [slot(0, 100), slot(128, 10), slot(192, big), slot(192 + big, big / 2), slot(192 + big + big / 2, big / 2), slot(192 + 2 * big, 10)];
        let deferrable = [true, false, true, false, true, false];
        assert_eq!(worth_deferring(&slots, &deferrable), vec![false, false, true, false, false, false]);
        let deferrable = [true, false, true, true, true, false];
        assert_eq!(worth_deferring(&slots, &deferrable), vec![false, false, true, true, true, false]);
        let deferrable = [false, false, false, true, true, false];
        assert_eq!(worth_deferring(&slots, &deferrable), vec![false, false, false, true, true, false]);
    }

    #[test]
    fn runs_are_the_maximal_stretches_of_one_flag() {
        let flags = [true, true, false, true, false, false];
        assert_eq!(runs(&flags, true), vec![(0, 1), (3, 3)]);
        assert_eq!(runs(&flags, false), vec![(2, 2), (4, 5)]);
        assert!(runs(&[], true).is_empty());
    }
}

#[cfg(pwm_linear_grad)]
mod shim {
    use anyhow::{bail, Result};
    use std::ffi::{c_char, c_int, c_void};
    use tch::Tensor;

    extern "C" {
        fn pwm_grad_zero_watch(grads: *const *mut c_void, defer: *const u8, n: usize, err: *mut c_char, err_len: usize) -> c_int;
        fn pwm_grad_zero_settle(grads: *const *mut c_void, in_place: *mut u8, n: usize, zeroed: *mut i64, err: *mut c_char, err_len: usize) -> c_int;
        fn pwm_grad_zero_overwrites() -> i64;
    }

    fn handles(views: &[Tensor]) -> Vec<*mut c_void> {
        views.iter().map(|t| t.as_ptr() as *mut c_void).collect()
    }

    pub fn watch(views: &[Tensor], defer: &[bool]) -> Result<()> {
        let (ptrs, flags): (Vec<_>, Vec<u8>) = (handles(views), defer.iter().map(|&d| d as u8).collect());
        let mut err = [0u8; 512];
        // SAFETY: live tensor handles the shim keeps shallow copies of; `flags` has one entry each.
        let rc = unsafe { pwm_grad_zero_watch(ptrs.as_ptr(), flags.as_ptr(), ptrs.len(), err.as_mut_ptr() as *mut _, err.len()) };
        if rc != 0 {
            bail!("{}", crate::runtime::shim_message(&err));
        }
        Ok(())
    }

    pub fn settle(views: &[Tensor]) -> Result<(Vec<bool>, i64)> {
        let ptrs = handles(views);
        let (mut in_place, mut zeroed) = (vec![0u8; ptrs.len()], 0i64);
        let mut err = [0u8; 512];
        // SAFETY: live tensor handles; `in_place` has one entry each for the shim to write.
        let rc = unsafe { pwm_grad_zero_settle(ptrs.as_ptr(), in_place.as_mut_ptr(), ptrs.len(), &mut zeroed, err.as_mut_ptr() as *mut _, err.len()) };
        if rc != 0 {
            bail!("{}", crate::runtime::shim_message(&err));
        }
        Ok((in_place.into_iter().map(|w| w != 0).collect(), zeroed))
    }

    pub fn overwrites() -> i64 {
        // SAFETY: reads an atomic counter.
        unsafe { pwm_grad_zero_overwrites() }
    }
}

#[cfg(not(pwm_linear_grad))]
mod shim {
    use anyhow::{bail, Result};
    use tch::Tensor;

    // Unreachable: `enabled` is false without the shim.
    pub fn watch(_views: &[Tensor], _defer: &[bool]) -> Result<()> {
        bail!("deferred gradient zeroing needs the linear-grad shim (csrc/linear_grad.cpp did not compile)")
    }

    pub fn settle(views: &[Tensor]) -> Result<(Vec<bool>, i64)> {
        Ok((vec![false; views.len()], 0))
    }

    pub fn overwrites() -> i64 {
        0
    }
}
