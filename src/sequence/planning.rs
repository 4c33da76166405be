//! The planning fine-tuning sequence of docs/MODEL.md §7:
//!
//! ```text
//! <|mmu|> <|t2d|> [system prompt] [<|soi|> history context <|eoi|>] [history × (<|sod|> 28 <|eod|>)]
//! [<|soi|> current context <|eoi|>] [command slot] [ego slot]? (<|sot|> answer <|eot|>)?
//! [future × (<|sod|> 28 <|eod|>)] <|act|> × num_act
//! ```
//!
//! The builder returns the positions the fine-tuning schedule needs ([`PlanningSlots`]): the
//! command and ego slots (their embeddings are replaced by the command embedding / ego MLP), the
//! last `num_queries` `<|act|>` positions (replaced by learned action queries; the action head reads
//! the final-LayerNorm states there), the answer span and the future frames.
//!
//! Decisions (the public layout leaves them open):
//! - Slot placeholders are `<|act|>` ids: any non-pad id works because the embedding is replaced,
//!   and `[PAD]` would hide the column from attention.
//! - Future frames follow the next-frame rule of video pretraining: frame k's outputs are labelled
//!   with frame k+1, the last frame is unlabelled. So `future[0]` is an input-only seed (normally
//!   the current low-res frame, what inference feeds first); n frames give n-1 supervised frames.
//! - Attention is the PWM rule: image spans bidirectional, everything else causal.

use crate::sequence::builder::SampleBuilder;
use crate::sequence::Sample;
use crate::vocab::VocabLayout;
use anyhow::{bail, Context, Result};
use std::ops::Range;

/// The high-resolution frames a planning sequence carries for its dynamic frame `i` (record
/// frame indices), as the image tokenizer's `t` context frames: history frames (before
/// `current`) come after the history context frame `first` alone, the future block after it and
/// the current context frame (see [`crate::sequence::video::most_recent`]).
pub fn carried_context(first: usize, current: usize, i: usize, t: usize) -> Vec<usize> {
    let entered: &[usize] = if i < current { &[first] } else { &[first, current] };
    crate::sequence::video::most_recent(entered, t)
}

/// Inputs of one planning sample (codes are codebook indices, text are text ids).
#[derive(Debug, Clone)]
pub struct PlanningInput<'a> {
    /// System prompt text ids.
    pub system_prompt: &'a [u32],
    /// Context codes of the high-resolution frame before the history.
    pub history_context: &'a [u32],
    /// Dynamic codes of the history frames, oldest first.
    pub history: &'a [Vec<u32>],
    /// Context codes of the current high-resolution frame.
    pub current_context: &'a [u32],
    /// Whether an ego-status slot follows the command slot.
    pub with_ego: bool,
    /// Answer text ids (without sot/eot); `None` leaves the text block out (NAVSIM).
    pub answer: Option<&'a [u32]>,
    /// Dynamic codes of the future block; `future[0]` is the input-only seed frame.
    pub future: &'a [Vec<u32>],
    /// Number of `<|act|>` tokens at the end (7).
    pub num_act: usize,
    /// How many of the last `<|act|>` tokens become action queries (6 nuScenes, 8 NAVSIM).
    pub num_queries: usize,
}

/// Positions in a planning sample that the fine-tuning schedule uses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlanningSlots {
    /// Command slot (embedding replaced by the learned command embedding).
    pub command: usize,
    /// Ego slot (embedding replaced by the ego MLP output), when present.
    pub ego: Option<usize>,
    /// Action-query positions, in waypoint order.
    pub action_queries: Vec<usize>,
    /// `<|sot|> answer <|eot|>` span, if any.
    pub answer: Option<Range<usize>>,
    /// Spans of the future frames (30 tokens each).
    pub future_frames: Vec<Range<usize>>,
}

