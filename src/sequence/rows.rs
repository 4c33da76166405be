//! The supervised output rows of a collated batch, listed on the host at collate time.
//!
//! Only a fraction of the positions carry a label (about 330 of the 1621 of a planning sample;
//! the frame codes of a video sample), so the losses of [`crate::loss::sparse`] run `lm_head`
//! on those rows only. Listing them here, from the host-side label vectors collate already
//! holds, gives the index tensors without a device `nonzero` (which would sync the step).
//!
//! A row is a flat index `b·L + i` into the `[B·L]` outputs, paired with the label its output is
//! scored against: `label[b, i + 1]` for the shifted text labels (Hugging Face convention),
//! `label[b, i]` for the aligned frame labels.
//!
//! Legend: B batch, L padded length, N supervised rows.

use crate::sequence::IGNORE_INDEX;
use crate::vocab::VocabLayout;
use anyhow::{bail, Result};
use tch::{Device, Tensor};

/// The rows of one label kind that carry a loss, in (b, i) order.
#[derive(Debug)]
pub struct SupervisedRows {
    /// Flat output rows `b·L + i` (int64 `[N]`).
    pub rows_N: Tensor,
    /// The label each row is scored against (int64 `[N]`).
    pub labels_N: Tensor,
    /// The label equals the input token at the row (bool `[N]`; DFL's β weight).
    pub unchanged_N: Tensor,
    /// The label is a frame code, not a frame's start / end token (bool `[N]`; all false for
    /// text rows). Eq. 3 of the paper sums over a frame's codes only.
    pub code_N: Tensor,
    /// Frames whose next-frame labels the rows hold: the rows labelled with a frame's start
    /// token (host count; 0 for text rows). DFL's `per_frame` divisor.
    pub frames: i64,
    /// Positions of the dense label tensor the rows come from, supervised or not: B·L for
    /// aligned labels, B·(L − 1) for shifted ones (DFL's `all_positions` divisor).
    pub positions: i64,
}

impl SupervisedRows {
    /// Rows of aligned labels `[B·L]` (output i vs label i), with their unchanged flags; `layout`
    /// tells a frame's start / end tokens from its codes.
    pub fn aligned(labels: &[i64], unchanged: &[bool], layout: &VocabLayout, b: usize, l: usize, device: Device) -> Result<Self> {
        check_len(labels.len(), b, l)?;
        check_len(unchanged.len(), b, l)?;
        let picked = (0..b * l).filter(|&r| labels[r] != IGNORE_INDEX).map(|r| (r, labels[r], unchanged[r]));
        let mut rows = Self::of(picked, (b * l) as i64, device)?;
        let (starts, ends) = ([layout.sod() as i64, layout.soi() as i64], [layout.eod() as i64, layout.eoi() as i64]);
        let sup = labels.iter().filter(|&&x| x != IGNORE_INDEX);
        let code: Vec<bool> = sup.clone().map(|x| !starts.contains(x) && !ends.contains(x)).collect();
        rows.frames = sup.filter(|x| starts.contains(x)).count() as i64;
        rows.code_N = crate::runtime::upload(&Tensor::from_slice(&code), device)?;
        Ok(rows)
    }

    /// Rows of shifted labels `[B·L]` (output i vs label i + 1, so i < L − 1: the last output of
    /// a sample is never scored, and no pair crosses into the next sample).
    pub fn shifted(labels: &[i64], b: usize, l: usize, device: Device) -> Result<Self> {
        check_len(labels.len(), b, l)?;
        let picked = (0..b)
            .flat_map(|s| (0..l.saturating_sub(1)).map(move |i| s * l + i))
            .filter(|&r| labels[r + 1] != IGNORE_INDEX)
            .map(|r| (r, labels[r + 1], false));
        Self::of(picked, (b * l.saturating_sub(1)) as i64, device)
    }

