//! The learning-rate curve: the learning rate as a pure function of the step, linear warm-up
//! then constant, cosine or linear decay to a floor. Its whole state is the step, so resuming
//! needs nothing else. (Called a curve, not a schedule: in pwm a schedule is what `pwm train`
//! trains.)

pub use crate::config::Decay;
use crate::config::OptimConfig;

/// `lr(step)` for `step` in `0..total_steps` (the step being taken, counted from 0).
#[derive(Debug, Clone, PartialEq)]
pub struct LrCurve {
    pub peak: f64,
    pub floor: f64,
    pub warmup_steps: u64,
    pub total_steps: u64,
    pub decay: Decay,
}

impl LrCurve {
    pub fn from_config(cfg: &OptimConfig, total_steps: u64) -> Self {
        Self { peak: cfg.lr, floor: cfg.min_lr, warmup_steps: cfg.warmup_steps, total_steps, decay: cfg.decay }
    }

    /// Learning rate used by optimizer step `step` (0-based). Warm-up is linear from
    /// `peak / warmup` at step 0 to `peak` at step `warmup - 1` (as `LambdaLR` with
    /// `(step + 1) / warmup`); decay runs from `peak` right after warm-up to `floor` at the last step.
    pub fn lr(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.peak * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let decay_steps = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = ((step - self.warmup_steps) as f64 / decay_steps as f64).min(1.0);
        let shape = match self.decay {
            Decay::Constant => return self.peak,
            Decay::Cosine => 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()),
            Decay::Linear => 1.0 - progress,
        };
        self.floor + (self.peak - self.floor) * shape
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(decay: Decay) -> LrCurve {
        LrCurve { peak: 1e-3, floor: 1e-5, warmup_steps: 10, total_steps: 110, decay }
    }

    #[test]
    fn warmup_is_linear() {
        let s = curve(Decay::Cosine);
        assert!((s.lr(0) - 1e-4).abs() < 1e-15);
        assert!((s.lr(4) - 5e-4).abs() < 1e-15);
        assert!((s.lr(9) - 1e-3).abs() < 1e-15);
    }

    #[test]
    fn cosine_matches_closed_form() {
        let s = curve(Decay::Cosine);
        assert!((s.lr(10) - 1e-3).abs() < 1e-15);
        // Half way through the decay: floor + (peak - floor) / 2.
        assert!((s.lr(60) - (1e-5 + (1e-3 - 1e-5) * 0.5)).abs() < 1e-15);
        // A quarter: cos(pi/4).
        let q = 1e-5 + (1e-3 - 1e-5) * 0.5 * (1.0 + (std::f64::consts::FRAC_PI_4).cos());
        assert!((s.lr(35) - q).abs() < 1e-15);
        assert!((s.lr(110) - 1e-5).abs() < 1e-15);
    }

    #[test]
    fn linear_and_constant() {
        let s = curve(Decay::Linear);
        assert!((s.lr(60) - (1e-5 + (1e-3 - 1e-5) * 0.5)).abs() < 1e-15);
        let c = curve(Decay::Constant);
        assert_eq!(c.lr(100), 1e-3);
    }
}
