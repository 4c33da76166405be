//! The device side of `model.attention = "prefix"` and `"bounded"`: a batch's frame spans
//! ([`crate::sequence::PrefixLayout`], built on the host by collation) turned once per forward
//! into what the kernel reads (every layer reuses it): for `prefix` the index tensors of
//! `runtime::prefix_attention`, grouped by span length; for `bounded` the per-row key bounds of
//! `runtime::bounded_attention`. docs/ATTENTION.md has the methods.
//!
//! Legend: B batch, L tokens, n spans of one length F.

use crate::config::AttentionKernel;
use crate::model::config::PhiConfig;
use crate::runtime::{bounded_attention, prefix_attention};
use crate::sequence::PrefixLayout;
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use tch::{Device, Kind, Tensor};

/// A batch's spans on the device, in the form its attention kernel reads them.
#[derive(Debug)]
pub struct PrefixIndex {
    route: Route,
}

#[derive(Debug)]
enum Route {
    /// `model.attention = "prefix"`: per span length F, int64 `[n, F]` of flattened rows
    /// `b * L + start + r`, and the largest of them.
    Spans { groups: Vec<Tensor>, max_row: i64 },
    /// `model.attention = "bounded"`: int32 `[B, L]`, the exclusive key bound of every row.
    Bounds(Tensor),
}

