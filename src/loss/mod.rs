//! Training losses of the world model, computed in fp32 whatever the logits' dtype:
//! - [`dfl`]: the Dynamic Focal Loss over next-frame predictions (docs/MODEL.md §4);
//! - [`ce`]: per-token cross-entropy and the shifted next-token CE of the text tasks;
//! - [`sparse`]: the same two losses from hidden states, with `lm_head` applied only at the
//!   supervised rows (what training uses; the dense forms serve evaluation and the tests).
//!
//! Labels use [`IGNORE_INDEX`] (−100) for positions without a loss. Every reduction divides by a
//! count kept on the device or known on the host, so computing a loss never forces a CPU–GPU sync.

pub mod ce;
pub mod dfl;
pub mod sparse;

pub use crate::sequence::IGNORE_INDEX;
pub use ce::{per_row_ce, per_token_ce, shifted_cross_entropy};
pub use dfl::{dynamic_focal_loss, DflConfig, DflNormalization};
pub use sparse::{dynamic_focal_loss_at, shifted_cross_entropy_at};
