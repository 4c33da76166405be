//! Losses of the tokenizer's VQ-GAN schedule (docs/MODEL.md §5, "Training"), as plain functions.
//!
//! Generator (Q_l) loss = `l1_weight · L1_w + perceptual_weight · LPIPS + adversarial_weight ·
//! a(step) · (−mean D(x̂)) + commit + entropy`, where
//! - `L1_w = Σ_f w_f · mean|x_f − x̂_f| / Σ_f w_f` is the L1 of each future frame weighted by its
//!   distance from the context, `w_f = 1 + γ · d_f / horizon` (d_f in frames, γ =
//!   `l1_distance_gamma`, horizon = `l1_distance_horizon`). Normalising by Σ w keeps the term on
//!   the scale of a plain L1 whatever γ, so γ changes only the emphasis on far frames.
//! - `a(step)` is 0 before `disc_start_step` and 1 from it on (VQ-GAN's delayed start); the
//!   discriminator is not even run before then. No adaptive weight (the paper states × 1.0).
//! - commit and entropy are the LFQ losses with their 0.1 multipliers already applied.
//!
//! Discriminator loss (hinge) = `0.5 · (mean relu(1 − D(x)) + mean relu(1 + D(sg(x̂))))`.
//! Callers: the generator's backward also leaves gradients in the discriminator's variables;
//! zero them before the discriminator's own backward (it has its own VarStore and optimiser).
//!
//! Shape legend: B future frames, C channels, H/W pixels.
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::discriminator::{DiscriminatorConfig, PatchDiscriminator};
use super::lfq::LfqOutput;
use super::perceptual::Lpips;

/// Which perceptual loss to use; `none` must be chosen explicitly.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PerceptualKind {
    /// LPIPS v0.1 with a VGG16 trunk, weights from `perceptual_weights` (the paper's choice).
    LpipsVgg16,
    /// No perceptual term.
    None,
}

/// Weights and switches of the tokenizer losses.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// Weight of the distance-weighted L1 reconstruction term (1.0).
    pub l1_weight: f64,
    /// γ of the frame weight `1 + γ · d / horizon` (1.0: the farthest frame counts double).
    pub l1_distance_gamma: f64,
    /// Distance (in frames) at which the weight reaches `1 + γ` (8, the future frames per sample).
    pub l1_distance_horizon: f64,
    /// Perceptual loss kind: `"lpips_vgg16"` (default, needs `perceptual_weights`) or `"none"`.
    pub perceptual: PerceptualKind,
    /// Local safetensors file of the LPIPS-VGG16 weights (see `perceptual.rs` for the layout).
    pub perceptual_weights: Option<PathBuf>,
    /// VGG16 stage widths (64, 128, 256, 512, 512); smaller only for tests.
    pub perceptual_widths: Vec<i64>,
    /// Weight of the perceptual term (2.0).
    pub perceptual_weight: f64,
    /// Weight of the adversarial term once active (1.0).
    pub adversarial_weight: f64,
    /// First step at which the discriminator and the adversarial term are active (not given by
    /// the paper; 20000 here).
    pub disc_start_step: u64,
    /// PatchGAN sizes.
    pub discriminator: DiscriminatorConfig,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            l1_weight: 1.0,
            l1_distance_gamma: 1.0,
            l1_distance_horizon: 8.0,
            perceptual: PerceptualKind::LpipsVgg16,
            perceptual_weights: None,
            perceptual_widths: vec![64, 128, 256, 512, 512],
            perceptual_weight: 2.0,
            adversarial_weight: 1.0,
            disc_start_step: 20_000,
            discriminator: DiscriminatorConfig::default(),
        }
    }
}

impl LossConfig {
    /// Whether the discriminator trains and the adversarial term counts at `step`.
    pub fn adversarial_active(&self, step: u64) -> bool {
        self.adversarial_weight > 0.0 && step >= self.disc_start_step
    }
}

/// The terms of one generator loss; all fp32 scalars, `total` is the one to backward.
#[derive(Debug)]
pub struct LossTerms {
    /// Weighted sum of everything below.
    pub total: Tensor,
    /// Distance-weighted L1 (unweighted by `l1_weight`).
    pub l1: Tensor,
    /// Mean LPIPS (0 when `perceptual = "none"`).
    pub perceptual: Tensor,
    /// `−mean D(x̂)` (0 before the discriminator starts).
    pub adversarial: Tensor,
    /// LFQ commitment loss.
    pub commit: Tensor,
    /// LFQ entropy loss.
    pub entropy: Tensor,
}

/// The terms of one discriminator loss.
#[derive(Debug)]
pub struct DiscLossTerms {
    /// Hinge loss to backward into the discriminator.
    pub loss: Tensor,
    /// Mean logit on real frames (for logging).
    pub logits_real: Tensor,
    /// Mean logit on reconstructions (for logging).
    pub logits_fake: Tensor,
}

