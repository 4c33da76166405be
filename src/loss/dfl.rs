//! Dynamic Focal Loss (docs/MODEL.md §4): per-token cross-entropy of the next-frame predictions,
//! weighted by `beta_static` where the label equals the input token at that position (the code
//! did not change since the previous frame) and by `alpha_changed` otherwise. Down-weighting the
//! static background makes the model spend its capacity on what moves.
//!
//! The paper's Eq. 3 is a sum over the L' codes of one frame; the batch loss is its mean over
//! the supervised frames ([`DflNormalization::PerFrame`], the default), and a frame's start / end
//! tokens carry no loss there. The two older normalisations (a mean over supervised positions,
//! delimiters weighted like codes) stay as options (docs/PAPER-READINGS.md).
//!
//! Legend: B batch, L tokens, V vocab.

use crate::loss::ce::{per_token_ce, supervised};
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// What the weighted sum is divided by.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum DflNormalization {
    /// Eq. 3 of the paper: Σ over each frame's codes of ω · CE, averaged over the supervised
    /// frames; start / end tokens are not scored.
    PerFrame,
    /// Count of supervised positions (labels ≠ −100): with α = β = 1 this is plain mean CE.
    SupervisedPositions,
    /// Count of all positions, ignored ones included (what the public PWM code does).
    AllPositions,
}

/// DFL weights (TOML section `[loss.dfl]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DflConfig {
    /// α: weight of tokens that changed since the previous frame (1.0).
    pub alpha_changed: f64,
    /// β: weight of tokens equal to the previous frame's (0.4; paper ablation 0.1 … 2.0).
    pub beta_static: f64,
    /// Normalisation of the weighted sum (`per_frame`, `supervised_positions` or `all_positions`).
    pub normalization: DflNormalization,
}

impl Default for DflConfig {
    fn default() -> Self {
        Self { alpha_changed: 1.0, beta_static: 0.4, normalization: DflNormalization::PerFrame }
    }
}

/// DFL of `logits_BLV` against aligned next-frame `labels_BL` (−100 = ignore), with
/// `unchanged_BL` (bool) marking labels equal to the input token and `code_BL` (bool) the labels
/// that are frame codes (not start / end tokens). Returns an fp32 scalar.
pub fn dynamic_focal_loss(logits_BLV: &Tensor, labels_BL: &Tensor, unchanged_BL: &Tensor, code_BL: &Tensor, cfg: &DflConfig) -> Result<Tensor> {
    if unchanged_BL.size() != labels_BL.size() || code_BL.size() != labels_BL.size() {
        bail!("DFL: unchanged flags {:?}, code flags {:?} and labels {:?} differ in shape", unchanged_BL.size(), code_BL.size(), labels_BL.size());
    }
    let ce_BL = per_token_ce(logits_BLV, labels_BL)?;
    let sup_BL = supervised(labels_BL)?;
    let dev = ce_BL.device();
    let scored_BL = match cfg.normalization {
        DflNormalization::PerFrame => code_BL.f_to_kind(Kind::Float)?,
        _ => sup_BL.shallow_clone(),
    };
    let w_BL = dfl_weights(unchanged_BL, cfg)?.f_mul(&scored_BL)?;
    let total = ce_BL.f_mul(&w_BL)?.f_sum(Kind::Float)?;
    let count = match cfg.normalization {
        // Every supervised frame holds one start and one end label besides its codes.
        DflNormalization::PerFrame => (sup_BL.f_sum(Kind::Float)? - scored_BL.f_sum(Kind::Float)?).f_div_scalar(2.0)?.f_clamp_min(1.0)?,
        DflNormalization::SupervisedPositions => sup_BL.f_sum(Kind::Float)?.f_clamp_min(1.0)?,
        DflNormalization::AllPositions => Tensor::f_scalar_tensor(labels_BL.numel().max(1) as f64, (Kind::Float, dev))?,
    };
    Ok(total.f_div(&count)?)
}

