//! The throughput window of the step log: tokens, samples and data-wait time summed over the
//! steps since the last logged one, turned into rates (and MFU) when a step is logged.

use std::time::Instant;

/// Sums since the last logged step.
pub struct ThroughputWindow {
    start: Instant,
    steps: u64,
    tokens: u64,
    samples: u64,
    data_wait_s: f64,
    /// Peak TFLOP/s of one device (the MFU peak table), when known.
    peak_tflops: Option<f64>,
    /// Training FLOPs per token of the task (0 = unknown: no MFU).
    flops_per_token: f64,
    world: usize,
}

/// What a logged step reports about the window that ends with it.
pub struct Rates {
    pub tokens_per_s: f64,
    pub samples_per_s: f64,
    pub step_time_s: f64,
    /// Seconds this rank waited for data over the window.
    pub data_wait_s: f64,
    pub mfu: Option<f64>,
}

impl ThroughputWindow {
    pub fn new(peak_tflops: Option<f64>, flops_per_token: f64, world: usize) -> Self {
        Self { start: Instant::now(), steps: 0, tokens: 0, samples: 0, data_wait_s: 0.0, peak_tflops, flops_per_token, world }
    }

    /// Adds one step: global tokens and samples, this rank's data wait.
    pub fn add(&mut self, tokens: u64, samples: u64, data_wait_s: f64) {
        self.steps += 1;
        self.tokens += tokens;
        self.samples += samples;
        self.data_wait_s += data_wait_s;
    }

    /// The window's rates; starts the next window.
    pub fn take(&mut self) -> Rates {
        let dt = self.start.elapsed().as_secs_f64().max(1e-9);
        let tokens_per_s = self.tokens as f64 / dt;
        let flops = self.flops_per_token;
        let mfu = self.peak_tflops.filter(|_| flops > 0.0).map(|p| tokens_per_s * flops / (p * 1e12 * self.world as f64));
        let rates = Rates { tokens_per_s, samples_per_s: self.samples as f64 / dt, step_time_s: dt / self.steps.max(1) as f64, data_wait_s: self.data_wait_s, mfu };
        *self = Self::new(self.peak_tflops, self.flops_per_token, self.world);
        rates
    }
}
