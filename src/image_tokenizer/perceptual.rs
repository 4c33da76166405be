//! Perceptual loss of the VQ-GAN recipe: LPIPS v0.1 on a VGG16 trunk (docs/METRICS.md §3).
//!
//! `d(x, y) = Σ_layers mean_hw( w_l · (n(f_l(x)) − n(f_l(y)))² )`, where f_l are the VGG16 features
//! after relu1_2, relu2_2, relu3_3, relu4_3, relu5_3 of the inputs scaled by the fixed LPIPS layer
//! (shift (−0.030, −0.088, −0.188), scale (0.458, 0.448, 0.450); inputs in [−1, 1]), n normalises
//! each feature vector over channels, and w_l are the non-negative 1×1 "lin" weights.
//!
//! Weights cannot be downloaded here: they come from ONE local safetensors file with torchvision's
//! VGG16 names for the trunk (`features.{0,2,5,7,10,12,14,17,19,21,24,26,28}.{weight,bias}`) and
//! the LPIPS package's names for the heads (`lin{0..4}.model.1.weight`, `[1, C_l, 1, 1]`). A
//! missing file or tensor is an error; `perceptual = "none"` in the loss config is the only way to
//! run without it. Stage widths are configurable ("VGG16-style") so tests can use a narrow trunk.
//! The network lives in its own frozen VarStore and never enters an optimiser.
//!
//! Shape legend: B batch, C channels, H/W pixels.
use std::path::Path;

use anyhow::{bail, Context, Result};
use tch::{nn, Device, Kind, Tensor};

use super::layers::Conv2d;
use super::weights::load_safetensors;

/// Convolutions per VGG16 stage.
const CONVS_PER_STAGE: [usize; 5] = [2, 2, 3, 3, 3];
/// LPIPS input shift and scale per RGB channel.
const SHIFT: [f32; 3] = [-0.030, -0.088, -0.188];
const SCALE: [f32; 3] = [0.458, 0.448, 0.450];

/// LPIPS-VGG16 distance network.
#[derive(Debug)]
pub struct Lpips {
    stages: Vec<Vec<Conv2d>>,
    lins: Vec<Tensor>,
    shift: Tensor,
    scale: Tensor,
    /// The frozen weights.
    pub vs: nn::VarStore,
}

impl Lpips {
    /// Builds the network with stage `widths` (VGG16: 64, 128, 256, 512, 512) and random weights.
    pub fn new_random(widths: &[i64], device: Device) -> Result<Self> {
        if widths.len() != 5 || widths.iter().any(|&w| w < 1) {
            bail!("perceptual widths must be 5 positive stage widths (VGG16: [64, 128, 256, 512, 512]), got {widths:?}");
        }
        let mut vs = nn::VarStore::new(device);
        let root = vs.root();
        let feats = root.sub("features");
        let (mut idx, mut c_in) = (0usize, 3i64);
        let mut stages = Vec::new();
        for (s, (&w, &n)) in widths.iter().zip(CONVS_PER_STAGE.iter()).enumerate() {
            if s > 0 {
                idx += 1; // the max-pool slot of torchvision's `features`
            }
            let mut convs = Vec::new();
            for _ in 0..n {
                convs.push(Conv2d::new(&feats.sub(idx), c_in, w, 3, 1, 1, true)?);
                c_in = w;
                idx += 2; // conv, ReLU
            }
            stages.push(convs);
        }
        let lins = widths
            .iter()
            .enumerate()
            .map(|(l, &w)| root.sub(format!("lin{l}")).sub("model").sub(1).f_var("weight", &[1, w, 1, 1], nn::Init::Uniform { lo: 0.0, up: 1.0 }))
            .collect::<Result<Vec<_>, _>>()?;
        vs.freeze();
        let opts = (Kind::Float, device);
        Ok(Self {
            stages,
            lins,
            shift: Tensor::f_from_slice(&SHIFT)?.f_view([1, 3, 1, 1])?.f_to_device(opts.1)?,
            scale: Tensor::f_from_slice(&SCALE)?.f_view([1, 3, 1, 1])?.f_to_device(opts.1)?,
            vs,
        })
    }

