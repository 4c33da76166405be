//! Observability: `tracing` logs (human or JSON), `metrics.jsonl`, TensorBoard event files,
//! a progress bar with ETA, the MFU peak table, and libtorch's profiler (`profiler`).

mod logging;
mod progress;
pub mod profiler;
mod sink;
pub mod tensorboard;

pub use logging::init_logging;
pub use progress::Progress;
pub use sink::{peak_tflops, MetricsSink, StepRecord};
