//! The attention-mask rule of docs/MODEL.md §3, in ONE place.
//!
//! Every sequence describes its attention with an [`AttnSpec`]: for each position, the exclusive
//! end of the columns it may see (its *horizon*) and whether it is `[PAD]`. The three kinds of
//! segment map onto horizons like this:
//!
//! - causal tokens (text, command, ego, action): horizon = own position + 1;
//! - an image span (`<|soi|> … <|eoi|>` or `<|sod|> … <|eod|>`): horizon = end of the span, so it
//!   sees itself fully and everything before it (full within a frame, causal across frames);
//! - Show-o's text-to-image image rows: horizon = everything ([`HORIZON_ALL`]).
//!
//! Show-o's captioning prefix ("everything up to `<|eoi|>` visible to every row") is one block over
//! the prefix. [`visibility_mask`] then applies the single rule
//!
//! ```text
//! row i (absolute position q_offset + i) may see column j
//!     iff (j < horizon[i] and column j is not [PAD])  or  j == q_offset + i
//! ```
//!
//! The diagonal term keeps every row non-empty (a `[PAD]` row sees itself), so softmax never sees
//! a fully masked row and never produces NaN. The same function serves the full-sequence forward
//! (q_offset 0) and a KV-cache chunk (q_offset = cached length), which is why cached generation
//! matches the full forward.
//!
//! Legend: B batch, T query rows, K key columns, L sequence length.

use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

/// Horizon of rows that see every non-pad column (Show-o text-to-image rows).
pub const HORIZON_ALL: i64 = i64::MAX;

/// Attention description of one sample (see the module docs).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AttnSpec {
    /// Exclusive end of the visible columns of each position.
    pub horizon: Vec<i64>,
    /// Whether each position is `[PAD]` (its column is hidden from every row).
    pub is_pad: Vec<bool>,
}

impl AttnSpec {
    /// An empty spec.
    pub fn new() -> Self {
        Self::default()
    }
    /// Number of positions described.
    pub fn len(&self) -> usize {
        self.horizon.len()
    }
    /// True when no position is described.
    pub fn is_empty(&self) -> bool {
        self.horizon.is_empty()
    }
    /// Appends `n` causal positions.
    pub fn push_causal(&mut self, n: usize) {
        for _ in 0..n {
            let p = self.horizon.len() as i64;
            self.horizon.push(p + 1);
            self.is_pad.push(false);
        }
    }
    /// Appends a bidirectional block of `n` positions (an image span, or a captioning prefix).
    pub fn push_block(&mut self, n: usize) {
        let end = (self.horizon.len() + n) as i64;
        self.horizon.extend(std::iter::repeat_n(end, n));
        self.is_pad.extend(std::iter::repeat_n(false, n));
    }
    /// Appends `n` positions that see every non-pad column of the sequence.
    pub fn push_all(&mut self, n: usize) {
        self.horizon.extend(std::iter::repeat_n(HORIZON_ALL, n));
        self.is_pad.extend(std::iter::repeat_n(false, n));
    }
    /// Appends `n` `[PAD]` positions (hidden as columns; as rows they are causal, so never empty).
    pub fn push_pad(&mut self, n: usize) {
        for _ in 0..n {
            let p = self.horizon.len() as i64;
            self.horizon.push(p + 1);
            self.is_pad.push(true);
        }
    }
}