/// Frame weights `w_B = 1 + γ · d_B / horizon` of distances `d_B` (frames from the context).
pub fn distance_weights(distance_B: &Tensor, gamma: f64, horizon: f64) -> Result<Tensor> {
    if horizon <= 0.0 {
        bail!("l1_distance_horizon must be positive (got {horizon})");
    }
    Ok(distance_B.f_to_kind(Kind::Float)?.f_mul_scalar(gamma / horizon)?.f_add_scalar(1.0)?)
}

/// `Σ_B w_B · mean_CHW |x − x̂| / Σ_B w_B`.
pub fn weighted_l1(recon_BCHW: &Tensor, target_BCHW: &Tensor, weights_B: &Tensor) -> Result<Tensor> {
    if recon_BCHW.size() != target_BCHW.size() || recon_BCHW.dim() != 4 || weights_B.size() != [recon_BCHW.size()[0]] {
        bail!("weighted L1 needs equal [B, C, H, W] images and [B] weights, got {:?}, {:?}, {:?}", recon_BCHW.size(), target_BCHW.size(), weights_B.size());
    }
    let per_B = recon_BCHW
        .f_to_kind(Kind::Float)?
        .f_sub(&target_BCHW.f_to_kind(Kind::Float)?)?
        .f_abs()?
        .f_mean_dim([1i64, 2, 3].as_slice(), false, Kind::Float)?;
    Ok(per_B.f_mul(weights_B)?.f_sum(Kind::Float)?.f_div(&weights_B.f_sum(Kind::Float)?)?)
}

/// Hinge discriminator loss `0.5 · (mean relu(1 − real) + mean relu(1 + fake))`.
pub fn hinge_d_loss(logits_real: &Tensor, logits_fake: &Tensor) -> Result<Tensor> {
    let r = logits_real.f_neg()?.f_add_scalar(1.0)?.f_relu()?.f_mean(Kind::Float)?;
    let f = logits_fake.f_add_scalar(1.0)?.f_relu()?.f_mean(Kind::Float)?;
    Ok(r.f_add(&f)?.f_mul_scalar(0.5)?)
}

/// Hinge generator loss `−mean fake`.
pub fn hinge_g_loss(logits_fake: &Tensor) -> Result<Tensor> {
    Ok(logits_fake.f_mean(Kind::Float)?.f_neg()?)
}

/// The loss functions with their (frozen) perceptual network.
#[derive(Debug)]
pub struct TokenizerLoss {
    cfg: LossConfig,
    perceptual: Option<Lpips>,
}

impl TokenizerLoss {
    /// Loads the perceptual network when configured; a missing weights file is an error.
    pub fn new(cfg: &LossConfig, device: Device) -> Result<Self> {
        let perceptual = match cfg.perceptual {
            PerceptualKind::None => None,
            PerceptualKind::LpipsVgg16 => {
                let path = cfg.perceptual_weights.as_ref().context(
                    "loss.perceptual = \"lpips_vgg16\" needs loss.perceptual_weights (a local LPIPS-VGG16 safetensors file); \
                     set loss.perceptual = \"none\" to train without a perceptual loss",
                )?;
                Some(Lpips::load(path, &cfg.perceptual_widths, device)?)
            }
        };
        Ok(Self { cfg: cfg.clone(), perceptual })
    }

    /// The configuration.
    pub fn config(&self) -> &LossConfig {
        &self.cfg
    }

    /// Generator loss of reconstructions `recon_BCHW` of `target_BCHW` (both in [−1, 1]);
    /// `distance_B` = each frame's distance from its context in frames; `lfq` = Q_l's
    /// quantisation; `disc` is needed once `step >= disc_start_step`.
    pub fn generator_losses(
        &self,
        recon_BCHW: &Tensor,
        target_BCHW: &Tensor,
        distance_B: &Tensor,
        lfq: &LfqOutput,
        disc: Option<&PatchDiscriminator>,
        step: u64,
    ) -> Result<LossTerms> {
        let c = &self.cfg;
        let zero = || Tensor::f_zeros([], (Kind::Float, recon_BCHW.device()));
        let w_B = distance_weights(distance_B, c.l1_distance_gamma, c.l1_distance_horizon)?.f_to_device(recon_BCHW.device())?;
        let l1 = weighted_l1(recon_BCHW, target_BCHW, &w_B).context("L1 reconstruction loss")?;
        let perceptual = match &self.perceptual {
            Some(net) => net.forward(recon_BCHW, target_BCHW)?.f_mean(Kind::Float)?,
            None => zero()?,
        };
        let adversarial = if c.adversarial_active(step) {
            let d = disc.context("the adversarial loss is active at this step but no discriminator was given")?;
            hinge_g_loss(&d.forward(recon_BCHW, true)?)?
        } else {
            zero()?
        };
        let commit = lfq.commit_loss.f_to_kind(Kind::Float)?;
        let entropy = lfq.entropy_loss.f_to_kind(Kind::Float)?;
        let total = l1
            .f_mul_scalar(c.l1_weight)?
            .f_add(&perceptual.f_mul_scalar(c.perceptual_weight)?)?
            .f_add(&adversarial.f_mul_scalar(c.adversarial_weight)?)?
            .f_add(&commit)?
            .f_add(&entropy)?;
        Ok(LossTerms { total, l1, perceptual, adversarial, commit, entropy })
    }

