//! Cross-entropy pieces shared by the losses.
//!
//! Legend: B batch, L tokens, V vocab, N = B·L.

use crate::runtime::cross_entropy;
use crate::sequence::IGNORE_INDEX;
use anyhow::{bail, Result};
use tch::{Kind, Reduction, Tensor};

/// Per-token cross-entropy in fp32: `logits_BLV` vs aligned `labels_BL` → `[B, L]`, 0 where ignored.
pub fn per_token_ce(logits_BLV: &Tensor, labels_BL: &Tensor) -> Result<Tensor> {
    let (ls, ts) = (logits_BLV.size(), labels_BL.size());
    if ls.len() != 3 || ts.len() != 2 || ls[..2] != ts[..] {
        bail!("cross-entropy: logits must be [B, L, V] and labels [B, L], got {ls:?} and {ts:?}");
    }
    let ce_N = per_row_ce(&logits_BLV.f_reshape([-1, ls[2]])?, &labels_BL.f_reshape([-1])?)?;
    Ok(ce_N.f_view([ts[0], ts[1]])?)
}

/// Per-row cross-entropy in fp32: `logits_NV` vs `labels_N` → `[N]`, 0 where ignored. The
/// softmax statistics are fp32 whatever the logits' dtype (bf16 log-probabilities near −11, a
/// typical value over 66690 ids, are rounded to steps of 0.06). bf16 logits on CUDA take the
/// fused kernels ([`cross_entropy`]) unless `PWM_FUSED_CE=0`; elsewhere libtorch's ops on an
/// fp32 copy.
pub fn per_row_ce(logits_NV: &Tensor, labels_N: &Tensor) -> Result<Tensor> {
    if cross_entropy::supported(logits_NV, labels_N) {
        return cross_entropy::cross_entropy_rows(logits_NV, labels_N, IGNORE_INDEX);
    }
    let logits_NV = logits_NV.f_to_kind(Kind::Float)?;
    let labels_N = labels_N.f_to_kind(Kind::Int64)?;
    Ok(logits_NV.f_cross_entropy_loss(&labels_N, None::<Tensor>, Reduction::None, IGNORE_INDEX, 0.0)?)
}

/// Supervised positions of `labels_BL` as fp32 0/1.
pub fn supervised(labels_BL: &Tensor) -> Result<Tensor> {
    Ok(labels_BL.f_ne(IGNORE_INDEX)?.f_to_kind(Kind::Float)?)
}

/// Next-token CE of the text tasks with Hugging Face labels (label = token's own id): the output
/// at i is compared with the label at i + 1; mean over supervised positions (0 when there are none).
pub fn shifted_cross_entropy(logits_BLV: &Tensor, labels_BL: &Tensor) -> Result<Tensor> {
    let l = logits_BLV.size().get(1).copied().unwrap_or(0);
    if l < 2 {
        bail!("shifted cross-entropy needs sequences of at least 2 tokens, got logits {:?}", logits_BLV.size());
    }
    let logits = logits_BLV.f_narrow(1, 0, l - 1)?;
    let labels = labels_BL.f_narrow(1, 1, l - 1)?;
    let ce = per_token_ce(&logits, &labels)?;
    let count = supervised(&labels)?.f_sum(Kind::Float)?.f_clamp_min(1.0)?;
    Ok(ce.f_sum(Kind::Float)?.f_div(&count)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn shifted_matches_manual_and_ignores() {
        let logits = Tensor::randn([2, 4, 7], (Kind::Float, Device::Cpu));
        let labels = Tensor::from_slice(&[0i64, 3, IGNORE_INDEX, 6, 1, 2, 5, IGNORE_INDEX]).view([2, 4]);
        let got = shifted_cross_entropy(&logits, &labels).unwrap().double_value(&[]);
        // Supervised pairs: (b0: out0->3, out2->6), (b1: out0->2, out1->5).
        let lp = logits.log_softmax(-1, Kind::Float);
        let pick = |b: i64, i: i64, c: i64| -lp.double_value(&[b, i, c]);
        let want = (pick(0, 0, 3) + pick(0, 2, 6) + pick(1, 0, 2) + pick(1, 1, 5)) / 4.0;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        let none = Tensor::full([2, 4], IGNORE_INDEX, (Kind::Int64, Device::Cpu));
        assert_eq!(shifted_cross_entropy(&logits, &none).unwrap().double_value(&[]), 0.0);
        // bf16 logits are upcast: result is fp32.
        let b = shifted_cross_entropy(&logits.to_kind(Kind::BFloat16), &labels).unwrap();
        assert_eq!(b.kind(), Kind::Float);
        assert!((b.double_value(&[]) - want).abs() < 0.05);
    }
}
