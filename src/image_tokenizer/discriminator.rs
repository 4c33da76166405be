//! PatchGAN discriminator of the VQ-GAN recipe (pix2pix / taming-transformers `NLayerDiscriminator`).
//!
//! `main` = Conv(3→w, 4, s2, p1) LeakyReLU(0.2); then for n in 1..layers: Conv(w·m_{n−1} → w·m_n,
//! 4, s2, p1, no bias) Norm LeakyReLU; then Conv(→ w·m_layers, 4, s1, p1, no bias) Norm LeakyReLU;
//! then Conv(→1, 4, s1, p1): one logit per overlapping patch. m_n = min(2^n, 8). Keys are
//! `main.{i}.*` with the PyTorch `nn.Sequential` indices (activations take a slot), BatchNorm has
//! `weight`, `bias` and the non-trainable `running_mean`, `running_var`. With `norm = "none"` the
//! inner convs get a bias instead. Init as taming: conv weights N(0, 0.02), norm weights N(1, 0.02).
//!
//! The discriminator owns its `nn::VarStore`, so it gets its own optimiser state.
//!
//! Shape legend: B batch, C channels, H/W pixels.
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Tensor};

use super::layers::Conv2d;

/// Normalisation inside the discriminator.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum DiscNorm {
    /// BatchNorm2d (taming's default).
    Batch,
    /// No normalisation; inner convs have a bias.
    None,
}

/// Sizes of the PatchGAN discriminator.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DiscriminatorConfig {
    /// Channels of the first conv (`ndf`, 64).
    pub base_channels: i64,
    /// Number of stride-2 convs (`n_layers`, 3).
    pub layers: usize,
    /// Image channels (3).
    pub image_channels: i64,
    /// Normalisation (`batch` or `none`).
    pub norm: DiscNorm,
}

impl Default for DiscriminatorConfig {
    fn default() -> Self {
        Self { base_channels: 64, layers: 3, image_channels: 3, norm: DiscNorm::Batch }
    }
}

#[derive(Debug)]
struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

#[derive(Debug)]
struct Stage {
    conv: Conv2d,
    norm: Option<BatchNorm>,
    act: bool,
}

/// The PatchGAN discriminator with its own VarStore.
#[derive(Debug)]
pub struct PatchDiscriminator {
    stages: Vec<Stage>,
    /// Its variables (trainable ones go to the discriminator's optimiser).
    pub vs: nn::VarStore,
}

impl PatchDiscriminator {
    /// Builds the discriminator on `device` with taming's initialisation.
    pub fn new(cfg: &DiscriminatorConfig, device: Device) -> Result<Self> {
        if cfg.base_channels < 1 || cfg.layers < 1 || cfg.image_channels < 1 {
            bail!("discriminator: base_channels, layers and image_channels must be positive");
        }
        let vs = nn::VarStore::new(device);
        let main = vs.root().sub("main");
        let mut stages = Vec::new();
        let mut idx = 0usize;
        let mut push = |c_in: i64, c_out: i64, stride: i64, norm: bool, act: bool| -> Result<()> {
            let use_norm = norm && cfg.norm == DiscNorm::Batch;
            let conv = Conv2d::new(&main.sub(idx), c_in, c_out, 4, stride, 1, !use_norm)?;
            let _ = tch::no_grad(|| conv.weight.shallow_clone().f_normal_(0.0, 0.02)).context("discriminator init")?;
            idx += 1;
            let bn = if use_norm {
                let p = main.sub(idx);
                idx += 1;
                let weight = p.f_randn("weight", &[c_out], 1.0, 0.02)?;
                Some(BatchNorm {
                    weight,
                    bias: p.f_zeros("bias", &[c_out])?,
                    running_mean: p.f_zeros_no_train("running_mean", &[c_out])?,
                    running_var: p.f_ones_no_train("running_var", &[c_out])?,
                })
            } else {
                None
            };
            if act {
                idx += 1;
            }
            stages.push(Stage { conv, norm: bn, act });
            Ok(())
        };
        let w = cfg.base_channels;
        push(cfg.image_channels, w, 2, false, true)?;
        let mut mult = 1i64;
        for n in 1..=cfg.layers {
            let prev = mult;
            mult = (1i64 << n.min(3)).min(8);
            let stride = if n < cfg.layers { 2 } else { 1 };
            push(w * prev, w * mult, stride, true, true)?;
        }
        push(w * mult, 1, 1, false, false)?;
        Ok(Self { stages, vs })
    }

    /// Patch logits `[B, 1, h, w]` of images `[B, 3, H, W]` in [−1, 1]. `train` uses batch
    /// statistics and updates the BatchNorm running averages (momentum 0.1).
    pub fn forward(&self, x_BCHW: &Tensor, train: bool) -> Result<Tensor> {
        let kind = self.stages.first().map(|s| s.conv.weight.kind()).unwrap_or(tch::Kind::Float);
        let mut h = x_BCHW.f_to_kind(kind)?;
        for s in &self.stages {
            h = s.conv.forward(&h)?;
            if let Some(bn) = &s.norm {
                h = h
                    .f_batch_norm(Some(&bn.weight), Some(&bn.bias), Some(&bn.running_mean), Some(&bn.running_var), train, 0.1, 1e-5, true)
                    .context("discriminator batch norm")?;
            }
            if s.act {
                // LeakyReLU(0.2) = max(x, 0.2·x).
                h = h.f_maximum(&h.f_mul_scalar(0.2)?)?;
            }
        }
        Ok(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn taming_layout_and_patch_shape() {
        let d = PatchDiscriminator::new(&DiscriminatorConfig { base_channels: 8, ..Default::default() }, Device::Cpu).unwrap();
        let names = d.vs.variables();
        for k in ["main.0.weight", "main.0.bias", "main.2.weight", "main.3.running_var", "main.8.weight", "main.9.bias", "main.11.bias"] {
            assert!(names.contains_key(k), "missing {k}");
        }
        assert!(!names.contains_key("main.2.bias"));
        assert_eq!(d.vs.trainable_variables().len(), 2 + 3 * 3 + 2);
        let x = Tensor::rand([2, 3, 64, 64], (Kind::Float, Device::Cpu));
        // 64 → 32 → 16 → 8 → 7 → 6 (three stride-2 convs, then two stride-1 k4 p1).
        assert_eq!(d.forward(&x, true).unwrap().size(), vec![2, 1, 6, 6]);
        let d = PatchDiscriminator::new(&DiscriminatorConfig { base_channels: 4, layers: 2, norm: DiscNorm::None, ..Default::default() }, Device::Cpu).unwrap();
        assert!(d.vs.variables().contains_key("main.2.bias"));
        assert_eq!(d.forward(&x, false).unwrap().size(), vec![2, 1, 14, 14]);
    }
}
