//! Video pretraining sequences (docs/MODEL.md §4, §6): low-resolution frames `<|sod|> 28 codes <|eod|>`
//! in time order, with a high-resolution context frame `<|soi|> 448 codes <|eoi|>` entering before
//! the low-resolution frame it belongs to (once per second: every `context_every`-th frame).
//!
//! Labels are next-frame, position for position: the output at position p of low-res frame t is
//! trained on the token at position p of low-res frame t+1 (sod/eod slots included), skipping any
//! context frame in between. Context frames and the last low-res frame carry no labels.
//! `unchanged[i]` marks labels equal to the input token (DFL's β weight).

use crate::sequence::builder::SampleBuilder;
use crate::sequence::Sample;
use crate::vocab::VocabLayout;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// Sizes of the video sequence (TOML section `[sequence.video]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct VideoSeqConfig {
    /// Codes of one low-resolution frame (4×7 = 28).
    pub dynamic_tokens: usize,
    /// Codes of one high-resolution context frame (16×28 = 448).
    pub context_tokens: usize,
    /// A context frame enters every this many frames (10 = once per second at 10 Hz).
    pub context_every: usize,
}

impl Default for VideoSeqConfig {
    fn default() -> Self {
        Self { dynamic_tokens: 28, context_tokens: 448, context_every: 10 }
    }
}

impl VideoSeqConfig {
    /// Indices (within a clip of `num_frames`) of the frames that carry a context frame.
    pub fn context_frames(&self, num_frames: usize) -> Vec<usize> {
        (0..num_frames).step_by(self.context_every.max(1)).collect()
    }

    /// The high-resolution frames this sequence carries for its frame `i`, as the image
    /// tokenizer's `t` context frames (docs/PAPER-READINGS.md, "Context of the dynamic codes"):
    /// the `t` most recent context frames at or before `i` ([`Self::context_frames`]).
    pub fn carried_context(&self, i: usize, t: usize) -> Vec<usize> {
        let every = self.context_every.max(1);
        let entered: Vec<usize> = (0..=i / every).map(|k| k * every).collect();
        most_recent(&entered, t)
    }

    /// Sequence length of a clip of `num_frames` with context at [`Self::context_frames`].
    pub fn sequence_len(&self, num_frames: usize) -> usize {
        num_frames * (self.dynamic_tokens + 2) + self.context_frames(num_frames).len() * (self.context_tokens + 2)
    }
}

/// The last `t` of the context frames `entered` (in time order), oldest first; while fewer than
/// `t` have entered, the oldest stands in for the missing ones (the tokenizer takes exactly `t`).
pub fn most_recent(entered: &[usize], t: usize) -> Vec<usize> {
    let Some(&oldest) = entered.first() else { return Vec::new() };
    let have = &entered[entered.len().saturating_sub(t)..];
    std::iter::repeat_n(oldest, t - have.len()).chain(have.iter().copied()).collect()
}

/// One frame of a clip: its low-resolution codes and, optionally, its high-resolution codes.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoFrame {
    /// Dynamic (Q_l) codes, `dynamic_tokens` of them.
    pub dynamic: Vec<u32>,
    /// Context (Q_h) codes, `context_tokens` of them, when this frame enters at high resolution.
    pub context: Option<Vec<u32>>,
}

