//! Dynamic loss scaling for fp16 training (start 2^16, grow ×2 after `growth_interval` clean
//! steps, back off ×0.5 on overflow and skip that step). bf16 and fp32 use a fixed scale of 1.

use serde::{Deserialize, Serialize};

/// Scaler state; all of it goes into the checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossScaler {
    pub enabled: bool,
    pub scale: f64,
    pub growth_interval: u64,
    pub backoff: f64,
    /// Clean steps since the last change of scale.
    pub good_steps: u64,
}

impl LossScaler {
    pub fn new(enabled: bool, init: f64, growth_interval: u64, backoff: f64) -> Self {
        Self { enabled, scale: if enabled { init } else { 1.0 }, growth_interval, backoff, good_steps: 0 }
    }

    /// The factor the loss is multiplied by before backward.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Records the outcome of a step; returns true when the step must be skipped (overflow).
    pub fn update(&mut self, grads_finite: bool) -> bool {
        if !self.enabled {
            return false;
        }
        if !grads_finite {
            self.scale *= self.backoff;
            self.good_steps = 0;
            return true;
        }
        self.good_steps += 1;
        if self.good_steps >= self.growth_interval {
            self.scale *= 2.0;
            self.good_steps = 0;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backs_off_on_overflow_and_grows_after_interval() {
        let mut s = LossScaler::new(true, 65536.0, 3, 0.5);
        assert!(s.update(false));
        assert_eq!(s.scale(), 32768.0);
        for _ in 0..2 {
            assert!(!s.update(true));
        }
        assert_eq!(s.scale(), 32768.0);
        assert!(!s.update(true));
        assert_eq!(s.scale(), 65536.0);
        let mut off = LossScaler::new(false, 65536.0, 3, 0.5);
        assert!(!off.update(false));
        assert_eq!(off.scale(), 1.0);
    }
}
