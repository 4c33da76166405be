//! AdamW over flat buffers, owned by the framework so its whole state can be checkpointed.
//!
//! Update (identical to `torch.optim.AdamW`, single-tensor path):
//! `p ← p·(1 − lr·wd)` on decayed elements; `m ← lerp(m, g, 1 − β1)`;
//! `v ← β2·v + (1 − β2)·g²`; `p ← p − (lr / (1 − β1ᵗ)) · m / (√v / √(1 − β2ᵗ) + ε)`.
//!
//! Precision: the optimizer works on an fp32 master copy and fp32 moments. When the model's
//! parameters are fp32 the master copy IS the parameter buffer; when they are bf16/fp16 the
//! master is a separate fp32 buffer and the parameters are refreshed from it after each step
//! (the Megatron / torchtitan layout). Under ZeRO-1 the optimizer holds only the slice
//! `[shard.start, shard.end)` of the master and moments.
//!
//! On CUDA the step is one kernel (`runtime::fused_ops::adamw_step`: each element read and
//! written once) unless `fused` is off; elsewhere, and as the reference, the composition of
//! libtorch ops below.

use crate::config::OptimConfig;
use crate::runtime::fused_ops::{self, AdamWScalars};
use anyhow::Result;
use std::ops::Range;
use tch::{Kind, Tensor};

/// AdamW hyper-parameters (the learning rate comes from the learning-rate curve at each step).
#[derive(Debug, Clone, PartialEq)]
pub struct AdamWParams {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl From<&OptimConfig> for AdamWParams {
    fn from(c: &OptimConfig) -> Self {
        Self { beta1: c.beta1, beta2: c.beta2, eps: c.eps, weight_decay: c.weight_decay }
    }
}

/// AdamW state over a slice of the flat parameter buffer.
#[derive(Debug)]
pub struct AdamW {
    pub hp: AdamWParams,
    /// Steps taken (t in the bias corrections).
    pub step: u64,
    /// The slice of the flat buffer this optimizer owns (all of it without ZeRO).
    pub shard: Range<i64>,
    /// Elements `[0, decay_len)` of the FULL flat buffer are decayed.
    pub decay_len: i64,
    /// fp32 master weights of the shard, or None when the parameters themselves are fp32 and
    /// unsharded (then the parameter buffer is the master).
    pub master: Option<Tensor>,
    pub exp_avg: Tensor,
    pub exp_avg_sq: Tensor,
    /// Run the step as one fused kernel where the device has it (`optim.fused`, default on).
    pub fused: bool,
}

impl AdamW {
    /// Creates the state for `shard` of `params` (the flat parameter buffer). `sharded` is true
    /// under ZeRO-1 (this optimizer owns only a slice); then, as for non-fp32 parameters, the
    /// fp32 master weights are a separate buffer.
    pub fn new(hp: AdamWParams, params: &Tensor, decay_len: i64, shard: Range<i64>, sharded: bool) -> Self {
        let len = shard.end - shard.start;
        let device = params.device();
        let master = if params.kind() == Kind::Float && !sharded {
            None
        } else {
            // A real copy: `to_kind` of an fp32 slice would alias the parameters.
            Some(tch::no_grad(|| params.narrow(0, shard.start, len).to_kind(Kind::Float).copy().detach()))
        };
        let zeros = || Tensor::zeros([len], (Kind::Float, device));
        Self { hp, step: 0, shard, decay_len, master, exp_avg: zeros(), exp_avg_sq: zeros(), fused: true }
    }

    /// The fp32 master weights of the shard (a view of the parameters when fp32 and unsharded).
    pub fn master_view(&self, params: &Tensor) -> Tensor {
        match &self.master {
            Some(m) => m.shallow_clone(),
            None => params.narrow(0, self.shard.start, self.shard.end - self.shard.start),
        }
    }