/// THE rule (module docs): boolean mask `[B, 1, T, K]`, true = may attend.
///
/// `horizon_BT`: int64 horizons of the T query rows (absolute column indices);
/// `key_pad_BK`: bool, true where a key column is `[PAD]`; `q_offset`: absolute position of row 0.
pub fn visibility_mask(horizon_BT: &Tensor, key_pad_BK: &Tensor, q_offset: i64) -> Result<Tensor> {
    let (hs, ks) = (horizon_BT.size(), key_pad_BK.size());
    if hs.len() != 2 || ks.len() != 2 || hs[0] != ks[0] {
        bail!("visibility_mask: horizon must be [B, T] and key_pad [B, K] with equal B, got {hs:?} and {ks:?}");
    }
    let (t, k) = (hs[1], ks[1]);
    if q_offset < 0 || q_offset + t > k {
        bail!("visibility_mask: rows {q_offset}..{} do not fit in {k} key columns", q_offset + t);
    }
    let rows_T = Tensor::f_arange_start(q_offset, q_offset + t, (Kind::Int64, horizon_BT.device()))?;
    visibility_mask_at(horizon_BT, key_pad_BK, &rows_T)
}

/// [`visibility_mask`] with the rows' absolute positions `rows_T` given as a device tensor (no
/// host value is read: fixed-shape decode steps build their mask inside a CUDA graph).
pub fn visibility_mask_at(horizon_BT: &Tensor, key_pad_BK: &Tensor, rows_T: &Tensor) -> Result<Tensor> {
    let (t, k) = (rows_T.size()[0], key_pad_BK.size()[1]);
    let cols_11K = Tensor::f_arange(k, (Kind::Int64, horizon_BT.device()))?.f_view([1, 1, k])?;
    let rows_1T1 = rows_T.f_view([1, t, 1])?;
    let within_BTK = cols_11K.f_lt_tensor(&horizon_BT.f_unsqueeze(-1)?)?;
    let key_ok_B1K = key_pad_BK.f_logical_not()?.f_unsqueeze(1)?;
    let diag_1TK = cols_11K.f_eq_tensor(&rows_1T1)?;
    Ok(within_BTK.f_logical_and(&key_ok_B1K)?.f_logical_or(&diag_1TK)?.f_unsqueeze(1)?)
}

/// Boolean block mask `[B, 1, L, L]` for a batch of specs, right-padded to `len` with `[PAD]`.
pub fn block_mask(specs: &[&AttnSpec], len: usize, device: Device) -> Result<Tensor> {
    let mut horizon = Vec::with_capacity(specs.len() * len);
    let mut pad = Vec::with_capacity(specs.len() * len);
    for (b, s) in specs.iter().enumerate() {
        if s.len() > len {
            bail!("block_mask: sample {b} has {} positions, more than the batch length {len}", s.len());
        }
        if s.horizon.len() != s.is_pad.len() {
            bail!("block_mask: sample {b} has {} horizons but {} pad flags", s.horizon.len(), s.is_pad.len());
        }
        let mut padded = (*s).clone();
        padded.push_pad(len - s.len());
        horizon.extend(padded.horizon);
        pad.extend(padded.is_pad);
    }
    let b = specs.len() as i64;
    let h = crate::runtime::upload(&Tensor::from_slice(&horizon).f_view([b, len as i64])?, device)?;
    let p = crate::runtime::upload(&Tensor::from_slice(&pad).f_view([b, len as i64])?, device)?;
    visibility_mask(&h, &p, 0)
}

/// The frame spans of a sample whose rows all see a *prefix* of the keys, as `(start, len)` runs,
/// or `None` when the spec is not prefix-shaped. Prefix attention (docs/ATTENTION.md) computes
/// exactly [`visibility_mask`]'s attention from these runs alone, without a mask.
///
/// Prefix-shaped means: every row's horizon is its own position + 1 (causal) or the end of a run
/// of rows that all share that horizon (a span, `len` ≥ 2); no [`HORIZON_ALL`] row; no `[PAD]`
/// column before a non-pad row's horizon (a pad in the middle would be a hole in the prefix).
/// `len` ≥ the spec's length right-pads with `[PAD]` as [`block_mask`] does. Pad rows stay
/// causal, but unlike the mask they then also see the pad columns before them: their outputs,
/// which no loss reads and whose keys no real row sees, are the only ones that differ.
pub fn prefix_spans(spec: &AttnSpec, len: usize) -> Option<Vec<(usize, usize)>> {
    let n = spec.len();
    if n > len || spec.is_pad.len() != n {
        return None;
    }
    let first_pad = spec.is_pad.iter().position(|&p| p).unwrap_or(len) as i64;
    let mut spans = Vec::new();
    let mut i = 0;
    while i < n {
        let h = spec.horizon[i];
        let row = i as i64;
        if h == HORIZON_ALL || h <= row || (spec.is_pad[i] && h != row + 1) || (!spec.is_pad[i] && h > first_pad) {
            return None;
        }
        if h == row + 1 {
            i += 1;
            continue;
        }
        let end = h as usize;
        if end > n || spec.horizon[i..end].iter().any(|&x| x != h) {
            return None;
        }
        spans.push((i, end - i));
        i = end;
    }
    Some(spans)
}

