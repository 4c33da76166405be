//! Token sequences of every task, with their labels and attention masks.
//!
//! A [`Sample`] is one sequence: ids, two label vectors and an attention spec. Two label vectors
//! because the two losses align differently:
//! - `text_labels` follow the Hugging Face convention (label = the token's own id; the shifted CE
//!   of [`crate::loss`] compares the output at i − 1 with it);
//! - `frame_labels` are already aligned with the outputs (next-frame prediction: the output at
//!   position p of frame t is labelled with the token at position p of frame t + 1, no shift).
//!
//! A planning sample uses both; pretraining batches use one (the task mix is by batch).
//!
//! Files: [`mask`] (THE mask rule), [`builder`] (shared pushes), [`video`], [`language`]
//! (captioning, text-only), [`planning`] (docs/MODEL.md §7), [`collate`](mod@collate) (padding + batch mask),
//! [`rows`] (the supervised output rows the losses score).

pub mod builder;
pub mod collate;
pub mod language;
pub mod mask;
pub mod planning;
pub mod rows;
pub mod video;

pub use builder::SampleBuilder;
pub use collate::{collate, Batch};
pub use language::{build_caption_sample, build_text_sample};
pub use mask::{additive_mask, block_mask, prefix_layout, prefix_spans, visibility_mask, AttnSpec, PrefixLayout};
pub use planning::{build_planning_sample, PlanningInput, PlanningSlots};
pub use rows::SupervisedRows;
pub use video::{build_video_sample, VideoFrame, VideoSeqConfig};

use anyhow::{bail, Result};

/// Label value of positions without a loss (PyTorch's `ignore_index`).
pub const IGNORE_INDEX: i64 = -100;

/// One sequence with its labels and attention spec (all vectors have the same length).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sample {
    /// Token ids.
    pub ids: Vec<i64>,
    /// Text labels, HF convention (shifted by the loss); `IGNORE_INDEX` where unsupervised.
    pub text_labels: Vec<i64>,
    /// Next-frame labels aligned with the outputs; `IGNORE_INDEX` where unsupervised.
    pub frame_labels: Vec<i64>,
    /// Frame label equals the input token at this position (unchanged since the previous frame).
    pub unchanged: Vec<bool>,
    /// Attention description.
    pub attn: AttnSpec,
}

impl Sample {
    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// True for an empty sample.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Checks that all per-position vectors have the same length.
    pub fn check(&self) -> Result<()> {
        let n = self.ids.len();
        let lens = [self.text_labels.len(), self.frame_labels.len(), self.unchanged.len(), self.attn.horizon.len(), self.attn.is_pad.len()];
        if lens.iter().any(|&l| l != n) {
            bail!("sample vectors disagree in length: ids {n}, others {lens:?}");
        }
        Ok(())
    }
}