    /// One AdamW step with learning rate `lr` on the shard. The gradient is `grad_scale` ×
    /// `grad_shard` (any float dtype, read as is): the averaging over ranks, the loss scale and
    /// the clipping factor ride on the one pass the step makes anyway (each was a pass of its
    /// own over the gradient, about 2 ms at paper size on an H100). `params` is the FULL flat
    /// parameter buffer, whose shard is refreshed from the master afterwards.
    pub fn step(&mut self, lr: f64, grad_shard: &Tensor, grad_scale: f64, params: &Tensor) -> Result<()> {
        let s = self.begin_step(lr, grad_scale);
        self.step_part(&s, 0..self.shard.end - self.shard.start, grad_shard, params)
    }

    /// Counts one step and returns its scalars, for [`Self::step_part`] over parts of the shard
    /// (`optim::pipeline` steps it a layer at a time). Every element must then be stepped once.
    pub fn begin_step(&mut self, lr: f64, grad_scale: f64) -> AdamWScalars {
        self.step += 1;
        let hp = &self.hp;
        let t = self.step as i32;
        let decay_end = self.decay_len.clamp(self.shard.start, self.shard.end) - self.shard.start;
        AdamWScalars {
            lr,
            beta1: hp.beta1,
            beta2: hp.beta2,
            eps: hp.eps,
            weight_decay: hp.weight_decay,
            bias_correction1: 1.0 - hp.beta1.powi(t),
            bias_correction2_sqrt: (1.0 - hp.beta2.powi(t)).sqrt(),
            decay_end,
            grad_scale,
            max_blocks: 0,
        }
    }