/// The spans of a batch of prefix-shaped samples (each right-padded to `len`), one list per
/// sample: what `model.attention = "prefix"` needs besides q, k and v.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PrefixLayout {
    /// Padded sequence length L of the batch.
    pub len: usize,
    /// Per sample, the `(start, len)` of each span (see [`prefix_spans`]).
    pub spans: Vec<Vec<(usize, usize)>>,
}

/// [`prefix_spans`] of every sample, or `None` when any sample is not prefix-shaped (the batch
/// then runs the mask).
pub fn prefix_layout(specs: &[&AttnSpec], len: usize) -> Option<PrefixLayout> {
    let spans = specs.iter().map(|s| prefix_spans(s, len)).collect::<Option<Vec<_>>>()?;
    Some(PrefixLayout { len, spans })
}

/// Most negative finite value of a float kind: the additive value of a masked entry. A finite value
/// (as transformers uses) rather than -inf keeps user-supplied fully masked rows from producing NaN.
pub fn masked_value(kind: Kind) -> Result<f64> {
    Ok(match kind {
        Kind::Float => f32::MIN as f64,
        Kind::Double => f64::MIN,
        Kind::BFloat16 => -3.3895313892515355e38,
        Kind::Half => -65504.0,
        other => bail!("additive masks need a float kind, got {other:?}"),
    })
}

