//! Fréchet distance between two Gaussians fitted to feature sets (the FVD / FID statistic):
//! `FD = ‖μ_r − μ_g‖² + Tr(Σ_r + Σ_g − 2 (Σ_r Σ_g)^{1/2})`, biased covariances, in f64.
//!
//! The trace of the matrix square root is computed as Tr((Σ_r^{1/2} Σ_g Σ_r^{1/2})^{1/2}),
//! whose argument is symmetric positive semi-definite, so two symmetric eigen-decompositions
//! suffice (more stable than a general `sqrtm`).

use anyhow::{bail, Result};
use tch::{Kind, Tensor};

/// Mean [D] and biased covariance [D, D] of features [N, D].
pub fn gaussian_stats(features_ND: &Tensor) -> Result<(Tensor, Tensor)> {
    let f = features_ND.to_kind(Kind::Double);
    let (n, _) = f.size2()?;
    if n < 2 {
        bail!("Fréchet distance needs at least 2 feature vectors, got {n}");
    }
    let mu = f.mean_dim(0, false, Kind::Double);
    let centred = &f - &mu;
    let cov = centred.tr().matmul(&centred) / n as f64;
    Ok((mu, cov))
}

fn sqrt_psd(m: &Tensor) -> Tensor {
    let sym = (m + m.tr()) / 2.0;
    let (evals, evecs) = sym.linalg_eigh("L");
    let root = evals.clamp_min(0.0).sqrt();
    (&evecs * root.unsqueeze(0)).matmul(&evecs.tr())
}

/// Fréchet distance between the Gaussians (mu1, cov1) and (mu2, cov2).
pub fn frechet_distance(mu1: &Tensor, cov1: &Tensor, mu2: &Tensor, cov2: &Tensor) -> f64 {
    let diff = (mu1 - mu2).square().sum(Kind::Double).double_value(&[]);
    let s1 = sqrt_psd(cov1);
    let inner = sqrt_psd(&s1.matmul(cov2).matmul(&s1));
    let tr = cov1.trace().double_value(&[]) + cov2.trace().double_value(&[]) - 2.0 * inner.trace().double_value(&[]);
    diff + tr
}

/// Fréchet distance between two feature sets [N, D] and [M, D].
pub fn frechet_distance_features(real: &Tensor, generated: &Tensor) -> Result<f64> {
    let (m1, c1) = gaussian_stats(real)?;
    let (m2, c2) = gaussian_stats(generated)?;
    Ok(frechet_distance(&m1, &c1, &m2, &c2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn identical_sets_have_zero_distance() {
        tch::manual_seed(0);
        let x = Tensor::randn([500, 8], (Kind::Double, Device::Cpu));
        assert!(frechet_distance_features(&x, &x).unwrap().abs() < 1e-8);
    }

    #[test]
    fn equal_covariance_gives_squared_mean_shift() {
        tch::manual_seed(1);
        let a = Tensor::randn([6, 6], (Kind::Double, Device::Cpu));
        let cov = a.matmul(&a.tr()) + Tensor::eye(6, (Kind::Double, Device::Cpu));
        let mu1 = Tensor::zeros([6], (Kind::Double, Device::Cpu));
        let mu2 = Tensor::from_slice(&[1.0f64, -2.0, 0.5, 0.0, 0.0, 3.0]);
        let fd = frechet_distance(&mu1, &cov, &mu2, &cov);
        assert!((fd - (1.0 + 4.0 + 0.25 + 9.0)).abs() < 1e-8, "{fd}");
    }

    #[test]
    fn diagonal_closed_form() {
        // 1-D: (μ1-μ2)² + σ1² + σ2² − 2σ1σ2 = Δμ² + (σ1 − σ2)².
        let (m1, c1) = (Tensor::from_slice(&[0.0f64]), Tensor::from_slice(&[4.0f64]).view([1, 1]));
        let (m2, c2) = (Tensor::from_slice(&[1.0f64]), Tensor::from_slice(&[1.0f64]).view([1, 1]));
        assert!((frechet_distance(&m1, &c1, &m2, &c2) - 2.0).abs() < 1e-12);
    }
}