    /// Builds the network and loads it from `path` (layout in the module docs).
    pub fn load(path: &Path, widths: &[i64], device: Device) -> Result<Self> {
        let net = Self::new_random(widths, device)?;
        load_safetensors(&net.vs, path, "").with_context(|| format!("loading LPIPS-VGG16 weights from {}", path.display()))?;
        Ok(net)
    }

    /// Features after each stage's last ReLU.
    fn features(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let mut h = x.f_sub(&self.shift.f_to_kind(x.kind())?)?.f_div(&self.scale.f_to_kind(x.kind())?)?;
        let mut out = Vec::with_capacity(self.stages.len());
        for (s, convs) in self.stages.iter().enumerate() {
            if s > 0 {
                h = h.f_max_pool2d([2], [2], [0], [1], false)?;
            }
            for c in convs {
                h = c.forward(&h)?.f_relu()?;
            }
            out.push(h.shallow_clone());
        }
        Ok(out)
    }

    /// Per-sample distance `[B]` between images in [−1, 1] (differentiable in both inputs).
    pub fn forward(&self, x_BCHW: &Tensor, y_BCHW: &Tensor) -> Result<Tensor> {
        if x_BCHW.size() != y_BCHW.size() || x_BCHW.dim() != 4 || x_BCHW.size()[1] != 3 {
            bail!("LPIPS needs two equal [B, 3, H, W] shapes, got {:?} and {:?}", x_BCHW.size(), y_BCHW.size());
        }
        let kind = self.lins[0].kind();
        let (fx, fy) = (self.features(&x_BCHW.f_to_kind(kind)?)?, self.features(&y_BCHW.f_to_kind(kind)?)?);
        let unit = |f: &Tensor| -> Result<Tensor> {
            let norm = f.f_square()?.f_sum_dim_intlist([1i64].as_slice(), true, None::<Kind>)?.f_sqrt()?;
            Ok(f.f_div(&norm.f_add_scalar(1e-10)?)?)
        };
        let mut total: Option<Tensor> = None;
        for ((a, b), w) in fx.iter().zip(&fy).zip(&self.lins) {
            let d = unit(a)?.f_sub(&unit(b)?)?.f_square()?;
            let per = d
                .f_conv2d(&w.f_to_kind(d.kind())?, None::<Tensor>, [1], [0], [1], 1)?
                .f_mean_dim([1i64, 2, 3].as_slice(), false, Kind::Float)?;
            total = Some(match total {
                Some(t) => t.f_add(&per)?,
                None => per,
            });
        }
        total.context("LPIPS has no layers")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_positive_and_file_errors() {
        let widths = [4, 8, 8, 16, 16];
        let net = Lpips::new_random(&widths, Device::Cpu).unwrap();
        let names = net.vs.variables();
        for k in ["features.0.weight", "features.2.bias", "features.5.weight", "features.28.weight", "lin4.model.1.weight"] {
            assert!(names.contains_key(k), "missing {k}");
        }
        let x = Tensor::rand([2, 3, 32, 32], (Kind::Float, Device::Cpu)) * 2 - 1;
        let y = Tensor::rand([2, 3, 32, 32], (Kind::Float, Device::Cpu)) * 2 - 1;
        assert!(net.forward(&x, &x).unwrap().abs().max().double_value(&[]) < 1e-6);
        let d = net.forward(&x, &y).unwrap();
        assert_eq!(d.size(), vec![2]);
        assert!(d.min().double_value(&[]) > 0.0);

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lpips.safetensors");
        net.vs.save(&path).unwrap();
        let back = Lpips::load(&path, &widths, Device::Cpu).unwrap();
        assert!(back.forward(&x, &y).unwrap().allclose(&d, 1e-6, 1e-6, false));
        let err = Lpips::load(&dir.path().join("missing.safetensors"), &widths, Device::Cpu).unwrap_err();
        assert!(format!("{err:#}").contains("does not exist"));
        assert!(Lpips::load(&path, &[4, 8, 8, 16, 32], Device::Cpu).is_err());
    }
}