impl PrefixIndex {
    /// The index of `layout` for a batch of `batch` rows of `len` tokens. Errors when the layout
    /// was collated for another shape.
    pub fn new(layout: &PrefixLayout, batch: i64, len: i64, device: Device) -> Result<Self> {
        if layout.spans.len() as i64 != batch || layout.len as i64 != len {
            bail!("prefix layout of {} samples × {} tokens does not fit a batch of [{batch}, {len}]", layout.spans.len(), layout.len);
        }
        let mut by_len: BTreeMap<usize, Vec<i64>> = BTreeMap::new();
        let mut max_row = -1;
        for (b, spans) in layout.spans.iter().enumerate() {
            for &(start, f) in spans {
                if f < 2 || start + f > layout.len {
                    bail!("prefix layout: sample {b} has span ({start}, {f}), expected length >= 2 ending within {} tokens", layout.len);
                }
                let first = b as i64 * len + start as i64;
                by_len.entry(f).or_default().extend(first..first + f as i64);
                max_row = max_row.max(first + f as i64 - 1);
            }
        }
        let groups = by_len
            .into_iter()
            .map(|(f, rows)| crate::runtime::upload(&Tensor::from_slice(&rows).f_view([-1, f as i64])?, device))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { route: Route::Spans { groups, max_row } })
    }

    /// The per-row key bounds of `layout` for the bounded kernel (same shape checks as [`Self::new`]).
    pub fn bounded(layout: &PrefixLayout, batch: i64, len: i64, device: Device) -> Result<Self> {
        if layout.spans.len() as i64 != batch || layout.len as i64 != len {
            bail!("prefix layout of {} samples × {} tokens does not fit a batch of [{batch}, {len}]", layout.spans.len(), layout.len);
        }
        Ok(Self { route: Route::Bounds(crate::runtime::upload(&bounded_attention::bounds_of(&layout.spans, layout.len)?, device)?) })
    }

    /// The index for `layout` when `cfg` asks for prefix attention and this build can run it for
    /// activations of `kind`; `None` means the mask path.
    pub fn for_model(cfg: &PhiConfig, layout: Option<&PrefixLayout>, batch: i64, len: i64, kind: Kind, device: Device) -> Result<Option<Self>> {
        match (layout, cfg.attention) {
            (Some(l), AttentionKernel::Prefix) if Self::available(cfg, kind, device) => Ok(Some(Self::new(l, batch, len, device)?)),
            (Some(l), AttentionKernel::Bounded) if Self::available(cfg, kind, device) => Ok(Some(Self::bounded(l, batch, len, device)?)),
            _ => Ok(None),
        }
    }

    /// Whether `cfg.attention` names a span kernel that this build runs for `kind` on `device`
    /// (what [`Self::for_model`] needs besides a layout).
    pub fn available(cfg: &PhiConfig, kind: Kind, device: Device) -> bool {
        match cfg.attention {
            AttentionKernel::Prefix => Tensor::f_empty([0], (kind, Device::Cpu)).is_ok_and(|probe| prefix_attention::available(&probe)),
            AttentionKernel::Bounded => bounded_attention::supported(device, kind, cfg.head_dim()),
            AttentionKernel::Mask => false,
        }
    }

    /// Attention of `q`, `k`, `v` `[B, H, L, Dh]` over this layout, with SDPA's default scale.
    pub fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let dh = q.size().last().copied().unwrap_or(1);
        let scale = 1.0 / (dh as f64).sqrt();
        match &self.route {
            Route::Spans { groups, max_row } => prefix_attention::attend(q, k, v, groups, *max_row, scale),
            Route::Bounds(bounds) => bounded_attention::attend(q, k, v, bounds, scale),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::mask::{block_mask, prefix_layout, AttnSpec};

    /// A layout of causal runs (`c`) and frame spans (`s`), e.g. `[('c', 10), ('s', 7)]`.
    fn spec(parts: &[(char, usize)]) -> AttnSpec {
        let mut s = AttnSpec::new();
        for &(kind, n) in parts {
            if kind == 's' {
                s.push_block(n)
            } else {
                s.push_causal(n)
            }
        }
        s
    }

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        (a.to_kind(Kind::Double) - b.to_kind(Kind::Double)).abs().max().double_value(&[])
    }

    /// Output and q, k, v gradients of the masked SDPA and of prefix attention on the same
    /// inputs of `kind`, for the batch `specs` (all of one length), heads 3, head dim 16.
    fn both_paths(specs: &[&AttnSpec], kind: Kind, seed: i64) -> [(Tensor, Tensor); 4] {
        let (b, l) = (specs.len() as i64, specs[0].len() as i64);
        tch::manual_seed(seed);
        let leaf = || Tensor::randn([b, 3, l, 16], (Kind::Float, Device::Cpu)).to_kind(kind).set_requires_grad(true);
        let (q, k, v) = (leaf(), leaf(), leaf());
        let dout = Tensor::randn([b, 3, l, 16], (Kind::Float, Device::Cpu)).to_kind(kind);
        let mask = block_mask(specs, l as usize, Device::Cpu).unwrap();
        let layout = prefix_layout(specs, l as usize).expect("a prefix-shaped layout");
        let index = PrefixIndex::new(&layout, b, l, Device::Cpu).unwrap();
        let run = |prefix: bool| -> Vec<Tensor> {
            let o = if prefix { index.attend(&q, &k, &v).unwrap() } else { Tensor::scaled_dot_product_attention(&q, &k, &v, Some(&mask), 0.0, false, None, false) };
            let g = Tensor::run_backward(&[(&o * &dout).sum(Kind::Float)], &[&q, &k, &v], false, false);
            std::iter::once(o.detach()).chain(g).collect()
        };
        let (want, got) = (run(false), run(true));
        [0, 1, 2, 3].map(|i| (want[i].shallow_clone(), got[i].shallow_clone()))
    }

    #[test]
    fn fp32_output_and_gradients_equal_the_masked_sdpa() {
        // Spans of 7 and 40 with causal text between, a different layout per sample.
        let a = spec(&[('c', 10), ('s', 7), ('c', 5), ('s', 40), ('c', 20), ('s', 7), ('s', 7), ('c', 3), ('s', 40), ('c', 61)]);
        let b = spec(&[('s', 40), ('s', 40), ('c', 17), ('s', 7), ('c', 1), ('s', 7), ('c', 88)]);
        assert_eq!((a.len(), b.len()), (200, 200));
        for (i, (want, got)) in both_paths(&[&a, &b], Kind::Float, 1).iter().enumerate() {
            let scale = want.abs().max().double_value(&[]).max(1.0);
            let err = max_abs(want, got);
            assert!(err <= 1e-5 * scale, "output/dq/dk/dv #{i}: max |Δ| {err:e} (largest value {scale})");
        }
    }

    #[test]
    fn paper_span_lengths_30_and_450_are_exact_in_fp32() {
        let s = spec(&[('c', 5), ('s', 450), ('s', 30), ('c', 3), ('s', 30), ('s', 30), ('c', 12)]);
        for (i, (want, got)) in both_paths(&[&s], Kind::Float, 2).iter().enumerate() {
            let scale = want.abs().max().double_value(&[]).max(1.0);
            assert!(max_abs(want, got) <= 1e-5 * scale, "#{i}: {:e}", max_abs(want, got));
        }
    }

    #[test]
    fn bf16_is_as_close_to_fp32_as_the_masked_sdpa() {
        let a = spec(&[('c', 6), ('s', 30), ('c', 4), ('s', 30), ('s', 7), ('c', 3)]);
        let b = spec(&[('s', 30), ('c', 20), ('s', 30)]);
        let exact = both_paths(&[&a, &b], Kind::Float, 3);
        let half = both_paths(&[&a, &b], Kind::BFloat16, 3);
        for (i, ((reference, _), (mask, prefix))) in exact.iter().zip(&half).enumerate() {
            let (e_mask, e_prefix) = (max_abs(reference, mask), max_abs(reference, prefix));
            // bf16 keeps 8 bits. The prefix path rounds one more time: its two partial outputs
            // are bf16 (what the flash kernels return) before the fp32 merge. Measured on this
            // layout: output within 0.018 of fp64 where the mask is within 0.0098 (max |o| 2.7).
            assert!(e_prefix <= 2.0 * e_mask + 2e-2, "#{i}: prefix {e_prefix:e} vs mask {e_mask:e}");
        }
    }

    #[test]
    fn bad_layouts_are_errors_and_mask_configs_get_no_index() {
        let s = spec(&[('c', 2), ('s', 4)]);
        let layout = prefix_layout(&[&s], 6).unwrap();
        let e = PrefixIndex::new(&layout, 2, 6, Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("1 samples × 6 tokens") && e.contains("[2, 6]"), "{e}");
        let cfg = PhiConfig { attention: AttentionKernel::Mask, ..crate::test_support::tiny_phi_config(50, 32, 4, 64) };
        assert!(PrefixIndex::for_model(&cfg, Some(&layout), 1, 6, Kind::Float, Device::Cpu).unwrap().is_none(), "attention = mask");
        // The default is bounded, which the CPU runs as the mask.
        let default = crate::test_support::tiny_phi_config(50, 32, 4, 64);
        assert_eq!(default.attention, AttentionKernel::Bounded);
        assert!(PrefixIndex::for_model(&default, Some(&layout), 1, 6, Kind::BFloat16, Device::Cpu).unwrap().is_none(), "the default on the CPU: the mask");
        let prefix = PhiConfig { attention: AttentionKernel::Prefix, ..cfg };
        let got = PrefixIndex::for_model(&prefix, Some(&layout), 1, 6, Kind::Float, Device::Cpu).unwrap();
        assert_eq!(got.is_some(), prefix_attention::compiled());
        assert!(PrefixIndex::for_model(&prefix, None, 1, 6, Kind::Float, Device::Cpu).unwrap().is_none(), "no layout: the mask");
        let bounded = PhiConfig { attention: AttentionKernel::Bounded, ..prefix.clone() };
        assert!(PrefixIndex::for_model(&bounded, Some(&layout), 1, 6, Kind::BFloat16, Device::Cpu).unwrap().is_none(), "bounded on the CPU: the mask");
        let q = Tensor::zeros([1, 1, 6, 4], (Kind::Float, Device::Cpu));
        let far = PrefixIndex { route: Route::Spans { groups: vec![], max_row: 6 } };
        assert!(far.attend(&q, &q, &q).unwrap_err().to_string().contains("span row 6 lies outside the 6 rows"));
    }
}
