//! Thin, fallible layers over plain `nn::VarStore` variables.
//!
//! Why not `tch::nn::Conv2D` & co.: their `forward` panics on a shape error, and the house rule is
//! a clear error instead. Each struct holds shallow clones of its VarStore variables, nothing
//! derived from them, so when the engine re-points a variable into its flat buffer with
//! `Tensor::set_data` these layers see the new storage (a test below checks it).
//! Initialisation follows PyTorch's defaults (Kaiming-uniform weights, U(±1/√fan_in) biases) so
//! freshly built modules train like their PyTorch counterparts.
//!
//! Shape legend: B batch, C channels, H/W height/width, L sequence, D features.
use anyhow::{Context, Result};
use tch::nn::{self, Init};
use tch::Tensor;

/// PyTorch's default bound for a bias: U(−1/√fan_in, 1/√fan_in).
fn bias_init(fan_in: i64) -> Init {
    let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
    Init::Uniform { lo: -bound, up: bound }
}

/// 2-D convolution with square kernel, symmetric zero padding and an optional bias.
#[derive(Debug)]
pub struct Conv2d {
    /// `[out, in, k, k]`.
    pub weight: Tensor,
    /// `[out]`, absent when built without bias.
    pub bias: Option<Tensor>,
    stride: i64,
    padding: i64,
    name: String,
}

impl Conv2d {
    /// Creates `weight` (and `bias` when `bias`) under `p`.
    pub fn new(p: &nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, padding: i64, bias: bool) -> Result<Self> {
        let name = p.path("weight");
        let weight = p
            .f_var("weight", &[c_out, c_in, k, k], nn::init::DEFAULT_KAIMING_UNIFORM)
            .with_context(|| format!("creating {name}"))?;
        let bias = if bias {
            Some(p.f_var("bias", &[c_out], bias_init(c_in * k * k)).with_context(|| format!("creating bias of {name}"))?)
        } else {
            None
        };
        Ok(Self { weight, bias, stride, padding, name })
    }

    /// `x_BCHW` → `[B, out, H', W']`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.f_conv2d(&self.weight, self.bias.as_ref(), [self.stride], [self.padding], [1], 1)
            .with_context(|| format!("conv {} on input {:?}", self.name, x.size()))
    }
}

/// GroupNorm with affine weight and bias (`weight`, `bias` keys as in PyTorch).
#[derive(Debug)]
pub struct GroupNorm {
    /// `[C]` scale.
    pub weight: Tensor,
    /// `[C]` shift.
    pub bias: Tensor,
    groups: i64,
    eps: f64,
    name: String,
}

impl GroupNorm {
    /// Creates the affine parameters (ones / zeros) under `p`.
    pub fn new(p: &nn::Path, groups: i64, channels: i64, eps: f64) -> Result<Self> {
        let name = p.path("weight");
        if groups < 1 || channels % groups != 0 {
            anyhow::bail!("{name}: {groups} groups do not divide {channels} channels");
        }
        let weight = p.f_var("weight", &[channels], Init::Const(1.0)).with_context(|| format!("creating {name}"))?;
        let bias = p.f_var("bias", &[channels], Init::Const(0.0)).with_context(|| format!("creating {name}"))?;
        Ok(Self { weight, bias, groups, eps, name })
    }

    /// Normalises `x_BC...` over groups of channels and the spatial dims.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.f_group_norm(self.groups, Some(&self.weight), Some(&self.bias), self.eps, true)
            .with_context(|| format!("group norm {} on input {:?}", self.name, x.size()))
    }
}

/// Fully connected layer `y = x Wᵀ + b` over the last dimension.
#[derive(Debug)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Tensor,
    /// `[out]`.
    pub bias: Tensor,
    name: String,
}

impl Linear {
    /// Creates `weight` and `bias` under `p` (PyTorch default init).
    pub fn new(p: &nn::Path, d_in: i64, d_out: i64) -> Result<Self> {
        let name = p.path("weight");
        let weight = p
            .f_var("weight", &[d_out, d_in], nn::init::DEFAULT_KAIMING_UNIFORM)
            .with_context(|| format!("creating {name}"))?;
        let bias = p.f_var("bias", &[d_out], bias_init(d_in)).with_context(|| format!("creating {name}"))?;
        Ok(Self { weight, bias, name })
    }

    /// `x_...D` → `[..., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.f_linear(&self.weight, Some(&self.bias))
            .with_context(|| format!("linear {} on input {:?}", self.name, x.size()))
    }
}

/// Swish / SiLU `x·σ(x)` (MAGVIT-v2's `nonlinearity`).
pub fn swish(x: &Tensor) -> Result<Tensor> {
    x.f_silu().context("swish")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn conv_shape_error_is_an_error_not_a_panic() {
        let vs = nn::VarStore::new(Device::Cpu);
        let conv = Conv2d::new(&vs.root().sub("c"), 3, 4, 3, 1, 1, true).unwrap();
        let bad = Tensor::zeros([1, 5, 8, 8], (Kind::Float, Device::Cpu));
        let err = conv.forward(&bad).unwrap_err();
        assert!(format!("{err:#}").contains("c.weight"), "{err:#}");
    }

    #[test]
    fn layers_follow_set_data_on_varstore_variables() {
        // The engine re-points every trainable variable into a flat buffer with set_data; the
        // layer must then compute with the new values, not a stale copy.
        let vs = nn::VarStore::new(Device::Cpu);
        let lin = Linear::new(&vs.root().sub("lin"), 2, 1).unwrap();
        let flat = Tensor::from_slice(&[1.0f32, 2.0, 0.5]);
        for (name, var) in vs.variables() {
            let mut var = var;
            let src = if name.ends_with("weight") { flat.narrow(0, 0, 2).view([1, 2]) } else { flat.narrow(0, 2, 1) };
            tch::no_grad(|| var.set_data(&src));
        }
        let x = Tensor::from_slice(&[3.0f32, 4.0]).view([1, 2]);
        let y = lin.forward(&x).unwrap().double_value(&[0, 0]);
        assert!((y - 11.5).abs() < 1e-6, "{y}");
        // An in-place update of the flat buffer is visible through the layer.
        tch::no_grad(|| {
            let _ = flat.shallow_clone().fill_(0.0);
        });
        assert_eq!(lin.forward(&x).unwrap().double_value(&[0, 0]), 0.0);
    }
}
