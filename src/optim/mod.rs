//! The framework-owned optimizer: flat parameter buffers, AdamW, the learning-rate curve,
//! gradient clipping and the fp16 loss scaler.

mod adamw;
mod flat;
mod scaler;
mod lr_curve;

pub use adamw::{AdamW, AdamWParams};
pub use flat::{default_decay_rule, FlatParams, ParamSlot, SLOT_ALIGN};
pub use scaler::LossScaler;
pub use lr_curve::{Decay, LrCurve};

use tch::{Kind, Tensor};

/// The L2 norm of a flat gradient buffer, computed in fp32, as a 0-dim device tensor (reading
/// it on the host is a sync point; callers decide when).
pub fn grad_norm(grad: &Tensor) -> Tensor {
    tch::no_grad(|| grad.to_kind(Kind::Float).norm())
}

/// Scales `grad` in place so its norm is at most `max_norm` (`torch.nn.utils.clip_grad_norm_`:
/// factor `max_norm / (norm + 1e-6)`, clamped to 1). Returns the factor applied.
pub fn clip_grad_norm(grad: &mut Tensor, norm: f64, max_norm: f64) -> f64 {
    if max_norm <= 0.0 {
        return 1.0;
    }
    let coef = (max_norm / (norm + 1e-6)).min(1.0);
    if coef < 1.0 {
        tch::no_grad(|| {
            let _ = grad.g_mul_scalar_(coef);
        });
    }
    coef
}
