//! The framework-owned optimizer: flat parameter buffers, AdamW, the learning-rate curve,
//! gradient clipping, the fp16 loss scaler, and the step issued beside the next forward
//! ([`PipelinedStep`]).

mod adamw;
pub mod deferred_zero;
mod flat;
mod scaler;
mod lr_curve;
mod pipeline;

pub use adamw::{AdamW, AdamWParams};
pub use flat::{default_decay_rule, FlatParams, ParamSlot, SLOT_ALIGN};
pub use scaler::LossScaler;
pub use lr_curve::{Decay, LrCurve};
pub use pipeline::{ParamStages, PipelinedStep};

use tch::{Kind, Tensor};

/// The L2 norm of a flat gradient buffer, accumulated in fp32, as a 0-dim device tensor (reading
/// it on the host is a sync point; callers decide when). The reduction reads a bf16 buffer as it
/// is: casting it first would write and read an fp32 copy of every gradient (9 GB of traffic a
/// step at paper size, about 3 ms at an H100's memory bandwidth).
pub fn grad_norm(grad: &Tensor) -> Tensor {
    tch::no_grad(|| grad.norm_scalaropt_dtype(2, Kind::Float))
}

/// The factor that brings a gradient of norm `norm` to at most `max_norm`
/// (`torch.nn.utils.clip_grad_norm_`'s `max_norm / (norm + 1e-6)`, clamped to 1; 1 when
/// `max_norm` ≤ 0, no clipping). The optimizer applies it as it reads the gradient
/// ([`AdamW::step`]'s `grad_scale`), not as a pass of its own.
pub fn clip_factor(norm: f64, max_norm: f64) -> f64 {
    if max_norm <= 0.0 {
        return 1.0;
    }
    (max_norm / (norm + 1e-6)).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_factor_brings_the_norm_to_the_limit_and_never_raises_it() {
        assert!((clip_factor(8.0, 4.0) - 4.0 / (8.0 + 1e-6)).abs() < 1e-15);
        assert_eq!(clip_factor(2.0, 4.0), 1.0);
        assert_eq!(clip_factor(1e9, 0.0), 1.0, "max_norm 0: no clipping");
    }

    #[test]
    fn grad_norm_of_a_bf16_buffer_is_the_fp32_norm_of_its_values() {
        // Values whose squares overflow nothing but whose bf16 sum of squares would lose bits.
        let g = (Tensor::randn([100_003], (Kind::Float, tch::Device::Cpu)) * 3.0).to_kind(Kind::BFloat16);
        let got = grad_norm(&g);
        assert_eq!(got.kind(), Kind::Float);
        let want = g.to_kind(Kind::Double).square().sum(Kind::Double).sqrt().double_value(&[]);
        let got = got.double_value(&[]);
        assert!((got - want).abs() <= 1e-5 * want, "norm {got} vs {want}");
    }
}
