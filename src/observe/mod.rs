//! Observability: `tracing` logs (human or JSON), `metrics.jsonl`, TensorBoard event files,
//! a progress bar with ETA, the MFU peak table, and libtorch's profiler (`profiler`).

mod logging;
mod metrics;
mod progress;
pub mod profiler;
pub mod tensorboard;

pub use logging::init_logging;
pub use metrics::{peak_tflops, MetricsSink, StepRecord};
pub use progress::Progress;
