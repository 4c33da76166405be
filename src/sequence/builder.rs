//! Incremental construction of a [`Sample`]: every push appends ids, their attention segment
//! and (ignored) labels together, so the four per-position vectors can never drift apart.

use crate::sequence::mask::AttnSpec;
use crate::sequence::{Sample, IGNORE_INDEX};
use crate::vocab::VocabLayout;
use anyhow::{bail, Result};
use std::ops::Range;

/// Builds one sample; the task builders ([`crate::sequence::video`], …) are thin recipes over it.
#[derive(Debug, Clone)]
pub struct SampleBuilder {
    layout: VocabLayout,
    s: Sample,
}

impl SampleBuilder {
    /// An empty sample using `layout`'s ids.
    pub fn new(layout: &VocabLayout) -> Self {
        Self { layout: *layout, s: Sample::default() }
    }

    /// The vocabulary layout.
    pub fn layout(&self) -> &VocabLayout {
        &self.layout
    }

    /// Current length.
    pub fn len(&self) -> usize {
        self.s.ids.len()
    }

    /// True when nothing was pushed.
    pub fn is_empty(&self) -> bool {
        self.s.ids.is_empty()
    }

    fn push_ids(&mut self, ids: &[u32]) -> Range<usize> {
        let start = self.len();
        self.s.ids.extend(ids.iter().map(|&i| i as i64));
        self.s.text_labels.extend(std::iter::repeat_n(IGNORE_INDEX, ids.len()));
        self.s.frame_labels.extend(std::iter::repeat_n(IGNORE_INDEX, ids.len()));
        self.s.unchanged.extend(std::iter::repeat_n(false, ids.len()));
        start..self.len()
    }

    /// Appends causal tokens (text, task tokens, slots). With `supervised`, their text labels are
    /// their own ids (Hugging Face convention: the loss shifts, so token i is predicted at i - 1).
    pub fn push_causal(&mut self, ids: &[u32], supervised: bool) -> Range<usize> {
        let r = self.push_ids(ids);
        self.s.attn.push_causal(ids.len());
        if supervised {
            for i in r.clone() {
                self.s.text_labels[i] = self.s.ids[i];
            }
        }
        r
    }

    /// Appends a bidirectional block of raw ids (e.g. Show-o's captioning prefix).
    pub fn push_block(&mut self, ids: &[u32]) -> Range<usize> {
        let r = self.push_ids(ids);
        self.s.attn.push_block(ids.len());
        r
    }

    /// Appends a high-resolution frame `<|soi|> codes <|eoi|>` as one image span.
    pub fn push_context_frame(&mut self, codes: &[u32]) -> Result<Range<usize>> {
        let ids = self.frame_ids(self.layout.soi(), codes, self.layout.eoi(), true)?;
        Ok(self.push_block(&ids))
    }

    /// Appends a low-resolution frame `<|sod|> codes <|eod|>` as one image span.
    pub fn push_dynamic_frame(&mut self, codes: &[u32]) -> Result<Range<usize>> {
        let ids = self.frame_ids(self.layout.sod(), codes, self.layout.eod(), false)?;
        Ok(self.push_block(&ids))
    }

    /// Wraps codes in start/end ids, mapping each code to its token id (errors name the code).
    fn frame_ids(&self, start: u32, codes: &[u32], end: u32, context: bool) -> Result<Vec<u32>> {
        let mut ids = Vec::with_capacity(codes.len() + 2);
        ids.push(start);
        for &c in codes {
            ids.push(if context { self.layout.context_code(c)? } else { self.layout.dynamic_code(c)? });
        }
        ids.push(end);
        Ok(ids)
    }

    /// Next-frame labels (docs/MODEL.md §4): the output at position p of frame `from` is trained on the
    /// token at position p of frame `to` (start/end slots included), and marked unchanged where
    /// that token equals the input token.
    pub fn link_frames(&mut self, from: Range<usize>, to: Range<usize>) -> Result<()> {
        if from.len() != to.len() || from.end > self.len() || to.end > self.len() {
            bail!("link_frames: frames {from:?} and {to:?} differ in length or lie outside the sample of {}", self.len());
        }
        for (i, j) in from.zip(to) {
            self.s.frame_labels[i] = self.s.ids[j];
            self.s.unchanged[i] = self.s.ids[j] == self.s.ids[i];
        }
        Ok(())
    }

    /// Finishes the sample.
    pub fn finish(self) -> Sample {
        self.s
    }

    /// The attention spec so far (for inspection in tests).
    pub fn attn(&self) -> &AttnSpec {
        &self.s.attn
    }
}