/// Converts a boolean mask (true = attend) to an additive float mask of `kind` (0 or most negative).
pub fn additive_mask(mask_bool: &Tensor, kind: Kind) -> Result<Tensor> {
    let zeros = Tensor::f_zeros(mask_bool.size(), (kind, mask_bool.device()))?;
    Ok(zeros.f_masked_fill(&mask_bool.f_logical_not()?, masked_value(kind)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(m: &Tensor) -> Vec<String> {
        let l = m.size()[2];
        (0..l)
            .map(|i| {
                let r: Vec<bool> = Vec::try_from(m.get(0).get(0).get(i)).unwrap();
                r.iter().map(|&b| if b { '1' } else { '.' }).collect()
            })
            .collect()
    }

    #[test]
    fn hand_checked_example() {
        // text(2) causal, image span(3), text(1) causal, then 2 pads from collation.
        let mut s = AttnSpec::new();
        s.push_causal(2);
        s.push_block(3);
        s.push_causal(1);
        let m = block_mask(&[&s], 8, Device::Cpu).unwrap();
        assert_eq!(m.size(), vec![1, 1, 8, 8]);
        let want = [
            "1.......", //
            "11......", //
            "11111...", // image rows see the whole span and the past
            "11111...", //
            "11111...", //
            "111111..", // text after the image is causal
            "1111111.", // pad rows: causal over non-pad columns, plus themselves
            "111111.1", //
        ];
        assert_eq!(rows(&m), want);
    }

    #[test]
    fn pad_inside_and_all_rows() {
        // A pad inside the sequence is hidden from everyone; "all" rows see every non-pad column.
        let mut s = AttnSpec::new();
        s.push_causal(1);
        s.push_pad(1);
        s.push_all(2);
        let m = block_mask(&[&s], 4, Device::Cpu).unwrap();
        assert_eq!(rows(&m), ["1...", "11..", "1.11", "1.11"]);
    }

    #[test]
    fn frames_see_their_frame_and_the_past() {
        // 3 frames of 4 tokens after a 2-token causal prefix.
        let mut s = AttnSpec::new();
        s.push_causal(2);
        for _ in 0..3 {
            s.push_block(4);
        }
        let m = block_mask(&[&s], 14, Device::Cpu).unwrap();
        for f in 0..3i64 {
            let end = 2 + 4 * (f + 1);
            for i in (2 + 4 * f)..end {
                let row: Vec<bool> = Vec::try_from(m.get(0).get(0).get(i)).unwrap();
                for (j, &b) in row.iter().enumerate() {
                    assert_eq!(b, (j as i64) < end, "frame {f} row {i} col {j}");
                }
            }
        }
    }

    #[test]
    fn prefix_spans_are_the_frame_runs_and_only_prefix_layouts_have_them() {
        let mut s = AttnSpec::new();
        s.push_causal(2);
        s.push_block(4);
        s.push_causal(1);
        s.push_block(1); // a one-token block is causal
        s.push_block(3);
        assert_eq!(prefix_spans(&s, s.len()), Some(vec![(2, 4), (8, 3)]));
        // Trailing pads (collation) keep the layout; the spans are those of the mask's rows.
        assert_eq!(prefix_spans(&s, s.len() + 5), Some(vec![(2, 4), (8, 3)]));
        let m = block_mask(&[&s], s.len(), Device::Cpu).unwrap();
        let row3: Vec<bool> = Vec::try_from(m.get(0).get(0).get(3)).unwrap();
        assert_eq!(row3.iter().filter(|&&b| b).count(), 6, "a span row sees its whole span and the past");
        assert_eq!(prefix_spans(&s, s.len() - 1), None, "shorter than the spec");
        // A pad in the middle is a hole in the prefix of the rows after it.
        let mut hole = AttnSpec::new();
        hole.push_causal(2);
        hole.push_pad(1);
        hole.push_block(3);
        assert_eq!(prefix_spans(&hole, hole.len()), None);
        // Rows that see everything (Show-o text-to-image) are not a prefix either.
        let mut all = AttnSpec::new();
        all.push_causal(1);
        all.push_all(2);
        assert_eq!(prefix_spans(&all, all.len()), None);
        // A horizon inside its own run that is not the run's end.
        let odd = AttnSpec { horizon: vec![1, 4, 3, 4], is_pad: vec![false; 4] };
        assert_eq!(prefix_spans(&odd, 4), None);
        // One sample that is not prefix-shaped sends the whole batch to the mask.
        assert_eq!(prefix_layout(&[&s, &s], 20).map(|l| l.spans.len()), Some(2));
        assert_eq!(prefix_layout(&[&s, &hole], 20), None);
    }

    #[test]
    fn chunk_rows_match_full_rows() {
        // The KV-cache chunk mask (q_offset > 0) is the corresponding slice of the full mask.
        let mut s = AttnSpec::new();
        s.push_causal(3);
        s.push_block(4);
        let full = block_mask(&[&s], 7, Device::Cpu).unwrap();
        let h = Tensor::from_slice(&s.horizon[3..]).view([1, 4]);
        let pad = Tensor::from_slice(&s.is_pad).view([1, 7]);
        let chunk = visibility_mask(&h, &pad, 3).unwrap();
        assert!(chunk.equal(&full.narrow(2, 3, 4)));
        let add = additive_mask(&chunk, Kind::Float).unwrap();
        assert_eq!(add.double_value(&[0, 0, 0, 0]), 0.0);
        assert!(visibility_mask(&h, &pad, 5).is_err());
    }
}
