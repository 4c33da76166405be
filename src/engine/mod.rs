//! The training engine: the step loop shared by every schedule, with its optimizer,
//! precision, checkpoint and logging plumbing. Schedules plug in through [`Task`].

pub mod agreement;
pub mod grad_overlap;
pub mod run_dir;
pub mod run_lock;
pub mod state;
mod task;
mod throughput;
mod trainer;

pub use task::{MicroBatch, Task};
pub use trainer::{Engine, RunOutcome};