/// Builds the pretraining sample of a clip (see the module docs).
pub fn build_video_sample(layout: &VocabLayout, cfg: &VideoSeqConfig, frames: &[VideoFrame]) -> Result<Sample> {
    if frames.is_empty() {
        bail!("video sample needs at least one frame");
    }
    let mut b = SampleBuilder::new(layout);
    let mut dyn_spans = Vec::with_capacity(frames.len());
    for (t, f) in frames.iter().enumerate() {
        if let Some(ctx) = &f.context {
            if ctx.len() != cfg.context_tokens {
                bail!("frame {t}: {} context codes, expected sequence.video.context_tokens = {}", ctx.len(), cfg.context_tokens);
            }
            b.push_context_frame(ctx).with_context(|| format!("context frame {t}"))?;
        }
        if f.dynamic.len() != cfg.dynamic_tokens {
            bail!("frame {t}: {} dynamic codes, expected sequence.video.dynamic_tokens = {}", f.dynamic.len(), cfg.dynamic_tokens);
        }
        dyn_spans.push(b.push_dynamic_frame(&f.dynamic).with_context(|| format!("dynamic frame {t}"))?);
    }
    for w in dyn_spans.windows(2) {
        b.link_frames(w[0].clone(), w[1].clone())?;
    }
    Ok(b.finish())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::IGNORE_INDEX;
    use crate::vocab::VocabConfig;

    fn tiny() -> (VocabLayout, VideoSeqConfig) {
        let v = VocabLayout::new(&VocabConfig { text_vocab_size: 10, sot_eot_id: 9, num_specials: 9, context_codebook_size: 8, dynamic_codebook_size: 8, showo_compat_ids: false })
            .unwrap();
        (v, VideoSeqConfig { dynamic_tokens: 2, context_tokens: 3, context_every: 2 })
    }

    #[test]
    fn layout_labels_and_unchanged() {
        let (v, cfg) = tiny();
        let ctx = cfg.context_frames(3);
        assert_eq!(ctx, vec![0, 2]);
        let frames: Vec<VideoFrame> = [[1u32, 2], [1, 3], [4, 3]]
            .iter()
            .enumerate()
            .map(|(t, d)| VideoFrame { dynamic: d.to_vec(), context: ctx.contains(&t).then(|| vec![5, 6, 7]) })
            .collect();
        let s = build_video_sample(&v, &cfg, &frames).unwrap();
        assert_eq!(s.len(), cfg.sequence_len(3));
        let (sod, eod, soi, eoi) = (v.sod() as i64, v.eod() as i64, v.soi() as i64, v.eoi() as i64);
        let d = |c: u32| v.dynamic_code(c).unwrap() as i64;
        let c = |k: u32| v.context_code(k).unwrap() as i64;
        let ids = vec![soi, c(5), c(6), c(7), eoi, sod, d(1), d(2), eod, sod, d(1), d(3), eod, soi, c(5), c(6), c(7), eoi, sod, d(4), d(3), eod];
        assert_eq!(s.ids, ids);
        let x = IGNORE_INDEX;
        // Frame 0 (positions 5..9) -> frame 1 (9..13); frame 1 -> frame 2 (18..22), skipping the context frame.
        let want = vec![x, x, x, x, x, sod, d(1), d(3), eod, sod, d(4), d(3), eod, x, x, x, x, x, x, x, x, x];
        assert_eq!(s.frame_labels, want);
        let u: Vec<usize> = s.unchanged.iter().enumerate().filter(|(_, &b)| b).map(|(i, _)| i).collect();
        // Unchanged: sod/eod slots always, code 1 at frame 0 pos 1, code 3 at frame 1 pos 2.
        assert_eq!(u, vec![5, 6, 8, 9, 11, 12]);
        assert!(s.text_labels.iter().all(|&l| l == IGNORE_INDEX));
        // Each span is a block; horizons equal span ends.
        assert_eq!(&s.attn.horizon[..9], &[5, 5, 5, 5, 5, 9, 9, 9, 9]);
        // Every frame is one span, so pretraining can run prefix attention (docs/ATTENTION.md).
        let spans = crate::sequence::prefix_spans(&s.attn, s.len()).expect("prefix-shaped");
        assert_eq!(spans, vec![(0, 5), (5, 4), (9, 4), (13, 5), (18, 4)]);
    }

    #[test]
    fn carried_context_is_the_latest_context_frames_entered() {
        let cfg = VideoSeqConfig { context_every: 10, ..Default::default() };
        assert_eq!(cfg.carried_context(0, 2), vec![0, 0], "one frame entered: it stands in twice");
        assert_eq!(cfg.carried_context(9, 2), vec![0, 0]);
        assert_eq!(cfg.carried_context(10, 2), vec![0, 10]);
        assert_eq!(cfg.carried_context(23, 2), vec![10, 20]);
        assert_eq!(cfg.carried_context(23, 1), vec![20]);
        assert_eq!(cfg.carried_context(23, 4), vec![0, 0, 10, 20]);
        // Every carried frame is one the sequence holds at high resolution, at or before i.
        for i in 0..24 {
            assert!(cfg.carried_context(i, 2).iter().all(|c| cfg.context_frames(24).contains(c) && *c <= i));
        }
    }

    #[test]
    fn bad_lengths_and_codes_are_errors() {
        let (v, cfg) = tiny();
        let e = build_video_sample(&v, &cfg, &[VideoFrame { dynamic: vec![1], context: None }]).unwrap_err();
        assert!(e.to_string().contains("dynamic codes"), "{e}");
        let e = build_video_sample(&v, &cfg, &[VideoFrame { dynamic: vec![1, 99], context: None }]).unwrap_err();
        assert!(format!("{e:#}").contains("99"), "{e:#}");
    }
}