/// Builds a planning sample and its slot positions (see the module docs).
pub fn build_planning_sample(layout: &VocabLayout, input: &PlanningInput) -> Result<(Sample, PlanningSlots)> {
    if input.num_queries > input.num_act {
        bail!("planning: {} action queries but only {} <|act|> tokens", input.num_queries, input.num_act);
    }
    let mut b = SampleBuilder::new(layout);
    b.push_causal(&[layout.mmu(), layout.t2d()], false);
    b.push_causal(input.system_prompt, false);
    b.push_context_frame(input.history_context).context("planning: history context frame")?;
    for (t, f) in input.history.iter().enumerate() {
        b.push_dynamic_frame(f).with_context(|| format!("planning: history frame {t}"))?;
    }
    b.push_context_frame(input.current_context).context("planning: current context frame")?;
    let command = b.push_causal(&[layout.act()], false).start;
    let ego = input.with_ego.then(|| b.push_causal(&[layout.act()], false).start);
    let answer = match input.answer {
        None => None,
        Some(text) => {
            if let Some(&t) = text.iter().find(|&&t| !layout.is_text_token(t)) {
                bail!("planning: answer token {t} is not a text id");
            }
            let start = b.push_causal(&[layout.sot()], false).start;
            b.push_causal(text, true);
            let end = b.push_causal(&[layout.eot()], true).end;
            Some(start..end)
        }
    };
    let mut future_frames = Vec::with_capacity(input.future.len());
    for (t, f) in input.future.iter().enumerate() {
        future_frames.push(b.push_dynamic_frame(f).with_context(|| format!("planning: future frame {t}"))?);
    }
    for w in future_frames.windows(2) {
        b.link_frames(w[0].clone(), w[1].clone())?;
    }
    let acts = b.push_causal(&vec![layout.act(); input.num_act], false);
    let action_queries = (acts.end - input.num_queries..acts.end).collect();
    Ok((b.finish(), PlanningSlots { command, ego, action_queries, answer, future_frames }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::IGNORE_INDEX;

    #[test]
    fn carried_context_of_history_and_future_frames() {
        // A packed nuScenes record: history frames 0..11, current frame 11, futures after it.
        assert_eq!(carried_context(0, 11, 0, 2), vec![0, 0], "history frames see the history context alone");
        assert_eq!(carried_context(0, 11, 10, 2), vec![0, 0]);
        assert_eq!(carried_context(0, 11, 11, 2), vec![0, 11], "the future block follows both context frames");
        assert_eq!(carried_context(0, 11, 22, 1), vec![11]);
    }

    #[test]
    fn slots_and_labels() {
        let v = VocabLayout::paper();
        let hist = vec![vec![1u32, 2], vec![3, 4]];
        let fut = vec![vec![3u32, 4], vec![3, 5], vec![6, 5]];
        let input = PlanningInput {
            system_prompt: &[7, 8],
            history_context: &[1],
            history: &hist,
            current_context: &[2],
            with_ego: true,
            answer: Some(&[9]),
            future: &fut,
            num_act: 3,
            num_queries: 2,
        };
        let (s, slots) = build_planning_sample(&v, &input).unwrap();
        // 2 task + 2 prompt + 3 ctx + 2×4 hist + 3 ctx = 18 -> command 18, ego 19, answer 20..23.
        assert_eq!((slots.command, slots.ego), (18, Some(19)));
        assert_eq!(slots.answer, Some(20..23));
        assert_eq!(slots.future_frames, vec![23..27, 27..31, 31..35]);
        assert_eq!(slots.action_queries, vec![36, 37]);
        assert_eq!(s.len(), 38);
        assert_eq!(s.ids[18], v.act() as i64);
        assert_eq!(&s.text_labels[20..23], &[IGNORE_INDEX, 9, v.eot() as i64]);
        // Seed frame 23..27 predicts the first real future frame 27..31.
        assert_eq!(&s.frame_labels[23..27], &s.ids[27..31]);
        assert_eq!(&s.frame_labels[27..31], &s.ids[31..35]);
        assert!(s.frame_labels[31..].iter().all(|&l| l == IGNORE_INDEX));
        // Future frames are blocks; action tokens are causal.
        assert_eq!(s.attn.horizon[23], 27);
        assert_eq!(s.attn.horizon[36], 37);
    }
}