    fn of(picked: impl Iterator<Item = (usize, i64, bool)>, positions: i64, device: Device) -> Result<Self> {
        let (mut rows, mut labels, mut unchanged) = (Vec::new(), Vec::new(), Vec::new());
        for (r, label, same) in picked {
            rows.push(r as i64);
            labels.push(label);
            unchanged.push(same);
        }
        Ok(Self {
            rows_N: crate::runtime::upload(&Tensor::from_slice(&rows), device)?,
            labels_N: crate::runtime::upload(&Tensor::from_slice(&labels), device)?,
            code_N: crate::runtime::upload(&Tensor::from_slice(&vec![false; rows.len()]), device)?,
            unchanged_N: crate::runtime::upload(&Tensor::from_slice(&unchanged), device)?,
            frames: 0,
            positions,
        })
    }

    /// Number of supervised rows (known on the host: no sync).
    pub fn len(&self) -> i64 {
        self.rows_N.size()[0]
    }

    /// True when no row carries a loss.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

fn check_len(n: usize, b: usize, l: usize) -> Result<()> {
    if n != b * l {
        bail!("supervised rows: {n} label entries for a [{b}, {l}] batch");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const X: i64 = IGNORE_INDEX;

    fn ints(t: &Tensor) -> Vec<i64> {
        Vec::try_from(t).unwrap()
    }

    #[test]
    fn shifted_rows_pair_output_i_with_label_i_plus_1_inside_each_sample() {
        // Sample 0 supervises positions 1 and 3; sample 1 positions 0 (never scored: nothing
        // precedes it) and 2. Position 3 of sample 0 must not pair with position 0 of sample 1.
        let labels = [X, 11, X, 13, 20, X, 22, X];
        let r = SupervisedRows::shifted(&labels, 2, 4, Device::Cpu).unwrap();
        assert_eq!(ints(&r.rows_N), vec![0, 2, 5]);
        assert_eq!(ints(&r.labels_N), vec![11, 13, 22]);
        assert_eq!((r.len(), r.positions), (3, 6));
    }

    #[test]
    fn aligned_rows_keep_position_and_unchanged_flag() {
        let v = VocabLayout::paper();
        let labels = [5, X, 7, X, X, 9];
        let unchanged = [true, false, false, false, true, true];
        let r = SupervisedRows::aligned(&labels, &unchanged, &v, 2, 3, Device::Cpu).unwrap();
        assert_eq!(ints(&r.rows_N), vec![0, 2, 5]);
        assert_eq!(ints(&r.labels_N), vec![5, 7, 9]);
        assert_eq!(Vec::<bool>::try_from(&r.unchanged_N).unwrap(), vec![true, false, true]);
        assert_eq!(r.positions, 6);
        let none = SupervisedRows::aligned(&[X; 6], &[false; 6], &v, 2, 3, Device::Cpu).unwrap();
        assert!(none.is_empty());
        assert!(SupervisedRows::aligned(&labels, &unchanged, &v, 2, 4, Device::Cpu).is_err());
    }

    #[test]
    fn aligned_rows_tell_codes_from_frame_delimiters_and_count_frames() {
        let v = VocabLayout::paper();
        let (s, e, c) = (v.sod() as i64, v.eod() as i64, v.dynamic_code(3).unwrap() as i64);
        // Two linked frames in sample 0, one in sample 1 (each: start, 2 codes, end).
        let labels = [s, c, c, e, s, c, c, e, X, s, c, c, e, X, X, X];
        let r = SupervisedRows::aligned(&labels, &[false; 16], &v, 2, 8, Device::Cpu).unwrap();
        assert_eq!(r.frames, 3);
        let code = Vec::<bool>::try_from(&r.code_N).unwrap();
        assert_eq!(code.iter().filter(|&&x| x).count(), 6);
        assert_eq!(code[..4], [false, true, true, false]);
        assert_eq!(SupervisedRows::shifted(&labels, 2, 8, Device::Cpu).unwrap().frames, 0);
    }
}
