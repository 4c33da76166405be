//! The training losses evaluated at the supervised rows only.
//!
//! The dense losses ([`shifted_cross_entropy`], [`dynamic_focal_loss`]) take `[B, L, V]` logits,
//! most of whose rows carry no label: about 330 of the 1621 positions of a planning sample, the
//! frame codes of a video sample. At the paper's vocabulary (66690) those logits and their fp32
//! copies are gigabytes written and read several times per step. The functions here gather the
//! final-LayerNorm hidden states of the rows listed at collate time ([`SupervisedRows`]: no
//! device sync), apply `lm_head` to those rows and score them. Value and gradients equal the
//! dense losses' (same normalisation, same weights) up to fp32 round-off.
//!
//! The projection and the CE run in chunks of at most [`CHUNK_ROWS`] rows, so the
//! parameter-dtype logits and their fp32 upcast exist for one chunk at a time (forward and
//! backward). The fp32 log-softmax that autograd keeps for the backward totals `[N, V]` whatever
//! the chunking.
//!
//! [`shifted_cross_entropy`]: crate::loss::shifted_cross_entropy
//! [`dynamic_focal_loss`]: crate::loss::dynamic_focal_loss
//!
//! Legend: B batch, L tokens, D hidden, V vocab, N supervised rows, C rows of one chunk.

use crate::loss::ce::per_row_ce;
use crate::loss::dfl::{dfl_weights, DflConfig, DflNormalization};
use crate::sequence::SupervisedRows;
use anyhow::{bail, Result};
use tch::{Kind, Tensor};

/// Most rows projected to the vocabulary at once: 1024 × 66690 fp32 logits are 270 MB, while
/// a GEMM of 1024 rows still keeps the GPU busy.
pub const CHUNK_ROWS: i64 = 1024;

/// The next-token CE of the text tasks ([`crate::loss::shifted_cross_entropy`]) from hidden
/// states `h_BLD` and the batch's text rows: mean over the supervised rows (0 when none).
pub fn shifted_cross_entropy_at(h_BLD: &Tensor, lm_head: impl Fn(&Tensor) -> Result<Tensor>, rows: &SupervisedRows) -> Result<Tensor> {
    let total = weighted_ce_sum(h_BLD, &lm_head, rows, None, CHUNK_ROWS)?;
    Ok(total.f_div_scalar(rows.len().max(1) as f64)?)
}

/// The Dynamic Focal Loss ([`crate::loss::dynamic_focal_loss`]) from hidden states `h_BLD` and
/// the batch's frame rows, divided as `cfg.normalization` says.
pub fn dynamic_focal_loss_at(h_BLD: &Tensor, lm_head: impl Fn(&Tensor) -> Result<Tensor>, rows: &SupervisedRows, cfg: &DflConfig) -> Result<Tensor> {
    let mut w_N = dfl_weights(&rows.unchanged_N, cfg)?;
    if cfg.normalization == DflNormalization::PerFrame {
        // Eq. 3 scores a frame's codes only: its start / end rows get weight 0.
        w_N = w_N.f_mul(&rows.code_N.f_to_kind(Kind::Float)?)?;
    }
    let total = weighted_ce_sum(h_BLD, &lm_head, rows, Some(&w_N), CHUNK_ROWS)?;
    let count = match cfg.normalization {
        DflNormalization::PerFrame => rows.frames,
        DflNormalization::SupervisedPositions => rows.len(),
        // The dense loss divides by every position of the label tensor, ignored ones included.
        DflNormalization::AllPositions => rows.positions,
    };
    Ok(total.f_div_scalar(count.max(1) as f64)?)
}