    /// The step of `s` ([`Self::begin_step`]) on elements `part` of the shard (shard-relative):
    /// `grad_shard` is the whole shard's gradient, `params` the FULL flat parameter buffer.
    /// Stepping the parts of a partition of the shard gives the whole step's values exactly (the
    /// update is element-wise).
    pub fn step_part(&mut self, s: &AdamWScalars, part: Range<i64>, grad_shard: &Tensor, params: &Tensor) -> Result<()> {
        let (at, len) = (part.start, part.end - part.start);
        if len <= 0 {
            return Ok(());
        }
        let lr = s.lr;
        // Decoupled weight decay on the decayed elements of this part.
        let decay_end = s.decay_end.clamp(part.start, part.end) - part.start;
        let step_size = lr / s.bias_correction1;
        tch::no_grad(|| -> Result<()> {
            let mut p = self.master_view(params).narrow(0, at, len);
            let g = grad_shard.narrow(0, at, len);
            let (mut m, mut v) = (self.exp_avg.narrow(0, at, len), self.exp_avg_sq.narrow(0, at, len));
            let out = self.master.is_some().then(|| params.narrow(0, self.shard.start + at, len));
            if self.fused && fused_ops::adamw_supported(&g, &p) && g.is_contiguous() {
                let weight_decay = if decay_end > 0 { s.weight_decay } else { 0.0 };
                return fused_ops::adamw_step(&g, &p, &m, &v, out.as_ref(), &AdamWScalars { weight_decay, decay_end, ..*s });
            }
            // In fp32, as the fused kernel multiplies (the factor rounded to fp32 like a Scalar
            // operand of an fp32 op).
            let g = if g.kind() == Kind::Float { g } else { g.to_kind(Kind::Float) };
            let g = if s.grad_scale == 1.0 { g } else { g.f_mul_scalar(s.grad_scale)? };
            if s.weight_decay != 0.0 && decay_end > 0 {
                let _ = p.narrow(0, 0, decay_end).f_mul_scalar_(1.0 - lr * s.weight_decay)?;
            }
            let _ = m.f_lerp_(&g, 1.0 - s.beta1)?;
            let _ = v.f_mul_scalar_(s.beta2)?;
            let _ = v.f_addcmul_(&(&g * (1.0 - s.beta2)), &g)?;
            let mut denom = v.f_sqrt()?.f_div_scalar(s.bias_correction2_sqrt)?;
            let _ = denom.f_add_scalar_(s.eps)?;
            let _ = p.f_addcdiv_(&(&m * -step_size), &denom)?;
            if let Some(mut out) = out {
                let _ = out.f_copy_(&p)?;
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// A scalar AdamW written out by hand, to check the tensor version element by element.
    fn reference(p0: f64, grads: &[f64], lr: f64, hp: &AdamWParams, decay: bool) -> f64 {
        let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
        for (i, g) in grads.iter().enumerate() {
            let t = (i + 1) as i32;
            if decay {
                p *= 1.0 - lr * hp.weight_decay;
            }
            m = hp.beta1 * m + (1.0 - hp.beta1) * g;
            v = hp.beta2 * v + (1.0 - hp.beta2) * g * g;
            let mhat = m / (1.0 - hp.beta1.powi(t));
            let vhat = v / (1.0 - hp.beta2.powi(t));
            p -= lr * mhat / (vhat.sqrt() + hp.eps);
        }
        p
    }

    #[test]
    fn matches_scalar_reference_with_and_without_decay() {
        let hp = AdamWParams { beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 };
        let params = Tensor::from_slice(&[1.0f32, -2.0, 0.5, 3.0]);
        let mut opt = AdamW::new(hp.clone(), &params, 2, 0..4, false);
        let grads = [[0.1f32, -0.3, 0.7, 0.2], [0.05, 0.2, -0.4, 0.0], [-0.2, 0.1, 0.3, 1.0]];
        // The gradient factor (unscaling × clipping) the step applies as it reads the gradient.
        let scales = [1.0, 0.25, 3.0];
        for (g, s) in grads.iter().zip(scales) {
            opt.step(1e-2, &Tensor::from_slice(g), s, &params).unwrap();
        }
        let got: Vec<f32> = Vec::try_from(&params).unwrap();
        for (j, p0) in [1.0, -2.0, 0.5, 3.0].iter().enumerate() {
            let gs: Vec<f64> = grads.iter().zip(scales).map(|(g, s)| g[j] as f64 * s).collect();
            let want = reference(*p0, &gs, 1e-2, &hp, j < 2);
            assert!((got[j] as f64 - want).abs() < 1e-6, "elem {j}: {} vs {want}", got[j]);
        }
    }

    #[test]
    fn bf16_params_follow_the_fp32_master() {
        let hp = AdamWParams { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 };
        let params = Tensor::from_slice(&[1.0f32, 2.0]).to_kind(Kind::BFloat16);
        let mut opt = AdamW::new(hp, &params, 0, 0..2, false);
        assert!(opt.master.is_some());
        for _ in 0..10 {
            opt.step(1e-3, &Tensor::from_slice(&[1.0f32, 1.0]).to_kind(Kind::BFloat16), 1.0, &params).unwrap();
        }
        let master: Vec<f32> = Vec::try_from(opt.master.as_ref().unwrap()).unwrap();
        assert!((master[0] - 0.99).abs() < 1e-5, "{master:?}");
        let p = params.to_kind(Kind::Float).to_device(Device::Cpu);
        assert!((p.double_value(&[0]) - 0.99).abs() < 4e-3);
    }

    #[test]
    fn stepping_a_partition_part_by_part_gives_the_whole_step_exactly() {
        let hp = AdamWParams { beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 };
        let init = Tensor::randn([37], (Kind::Float, Device::Cpu)).to_kind(Kind::BFloat16);
        let (whole_p, parts_p) = (init.copy(), init.copy());
        // Decay over the first 20 elements: the parts cut through that boundary and not.
        let mut whole = AdamW::new(hp.clone(), &whole_p, 20, 0..37, false);
        let mut parts = AdamW::new(hp, &parts_p, 20, 0..37, false);
        for step in 0..3 {
            let g = Tensor::randn([37], (Kind::Float, Device::Cpu)).to_kind(Kind::BFloat16);
            whole.step(1e-2, &g, 0.5, &whole_p).unwrap();
            let s = parts.begin_step(1e-2, 0.5);
            // Out of order, as a stage plan may list them.
            for part in [(13, 29), (0, 13), (29, 37)] {
                parts.step_part(&s, part.0..part.1, &g, &parts_p).unwrap();
            }
            for (a, b, what) in [(&whole_p, &parts_p, "parameters"), (&whole.exp_avg, &parts.exp_avg, "m"), (&whole.exp_avg_sq, &parts.exp_avg_sq, "v")] {
                assert!(a.equal(b), "step {step}: {what} differ");
            }
            assert!(whole.master.as_ref().unwrap().equal(parts.master.as_ref().unwrap()), "step {step}: master differs");
        }
    }
}