    /// Hinge loss of `disc` on real frames and (detached) reconstructions; `None` before
    /// `disc_start_step` (skip the discriminator step then).
    pub fn discriminator_loss(&self, disc: &PatchDiscriminator, real_BCHW: &Tensor, recon_BCHW: &Tensor, step: u64) -> Result<Option<DiscLossTerms>> {
        if !self.cfg.adversarial_active(step) {
            return Ok(None);
        }
        let real = disc.forward(real_BCHW, true)?;
        let fake = disc.forward(&recon_BCHW.f_detach()?, true)?;
        Ok(Some(DiscLossTerms {
            loss: hinge_d_loss(&real, &fake)?,
            logits_real: real.f_detach()?.f_mean(Kind::Float)?,
            logits_fake: fake.f_detach()?.f_mean(Kind::Float)?,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_tokenizer::config::LfqConfig;
    use crate::image_tokenizer::lfq::Lfq;

    fn no_perceptual() -> LossConfig {
        LossConfig { perceptual: PerceptualKind::None, disc_start_step: 10, ..Default::default() }
    }

    #[test]
    fn weighted_l1_closed_form() {
        // Frame errors 1 and 3, distances 0 and 8 with γ 1, horizon 8 → weights 1, 2 → 7/3.
        let t = Tensor::zeros([2, 3, 2, 2], (Kind::Float, Device::Cpu));
        let r = &t + Tensor::from_slice(&[1.0f32, 3.0]).view([2, 1, 1, 1]);
        let w = distance_weights(&Tensor::from_slice(&[0.0f32, 8.0]), 1.0, 8.0).unwrap();
        let v = weighted_l1(&r, &t, &w).unwrap().double_value(&[]);
        assert!((v - 7.0 / 3.0).abs() < 1e-6, "{v}");
    }

    #[test]
    fn hinge_values() {
        let real = Tensor::from_slice(&[2.0f32, 0.0]);
        let fake = Tensor::from_slice(&[-2.0f32, 1.0]);
        // real: relu(1−2)=0, relu(1)=1 → 0.5; fake: relu(−1)=0, relu(2)=2 → 1 → 0.75.
        assert!((hinge_d_loss(&real, &fake).unwrap().double_value(&[]) - 0.75).abs() < 1e-7);
        assert!((hinge_g_loss(&fake).unwrap().double_value(&[]) - 0.5).abs() < 1e-7);
    }

    #[test]
    fn perceptual_must_be_explicit() {
        let err = TokenizerLoss::new(&LossConfig::default(), Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("perceptual = \"none\""), "{err}");
        let cfg = LossConfig { perceptual_weights: Some("/nonexistent/lpips.safetensors".into()), ..Default::default() };
        assert!(format!("{:#}", TokenizerLoss::new(&cfg, Device::Cpu).unwrap_err()).contains("does not exist"));
        let parsed: LossConfig = toml::from_str("perceptual = \"none\"\n").unwrap();
        assert_eq!(parsed.perceptual, PerceptualKind::None);
    }

    #[test]
    fn generator_and_discriminator_schedule() {
        let loss = TokenizerLoss::new(&no_perceptual(), Device::Cpu).unwrap();
        let disc = PatchDiscriminator::new(&DiscriminatorConfig { base_channels: 4, layers: 2, ..Default::default() }, Device::Cpu).unwrap();
        let opts = (Kind::Float, Device::Cpu);
        let target = Tensor::rand([2, 3, 32, 32], opts);
        let recon = Tensor::rand([2, 3, 32, 32], opts).set_requires_grad(true);
        let lfq = Lfq::new(4, LfqConfig::default()).forward(&Tensor::randn([2, 4, 2, 2], opts)).unwrap();
        let d = Tensor::from_slice(&[1.0f32, 2.0]);
        let early = loss.generator_losses(&recon, &target, &d, &lfq, None, 9).unwrap();
        assert_eq!(early.adversarial.double_value(&[]), 0.0);
        assert!(loss.discriminator_loss(&disc, &target, &recon, 9).unwrap().is_none());
        let late = loss.generator_losses(&recon, &target, &d, &lfq, Some(&disc), 10).unwrap();
        let expect = late.l1.double_value(&[]) + late.adversarial.double_value(&[]) + late.commit.double_value(&[]) + late.entropy.double_value(&[]);
        assert!((late.total.double_value(&[]) - expect).abs() < 1e-5);
        late.total.backward();
        assert!(recon.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
        assert!(loss.generator_losses(&recon, &target, &d, &lfq, None, 10).is_err());
        let dl = loss.discriminator_loss(&disc, &target, &recon, 10).unwrap().unwrap();
        assert!(dl.loss.double_value(&[]) >= 0.0);
    }
}
