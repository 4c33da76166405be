//! Batching samples: right-padding with `[PAD]` to a common length, building the block mask and
//! listing the supervised rows of both label kinds (on the host, where the labels already are).
//!
//! Legend: B batch, L padded length.

use crate::sequence::mask::{block_mask, prefix_layout, PrefixLayout};
use crate::sequence::rows::SupervisedRows;
use crate::sequence::{Sample, IGNORE_INDEX};
use crate::vocab::VocabLayout;
use anyhow::{bail, Result};
use tch::{Device, Tensor};

/// A collated batch, all tensors on one device.
#[derive(Debug)]
pub struct Batch {
    /// Token ids `[B, L]` (int64), `[PAD]` after each sample's end.
    pub ids_BL: Tensor,
    /// Text labels `[B, L]`, Hugging Face convention (shifted in the loss), −100 = ignore.
    pub text_labels_BL: Tensor,
    /// Frame labels `[B, L]`, aligned with the outputs, −100 = ignore.
    pub frame_labels_BL: Tensor,
    /// `[B, L]` bool: frame label equals the input token (DFL β weight).
    pub unchanged_BL: Tensor,
    /// `[B, L]` bool: the frame label is a code, not a frame's start / end token (Eq. 3 of the
    /// paper weights codes only).
    pub frame_code_BL: Tensor,
    /// Block attention mask `[B, 1, L, L]`, bool, true = may attend (see [`crate::sequence::mask`]).
    pub mask_B1LL: Tensor,
    /// The same attention as frame spans, when every sample is prefix-shaped (for
    /// `model.attention = "prefix"`; see [`crate::sequence::mask::prefix_spans`]).
    pub prefix: Option<PrefixLayout>,
    /// Output rows scored by the shifted text CE (see [`SupervisedRows`]).
    pub text_rows: SupervisedRows,
    /// Output rows scored by the frame loss (DFL), with their unchanged flags.
    pub frame_rows: SupervisedRows,
    /// Unpadded length of each sample.
    pub lengths: Vec<usize>,
}

/// Right-pads `samples` to the longest (or to `pad_to`, which must not be shorter) and builds the mask.
pub fn collate(samples: &[Sample], layout: &VocabLayout, pad_to: Option<usize>, device: Device) -> Result<Batch> {
    if samples.is_empty() {
        bail!("collate: empty batch");
    }
    let longest = samples.iter().map(Sample::len).max().unwrap_or(0);
    let len = pad_to.unwrap_or(longest);
    if len < longest {
        bail!("collate: pad_to = {len} is shorter than the longest sample ({longest})");
    }
    let b = samples.len();
    let (mut ids, mut tl, mut fl, mut un) = (Vec::with_capacity(b * len), Vec::new(), Vec::new(), Vec::new());
    for (i, s) in samples.iter().enumerate() {
        s.check().map_err(|e| e.context(format!("collate: sample {i}")))?;
        let pad = len - s.len();
        ids.extend(s.ids.iter().copied().chain(std::iter::repeat_n(layout.pad() as i64, pad)));
        tl.extend(s.text_labels.iter().copied().chain(std::iter::repeat_n(IGNORE_INDEX, pad)));
        fl.extend(s.frame_labels.iter().copied().chain(std::iter::repeat_n(IGNORE_INDEX, pad)));
        un.extend(s.unchanged.iter().copied().chain(std::iter::repeat_n(false, pad)));
    }
    let shape = [b as i64, len as i64];
    let t = |v: &[i64]| -> Result<Tensor> { crate::runtime::upload(&Tensor::from_slice(v).f_view(shape)?, device) };
    let specs: Vec<_> = samples.iter().map(|s| &s.attn).collect();
    Ok(Batch {
        ids_BL: t(&ids)?,
        text_labels_BL: t(&tl)?,
        frame_labels_BL: t(&fl)?,
        unchanged_BL: crate::runtime::upload(&Tensor::from_slice(&un).f_view(shape)?, device)?,
        frame_code_BL: crate::runtime::upload(&Tensor::from_slice(&frame_codes(&fl, layout)).f_view(shape)?, device)?,
        mask_B1LL: block_mask(&specs, len, device)?,
        prefix: prefix_layout(&specs, len),
        text_rows: SupervisedRows::shifted(&tl, b, len, device)?,
        frame_rows: SupervisedRows::aligned(&fl, &un, layout, b, len, device)?,
        lengths: samples.iter().map(Sample::len).collect(),
    })
}

/// Per position: the frame label is a code (supervised, and neither a start nor an end token).
fn frame_codes(labels: &[i64], layout: &VocabLayout) -> Vec<bool> {
    let delimiters = [layout.sod(), layout.eod(), layout.soi(), layout.eoi()].map(|t| t as i64);
    labels.iter().map(|l| *l != IGNORE_INDEX && !delimiters.contains(l)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::language::build_text_sample;

    #[test]
    fn right_pads_and_masks_pad_columns() {
        let v = VocabLayout::paper();
        let a = build_text_sample(&v, &[1, 2, 3]).unwrap();
        let b = build_text_sample(&v, &[4]).unwrap();
        let batch = collate(&[a, b], &v, None, Device::Cpu).unwrap();
        assert_eq!(batch.ids_BL.size(), vec![2, 5]);
        assert_eq!(batch.lengths, vec![5, 3]);
        let row: Vec<i64> = Vec::try_from(batch.ids_BL.get(1)).unwrap();
        assert_eq!(row, vec![50256, 4, 50256, 50295, 50295]);
        let tl: Vec<i64> = Vec::try_from(batch.text_labels_BL.get(1)).unwrap();
        assert_eq!(&tl[3..], &[IGNORE_INDEX, IGNORE_INDEX]);
        // Sample 1's pad columns 3, 4 are hidden from its real rows.
        let m = batch.mask_B1LL.get(1).get(0);
        let row2: Vec<bool> = Vec::try_from(m.get(2)).unwrap();
        assert_eq!(row2, vec![true, true, true, false, false]);
        // Text samples are causal with trailing pads: prefix-shaped, without spans.
        assert_eq!(batch.prefix, Some(PrefixLayout { len: 5, spans: vec![vec![], vec![]] }));
        assert!(collate(&[build_text_sample(&v, &[1]).unwrap()], &v, Some(1), Device::Cpu).is_err());
    }
}
