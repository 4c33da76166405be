//! Where chosen rows of a forward pass put their attention: a diagnostic (docs/STUDY.md, "what
//! the action head attends to"), off unless a caller wraps a forward in [`capture`].
//!
//! SDPA does not return its probabilities, so the probe recomputes them for the probed rows only
//! (`softmax(q kᵀ / √Dh + mask)` in fp32, as SDPA's softmax), from the same q, k and mask the
//! layer passes to SDPA; with a handful of rows (the action queries) that costs next to nothing.
//! The probe is thread-local state rather than an argument threaded through `Phi::forward` and
//! every block, because it is a measurement of the ordinary forward, not a different forward:
//! the model's code path is the one that trains and plans.
//!
//! Legend: B batch, H heads, L query tokens, K key tokens, R probed rows, Dh head dim.

use anyhow::{bail, Result};
use std::cell::RefCell;
use tch::{Kind, Tensor};

struct Probe {
    /// Probed row positions `[B, R]` (int64).
    rows_BR: Tensor,
    /// One `[B, R, K]` tensor per layer: the probabilities averaged over heads.
    layers: Vec<Tensor>,
}

thread_local! {
    static PROBE: RefCell<Option<Probe>> = const { RefCell::new(None) };
}

/// Runs `forward` with the probe on: every attention layer of an uncached forward inside it
/// records the head-averaged attention probabilities of rows `rows_BR` (`[B, R]` positions of
/// each sample). Returns `forward`'s result and one `[B, R, K]` tensor per layer, in order.
pub fn capture<T>(rows_BR: &Tensor, forward: impl FnOnce() -> Result<T>) -> Result<(T, Vec<Tensor>)> {
    if rows_BR.dim() != 2 {
        bail!("attention probe: rows must be [B, R] positions, got {:?}", rows_BR.size());
    }
    let busy = PROBE.with(|p| p.borrow().is_some());
    if busy {
        bail!("attention probe: capture calls do not nest");
    }
    PROBE.with(|p| *p.borrow_mut() = Some(Probe { rows_BR: rows_BR.shallow_clone(), layers: Vec::new() }));
    let out = forward();
    let probe = PROBE.with(|p| p.borrow_mut().take()).expect("set above");
    Ok((out?, probe.layers))
}

/// Whether a [`capture`] is running on this thread.
pub(crate) fn active() -> bool {
    PROBE.with(|p| p.borrow().is_some())
}

/// Called by each attention layer (uncached forwards only) with the tensors it gives SDPA:
/// `q_BHLDh`, `k_BHKDh`, and the additive `mask` `[B|1, 1, L, K]` (None: causal).
pub(crate) fn observe(q_BHLDh: &Tensor, k_BHKDh: &Tensor, mask: Option<&Tensor>) -> Result<()> {
    PROBE.with(|p| -> Result<()> {
        let mut p = p.borrow_mut();
        let Some(probe) = p.as_mut() else { return Ok(()) };
        let (b, h, _, dh) = q_BHLDh.size4()?;
        let k = k_BHKDh.size()[2];
        let rows_BR = probe.rows_BR.f_to_device(q_BHLDh.device())?;
        if rows_BR.size()[0] != b {
            bail!("attention probe: rows for batch {}, the forward has batch {b}", rows_BR.size()[0]);
        }
        let r = rows_BR.size()[1];
        let q_BHRDh = q_BHLDh.f_gather(2, &rows_BR.f_view([b, 1, r, 1])?.f_expand([b, h, r, dh], false)?, false)?;
        let scores = q_BHRDh.f_to_kind(Kind::Float)?.f_matmul(&k_BHKDh.f_to_kind(Kind::Float)?.f_transpose(2, 3)?)? / (dh as f64).sqrt();
        let bias_B1RK = match mask {
            Some(m) => m.f_expand([b, 1, m.size()[2], k], false)?.f_gather(2, &rows_BR.f_view([b, 1, r, 1])?.f_expand([b, 1, r, k], false)?, false)?.f_to_kind(Kind::Float)?,
            None => {
                // Causal: key j is visible from row i when j <= i.
                let keys = Tensor::f_arange(k, (Kind::Int64, q_BHLDh.device()))?.f_view([1, 1, 1, k])?;
                let hidden = keys.f_gt_tensor(&rows_BR.f_view([b, 1, r, 1])?)?;
                Tensor::f_zeros([b, 1, r, k], (Kind::Float, q_BHLDh.device()))?.f_masked_fill(&hidden, f64::NEG_INFINITY)?
            }
        };
        let probs = (scores + bias_B1RK).f_softmax(-1, Kind::Float)?.f_mean_dim([1i64].as_slice(), false, Kind::Float)?;
        probe.layers.push(probs.detach());
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn probed_rows_match_the_full_softmax_and_nothing_is_recorded_outside_capture() {
        tch::manual_seed(2);
        let (b, h, l, dh) = (2, 3, 6, 4);
        let q = Tensor::randn([b, h, l, dh], (Kind::Float, Device::Cpu));
        let k = Tensor::randn([b, h, l, dh], (Kind::Float, Device::Cpu));
        // Sample 0 hides key 5 from every row; sample 1 is plain causal.
        let causal = Tensor::ones([l, l], (Kind::Bool, Device::Cpu)).tril(0);
        let allowed = causal.unsqueeze(0).repeat([b, 1, 1]);
        let _ = allowed.get(0).narrow(1, 5, 1).fill_(0);
        let mask = Tensor::zeros([b, 1, l, l], (Kind::Float, Device::Cpu)).masked_fill(&allowed.logical_not().unsqueeze(1), f64::NEG_INFINITY);
        let full = (q.matmul(&k.transpose(2, 3)) / 2.0 + &mask).softmax(-1, Kind::Float).mean_dim([1i64].as_slice(), false, Kind::Float);
        let rows = Tensor::from_slice(&[5i64, 2, 4, 3]).view([2, 2]);

        observe(&q, &k, Some(&mask)).unwrap();
        let ((), layers) = capture(&rows, || {
            observe(&q, &k, Some(&mask))?;
            observe(&q, &k, None)
        })
        .unwrap();
        assert_eq!(layers.len(), 2, "one entry per observed layer, none from outside the capture");
        let want = Tensor::stack(&[full.get(0).index_select(0, &rows.get(0)), full.get(1).index_select(0, &rows.get(1))], 0);
        assert!(layers[0].allclose(&want, 1e-5, 1e-6, false), "{layers:?} vs {want:?}");
        // The causal reading of the same rows: sample 1's mask was causal, so its rows agree.
        assert!(layers[1].get(1).allclose(&want.get(1), 1e-5, 1e-6, false));
        // Row 5 of sample 0 was masked off key 5 (its own); the causal reading sees it.
        assert_eq!(layers[0].double_value(&[0, 0, 5]), 0.0);
        assert!(layers[1].double_value(&[0, 0, 5]) > 0.0);
        let sums = layers[0].sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
        assert!(sums.allclose(&Tensor::ones([2, 2], (Kind::Float, Device::Cpu)), 1e-5, 1e-6, false));
        assert!(!active());
        assert!(capture(&Tensor::from_slice(&[1i64]), || Ok(())).unwrap_err().to_string().contains("[B, R]"));
    }
}