/// The per-position weights (fp32, shaped like the bool `unchanged`): β where the label equals
/// the input token, α elsewhere.
pub fn dfl_weights(unchanged: &Tensor, cfg: &DflConfig) -> Result<Tensor> {
    let dev = unchanged.device();
    let beta = Tensor::f_scalar_tensor(cfg.beta_static, (Kind::Float, dev))?;
    let alpha = Tensor::f_scalar_tensor(cfg.alpha_changed, (Kind::Float, dev))?;
    Ok(beta.f_where_self(&unchanged.f_to_kind(Kind::Bool)?, &alpha)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::ce::per_token_ce;
    use crate::sequence::IGNORE_INDEX;
    use tch::Device;

    fn case() -> (Tensor, Tensor, Tensor) {
        tch::manual_seed(3);
        let logits = Tensor::randn([2, 3, 5], (Kind::Float, Device::Cpu));
        let labels = Tensor::from_slice(&[1i64, 4, IGNORE_INDEX, 0, 2, 2]).view([2, 3]);
        let unchanged = Tensor::from_slice(&[true, false, false, false, true, true]).view([2, 3]);
        (logits, labels, unchanged)
    }

    /// Every supervised label a code (the older normalisations do not look at it).
    fn all_codes(labels: &Tensor) -> Tensor {
        labels.ne(IGNORE_INDEX)
    }

    fn mean_cfg(alpha: f64, beta: f64) -> DflConfig {
        DflConfig { alpha_changed: alpha, beta_static: beta, normalization: DflNormalization::SupervisedPositions }
    }

    #[test]
    fn equal_weights_give_plain_ce() {
        let (logits, labels, unchanged) = case();
        let plain = logits.view([-1, 5]).cross_entropy_for_logits(&labels.view([-1])).double_value(&[]);
        let code = all_codes(&labels);
        let got = dynamic_focal_loss(&logits, &labels, &unchanged, &code, &mean_cfg(1.0, 1.0)).unwrap().double_value(&[]);
        assert!((got - plain).abs() < 1e-6, "{got} vs {plain}");
        let got = dynamic_focal_loss(&logits, &labels, &unchanged, &code, &mean_cfg(0.7, 0.7)).unwrap().double_value(&[]);
        assert!((got - 0.7 * plain).abs() < 1e-6);
    }

    #[test]
    fn unchanged_tokens_get_beta_and_hand_computed_value() {
        let (logits, labels, unchanged) = case();
        let ce = per_token_ce(&logits, &labels).unwrap();
        let c = |b: i64, i: i64| ce.double_value(&[b, i]);
        let cfg = mean_cfg(1.0, 0.4);
        let code = all_codes(&labels);
        // Supervised: (0,0) unchanged, (0,1) changed, (1,0) changed, (1,1) unchanged, (1,2) unchanged.
        let sum = 0.4 * c(0, 0) + c(0, 1) + c(1, 0) + 0.4 * c(1, 1) + 0.4 * c(1, 2);
        let got = dynamic_focal_loss(&logits, &labels, &unchanged, &code, &cfg).unwrap().double_value(&[]);
        assert!((got - sum / 5.0).abs() < 1e-6, "{got} vs {}", sum / 5.0);
        let all = DflConfig { normalization: DflNormalization::AllPositions, ..cfg };
        let got = dynamic_focal_loss(&logits, &labels, &unchanged, &code, &all).unwrap().double_value(&[]);
        assert!((got - sum / 6.0).abs() < 1e-6, "public-code normalisation counts the ignored position");
        // Hand-computed CE on a tiny case: uniform logits over 4 classes give ln 4 per token.
        let u = Tensor::zeros([1, 2, 4], (Kind::Float, Device::Cpu));
        let lab = Tensor::from_slice(&[1i64, 2]).view([1, 2]);
        let unc = Tensor::from_slice(&[true, false]).view([1, 2]);
        let got = dynamic_focal_loss(&u, &lab, &unc, &all_codes(&lab), &cfg).unwrap().double_value(&[]);
        assert!((got - (0.4 + 1.0) * 4f64.ln() / 2.0).abs() < 1e-6);
    }

    #[test]
    fn eq3_sums_each_frames_codes_and_skips_its_delimiters() {
        // Two frames in one sample, labels [start, code, code, end] each; uniform logits over 4
        // classes give ln 4 per scored token. Frame 1: one changed code (α) and one static (β);
        // frame 2: two changed codes. Eq. 3 per frame: (1 + 0.4)·ln 4 and 2·ln 4; their mean:
        // 1.7·ln 4. Delimiters (marked unchanged, as a copied start token is) add nothing.
        let u = Tensor::zeros([1, 8, 4], (Kind::Float, Device::Cpu));
        let lab = Tensor::from_slice(&[0i64, 1, 2, 3, 0, 1, 2, 3]).view([1, 8]);
        let unc = Tensor::from_slice(&[true, false, true, true, true, false, false, true]).view([1, 8]);
        let code = Tensor::from_slice(&[false, true, true, false, false, true, true, false]).view([1, 8]);
        let got = dynamic_focal_loss(&u, &lab, &unc, &code, &DflConfig::default()).unwrap().double_value(&[]);
        assert!((got - 1.7 * 4f64.ln()).abs() < 1e-6, "{got} vs {}", 1.7 * 4f64.ln());
        // The per-position mean weights the delimiters as static codes: (0.4·4 + 1.4 + 2)·ln 4 / 8.
        let mean = dynamic_focal_loss(&u, &lab, &unc, &code, &mean_cfg(1.0, 0.4)).unwrap().double_value(&[]);
        assert!((mean - 5.0 * 4f64.ln() / 8.0).abs() < 1e-6, "{mean}");
        assert!(dynamic_focal_loss(&u, &lab, &unc, &code.view([2, 4]), &DflConfig::default()).is_err());
    }

    #[test]
    fn config_parses_from_toml() {
        let c: DflConfig = toml::from_str("beta_static = 0.1\nnormalization = \"all_positions\"").unwrap();
        assert_eq!((c.alpha_changed, c.beta_static, c.normalization), (1.0, 0.1, DflNormalization::AllPositions));
        let c: DflConfig = toml::from_str("normalization = \"per_frame\"").unwrap();
        assert_eq!(c, DflConfig::default(), "Eq. 3 is the default");
        assert!(toml::from_str::<DflConfig>("gamma = 1").is_err());
    }
}
