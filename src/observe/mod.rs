//! Observability: `tracing` logs (human or JSON), `metrics.jsonl`, TensorBoard event files,
//! a progress bar with ETA, and the MFU peak table.

mod logging;
mod metrics;
mod progress;
pub mod tensorboard;

pub use logging::init_logging;
pub use metrics::{peak_tflops, MetricsSink, StepRecord};
pub use progress::Progress;