/// Σ w · CE(lm_head(h at each row), label) over `rows`, `chunk_rows` rows at a time (an fp32
/// scalar on `h_BLD`'s graph, 0 without rows).
fn weighted_ce_sum(h_BLD: &Tensor, lm_head: &dyn Fn(&Tensor) -> Result<Tensor>, rows: &SupervisedRows, w_N: Option<&Tensor>, chunk_rows: i64) -> Result<Tensor> {
    let s = h_BLD.size();
    if s.len() != 3 {
        bail!("supervised-row loss: hidden states must be [B, L, D], got {s:?}");
    }
    let h_ND = h_BLD.f_reshape([-1, s[2]])?.f_index_select(0, &rows.rows_N)?;
    let n = rows.len();
    // One (possibly empty) chunk at least, so that the result always hangs on the graph.
    let starts: Vec<i64> = if n == 0 { vec![0] } else { (0..n).step_by(chunk_rows.max(1) as usize).collect() };
    let mut total: Option<Tensor> = None;
    for start in starts {
        let c = chunk_rows.min(n - start);
        let ce_C = per_row_ce(&lm_head(&h_ND.f_narrow(0, start, c)?)?, &rows.labels_N.f_narrow(0, start, c)?)?;
        let ce_C = match w_N {
            Some(w) => ce_C.f_mul(&w.f_narrow(0, start, c)?)?,
            None => ce_C,
        };
        let part = ce_C.f_sum(Kind::Float)?;
        total = Some(match total {
            Some(t) => t.f_add(&part)?,
            None => part,
        });
    }
    Ok(total.expect("at least one chunk"))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::loss::{dynamic_focal_loss, shifted_cross_entropy};
    use crate::model::Phi;
    use crate::sequence::{collate, Batch, SampleBuilder};
    use crate::vocab::{VocabConfig, VocabLayout, NUM_NAMED_SPECIALS};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use tch::{nn::VarStore, Device};

    fn layout() -> VocabLayout {
        let cfg = VocabConfig { text_vocab_size: 24, sot_eot_id: 23, num_specials: NUM_NAMED_SPECIALS, context_codebook_size: 8, dynamic_codebook_size: 6, showo_compat_ids: false };
        VocabLayout::new(&cfg).unwrap()
    }

    /// A batch of three samples of different lengths (so the batch is padded): a text span with
    /// some supervised tokens, then linked dynamic frames of a small codebook (many unchanged
    /// codes), then more text.
    fn batch(layout: &VocabLayout) -> Batch {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let samples: Vec<_> = (0..3)
            .map(|s| {
                let mut b = SampleBuilder::new(layout);
                for _ in 0..4 + s {
                    let t = rng.gen_range(0..layout.text_vocab_size() - 1);
                    b.push_causal(&[t], rng.gen_bool(0.6));
                }
                let mut frames = Vec::new();
                let mut codes: Vec<u32> = (0..3).map(|_| rng.gen_range(0..layout.dynamic_codebook_size())).collect();
                for _ in 0..3 + s {
                    frames.push(b.push_dynamic_frame(&codes).unwrap());
                    codes = codes.iter().map(|&c| if rng.gen_bool(0.5) { c } else { rng.gen_range(0..layout.dynamic_codebook_size()) }).collect();
                }
                for w in frames.windows(2) {
                    b.link_frames(w[0].clone(), w[1].clone()).unwrap();
                }
                b.push_causal(&[1, 2, 3], true);
                b.finish()
            })
            .collect();
        collate(&samples, layout, None, Device::Cpu).unwrap()
    }

    fn model(layout: &VocabLayout) -> (VarStore, Phi) {
        crate::test_support::seeded_phi(&crate::test_support::tiny_phi_config(layout.total() as i64, 16, 2, 128), 11, 0.5)
    }

    /// The loss value and every parameter's gradient, by name.
    pub(crate) fn value_and_grads(vs: &VarStore, loss: impl FnOnce() -> Tensor) -> (f64, Vec<(String, Tensor)>) {
        for (_, mut t) in vs.variables() {
            t.zero_grad();
        }
        let l = loss();
        l.backward();
        let mut grads: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(n, t)| (n, t.grad().copy())).collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        (l.double_value(&[]), grads)
    }

    /// Asserts equal loss values (1e-5 relative) and gradients (1e-4 of each tensor's largest).
    pub(crate) fn assert_same(what: &str, dense: (f64, Vec<(String, Tensor)>), sparse: (f64, Vec<(String, Tensor)>)) {
        assert!((dense.0 - sparse.0).abs() <= 1e-5 * dense.0.abs().max(1.0), "{what}: loss {} (dense) vs {} (sparse)", dense.0, sparse.0);
        for ((name, gd), (_, gs)) in dense.1.iter().zip(&sparse.1) {
            let scale = gd.abs().max().double_value(&[]).max(1e-6);
            let diff = (gd - gs).abs().max().double_value(&[]);
            assert!(diff <= 1e-4 * scale, "{what}: gradient of {name} differs by {diff} (max |g| {scale})");
        }
        assert!(dense.1.iter().any(|(_, g)| g.abs().max().double_value(&[]) > 0.0), "{what}: no gradient at all");
    }

    #[test]
    fn sparse_losses_equal_the_dense_ones_in_value_and_gradients() {
        let l = layout();
        let (vs, phi) = model(&l);
        let b = batch(&l);
        assert!(b.lengths.iter().any(|&n| n < b.ids_BL.size()[1] as usize), "the batch must be padded");
        assert!(b.text_rows.len() > 3 && b.frame_rows.len() > 10);
        let h = || phi.forward_embeds(&phi.embed(&b.ids_BL).unwrap(), Some(&b.mask_B1LL), None, None).unwrap();
        let logits = || phi.lm_head(&h()).unwrap();
        let head = |x: &Tensor| phi.lm_head(x);

        let dense = value_and_grads(&vs, || shifted_cross_entropy(&logits(), &b.text_labels_BL).unwrap());
        let sparse = value_and_grads(&vs, || shifted_cross_entropy_at(&h(), head, &b.text_rows).unwrap());
        assert_same("shifted CE", dense, sparse);

        assert_eq!(b.frame_rows.frames, (3 - 1) + (4 - 1) + (5 - 1), "linked frames of the three samples");
        for normalization in [DflNormalization::PerFrame, DflNormalization::SupervisedPositions, DflNormalization::AllPositions] {
            let cfg = DflConfig { alpha_changed: 1.3, beta_static: 0.4, normalization };
            let dense = value_and_grads(&vs, || dynamic_focal_loss(&logits(), &b.frame_labels_BL, &b.unchanged_BL, &b.frame_code_BL, &cfg).unwrap());
            let sparse = value_and_grads(&vs, || dynamic_focal_loss_at(&h(), head, &b.frame_rows, &cfg).unwrap());
            assert_same(&format!("DFL {normalization:?}"), dense, sparse);
        }
    }

    #[test]
    fn chunking_changes_nothing_and_empty_rows_give_zero() {
        let l = layout();
        let (vs, phi) = model(&l);
        let b = batch(&l);
        let h = || phi.forward_embeds(&phi.embed(&b.ids_BL).unwrap(), Some(&b.mask_B1LL), None, None).unwrap();
        let head = |x: &Tensor| phi.lm_head(x);
        let w_N = dfl_weights(&b.frame_rows.unchanged_N, &DflConfig::default()).unwrap();
        let sum = |chunk: i64| value_and_grads(&vs, || weighted_ce_sum(&h(), &head, &b.frame_rows, Some(&w_N), chunk).unwrap());
        assert!(b.frame_rows.len() % 4 != 0, "a ragged last chunk");
        assert_same("chunks of 4 rows", sum(CHUNK_ROWS), sum(4));

        let none = collate(&[crate::sequence::build_text_sample(&l, &[]).unwrap()], &l, Some(4), Device::Cpu).unwrap();
        assert!(none.frame_rows.is_empty());
        let hn = phi.forward_embeds(&phi.embed(&none.ids_BL).unwrap(), None, None, None).unwrap();
        let cfg = DflConfig { normalization: DflNormalization::AllPositions, ..DflConfig::default() };
        let zero = dynamic_focal_loss_at(&hn, head, &none.frame_rows, &cfg).unwrap();
        assert_eq!((zero.double_value(&[]), zero.kind()), (0.0, Kind::Float));
        zero.backward(); // hangs on the graph: a batch without labels still backpropagates
    }
}
