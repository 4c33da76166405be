//! Growing the vocabulary of a pretrained checkpoint to the PWM layout (docs/MODEL.md §2).
//!
//! PWM appends the dynamic-code rows to Show-o's embedding and lm_head (weight and bias) and
//! initialises them by copying Show-o's image-code rows 50305..58496 — in general, the context-code
//! rows of the [`VocabLayout`], in order (cycling if more rows are appended than there are context
//! codes). The copy gives the new codes a sensible starting point in the same embedding region as
//! the image codes instead of random rows.

use crate::vocab::VocabLayout;
use anyhow::{bail, Result};
use tch::{Kind, Tensor};

/// HF names of the tensors whose first dimension is the vocabulary.
pub const VOCAB_TENSORS: [&str; 3] = ["model.embed_tokens.weight", "lm_head.weight", "lm_head.bias"];

/// Extends `t` (rows = old vocab) to `new_rows` rows, appended rows copied from the context-code
/// rows of `layout`. `name` is only used in error messages.
pub fn extend_vocab_rows(t: &Tensor, new_rows: i64, layout: &VocabLayout, name: &str) -> Result<Tensor> {
    let old_rows = t.size()[0];
    if new_rows < old_rows {
        bail!("{name}: cannot shrink the vocabulary from {old_rows} to {new_rows} rows");
    }
    if new_rows == old_rows {
        return Ok(t.shallow_clone());
    }
    let ctx = layout.context_range();
    if (ctx.end as i64) > old_rows {
        bail!(
            "{name}: has {old_rows} rows but the context-code rows {}..{} to copy from need at least {} (vocab layout {:?})",
            ctx.start, ctx.end, ctx.end, layout
        );
    }
    let n_new = new_rows - old_rows;
    let idx = Tensor::f_arange(n_new, (Kind::Int64, t.device()))?
        .f_remainder(ctx.end as i64 - ctx.start as i64)?
        .f_add_scalar(ctx.start as i64)?;
    let appended = t.f_index_select(0, &idx)?;
    Ok(Tensor::f_cat(&[t, &appended], 0)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vocab::VocabConfig;

    #[test]
    fn appended_rows_copy_context_rows() {
        let cfg = VocabConfig { text_vocab_size: 5, sot_eot_id: 4, num_specials: 9, context_codebook_size: 3, dynamic_codebook_size: 4, showo_compat_ids: false };
        let v = VocabLayout::new(&cfg).unwrap(); // context 15..18, mask 18, total 23
        let base = v.base_total() as i64;
        assert_eq!(base, 19);
        let t = Tensor::arange(base, (Kind::Float, tch::Device::Cpu)).view([base, 1]).repeat([1, 2]);
        let r = extend_vocab_rows(&t, v.total() as i64, &v, "embed").unwrap();
        assert_eq!(r.size(), vec![23, 2]);
        let col: Vec<f32> = Vec::try_from(r.select(1, 0)).unwrap();
        assert_eq!(&col[19..], &[15.0, 16.0, 17.0, 15.0]);
        assert_eq!(&col[..19], (0..19).map(|x| x as f32).collect::<Vec<_>>().as_slice());
        // 1-D (bias) works the same; too few rows is a clear error.
        let b = extend_vocab_rows(&Tensor::arange(base, (Kind::Float, tch::Device::Cpu)), 23, &v, "lm_head.bias").unwrap();
        assert_eq!(b.size(), vec![23]);
        let e = extend_vocab_rows(&t.narrow(0, 0, 10), 23, &v, "lm_head.weight").unwrap_err().to_string();
        assert!(e.contains("lm_head.weight") && e.contains("context-code rows"), "{e}");
    }

    #[test]
    fn paper_rows() {
        // Paper scale: 58498 -> 66690, row 58498 + d copies 50305 + d. Checked on indices only.
        let v = VocabLayout::paper();
        let t = Tensor::arange(v.base_total() as i64, (Kind::Int64, tch::Device::Cpu));
        let r = extend_vocab_rows(&t, v.total() as i64, &v, "bias").unwrap();
        assert_eq!(r.int64_value(&[58498]), 50305);
        assert_eq!(r.int64_value(&[66689]), 58496);
        assert_eq!(r.size(), vec![66690]);
    }
}
