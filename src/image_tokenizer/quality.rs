//! Reconstruction quality of the image tokenizer: image metrics and codebook statistics
//! (docs/METRICS.md §3).
//!
//! - PSNR = 10·log10(R² / MSE) with an explicit data range R, computed per frame (mean over
//!   channels and pixels) and then averaged over frames. A frame with MSE 0 has PSNR +∞, and so
//!   does the average: that is the honest value, not a clamp.
//! - SSIM: Gaussian window 11, σ 1.5, K1 0.01, K2 0.03 (C1 = (K1·R)², C2 = (K2·R)²), per channel
//!   with "valid" filtering (no padding, as in the reference implementation of Wang et al. and
//!   pytorch-msssim), mean over channels and pixels per frame, then over frames.
//! - Codebook usage = distinct codes used / codebook size; perplexity = exp(entropy of the
//!   empirical code distribution) (= k for k codes used equally often).
//!
//! Shape legend: B frames, C channels, H/W pixels.
use anyhow::{bail, Context, Result};
use tch::{Kind, Tensor};

fn frames(a: &Tensor, b: &Tensor) -> Result<(i64, i64)> {
    let (s, t) = (a.size(), b.size());
    match s[..] {
        [n, c, _, _] if s == t && n > 0 => Ok((n, c)),
        _ => bail!("image metrics need two equal non-empty [B, C, H, W] shapes, got {s:?} and {t:?}"),
    }
}

/// Mean over frames of the per-frame PSNR in dB; `data_range` is R (1 for [0, 1], 2 for [−1, 1]).
pub fn psnr(pred_BCHW: &Tensor, target_BCHW: &Tensor, data_range: f64) -> Result<f64> {
    frames(pred_BCHW, target_BCHW)?;
    if data_range <= 0.0 {
        bail!("PSNR data_range must be positive (got {data_range})");
    }
    let d = pred_BCHW.f_to_kind(Kind::Double)?.f_sub(&target_BCHW.f_to_kind(Kind::Double)?)?;
    let mse_B = d.f_square()?.f_mean_dim([1i64, 2, 3].as_slice(), false, Kind::Double)?;
    let mse: Vec<f64> = Vec::<f64>::try_from(&mse_B.f_to_device(tch::Device::Cpu)?).context("PSNR values")?;
    let per_frame = mse.iter().map(|&m| 10.0 * (data_range * data_range / m).log10());
    Ok(per_frame.sum::<f64>() / mse.len() as f64)
}

/// Normalised 1-D Gaussian of `size` taps and standard deviation `sigma`.
fn gaussian(size: i64, sigma: f64) -> Vec<f64> {
    let c = (size - 1) as f64 / 2.0;
    let g: Vec<f64> = (0..size).map(|i| (-((i as f64 - c).powi(2)) / (2.0 * sigma * sigma)).exp()).collect();
    let s: f64 = g.iter().sum();
    g.into_iter().map(|v| v / s).collect()
}

/// Mean SSIM over frames (window 11, σ 1.5); images need at least 11×11 pixels.
pub fn ssim(pred_BCHW: &Tensor, target_BCHW: &Tensor, data_range: f64) -> Result<f64> {
    const WIN: i64 = 11;
    let (_, c) = frames(pred_BCHW, target_BCHW)?;
    let s = pred_BCHW.size();
    if s[2] < WIN || s[3] < WIN {
        bail!("SSIM needs images of at least {WIN}x{WIN}, got {}x{}", s[2], s[3]);
    }
    if data_range <= 0.0 {
        bail!("SSIM data_range must be positive (got {data_range})");
    }
    let dev = pred_BCHW.device();
    let g = Tensor::f_from_slice(&gaussian(WIN, 1.5))?.f_to_device(dev)?;
    // Separable depthwise filter: one [C, 1, 11, 1] and one [C, 1, 1, 11] kernel.
    let kv = g.f_view([1, 1, WIN, 1])?.f_expand([c, 1, WIN, 1], false)?.f_contiguous()?;
    let kh = g.f_view([1, 1, 1, WIN])?.f_expand([c, 1, 1, WIN], false)?.f_contiguous()?;
    let blur = |x: &Tensor| -> Result<Tensor> {
        let y = x.f_conv2d(&kv, None::<Tensor>, [1], [0], [1], c)?;
        Ok(y.f_conv2d(&kh, None::<Tensor>, [1], [0], [1], c)?)
    };
    let x = pred_BCHW.f_to_kind(Kind::Double)?;
    let y = target_BCHW.f_to_kind(Kind::Double)?;
    let (mx, my) = (blur(&x)?, blur(&y)?);
    let sxx = blur(&x.f_square()?)?.f_sub(&mx.f_square()?)?;
    let syy = blur(&y.f_square()?)?.f_sub(&my.f_square()?)?;
    let sxy = blur(&x.f_mul(&y)?)?.f_sub(&mx.f_mul(&my)?)?;
    let c1 = (0.01 * data_range).powi(2);
    let c2 = (0.03 * data_range).powi(2);
    let num = mx.f_mul(&my)?.f_mul_scalar(2.0)?.f_add_scalar(c1)?.f_mul(&sxy.f_mul_scalar(2.0)?.f_add_scalar(c2)?)?;
    let den = mx.f_square()?.f_add(&my.f_square()?)?.f_add_scalar(c1)?.f_mul(&sxx.f_add(&syy)?.f_add_scalar(c2)?)?;
    let per_frame = num.f_div(&den)?.f_mean_dim([1i64, 2, 3].as_slice(), false, Kind::Double)?;
    Ok(per_frame.f_mean(Kind::Double)?.f_double_value(&[])?)
}

/// Codebook statistics of a set of code ids.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CodebookStats {
    /// Fraction of the codebook used at least once, in [0, 1].
    pub usage: f64,
    /// exp(entropy) of the empirical distribution, in [1, codebook size].
    pub perplexity: f64,
    /// Number of distinct codes used.
    pub used: i64,
}

/// Usage and perplexity of `codes` (any shape, int64 ids in `0..codebook_size`).
pub fn codebook_stats(codes: &Tensor, codebook_size: i64) -> Result<CodebookStats> {
    if codes.numel() == 0 || codebook_size < 1 {
        bail!("codebook statistics need at least one code and a positive codebook size");
    }
    let flat = codes.f_flatten(0, -1)?.f_to_kind(Kind::Int64)?;
    let (lo, hi) = (flat.f_min()?.f_int64_value(&[])?, flat.f_max()?.f_int64_value(&[])?);
    if lo < 0 || hi >= codebook_size {
        bail!("code ids must be in 0..{codebook_size} (got min {lo}, max {hi})");
    }
    let counts = flat.f_bincount(None::<Tensor>, codebook_size)?.f_to_kind(Kind::Double)?;
    let p = counts.f_div_scalar(flat.numel() as f64)?;
    // 0·log 0 = 0: add 1 inside the log where p is 0.
    let plogp = p.f_mul(&p.f_add(&p.f_eq(0.0)?.f_to_kind(Kind::Double)?)?.f_log()?)?;
    let entropy = plogp.f_sum(Kind::Double)?.f_neg()?.f_double_value(&[])?;
    let used = counts.f_gt(0.0)?.f_sum(Kind::Int64)?.f_int64_value(&[])?;
    Ok(CodebookStats { usage: used as f64 / codebook_size as f64, perplexity: entropy.exp(), used })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn psnr_closed_form() {
        // Frame 0 off by 0.1 everywhere (MSE 0.01 → 20 dB at R = 1), frame 1 by 0.01 (40 dB).
        let t = Tensor::zeros([2, 3, 4, 5], (Kind::Float, Device::Cpu));
        let offs = Tensor::from_slice(&[0.1f32, 0.01]).view([2, 1, 1, 1]);
        let p = &t + offs;
        let v = psnr(&p, &t, 1.0).unwrap();
        assert!((v - 30.0).abs() < 1e-4, "{v}");
        // Range 2 adds 20·log10(2) dB.
        let v2 = psnr(&p, &t, 2.0).unwrap();
        assert!((v2 - 30.0 - 20.0 * 2f64.log10()).abs() < 1e-4);
        assert!(psnr(&t, &t, 1.0).unwrap().is_infinite());
        assert!(psnr(&t, &t.narrow(0, 0, 1), 1.0).is_err());
    }

    #[test]
    fn ssim_identity_and_order() {
        let x = Tensor::rand([2, 3, 16, 20], (Kind::Float, Device::Cpu));
        assert!((ssim(&x, &x, 1.0).unwrap() - 1.0).abs() < 1e-9);
        let noisy = &x + Tensor::randn([2, 3, 16, 20], (Kind::Float, Device::Cpu)) * 0.1;
        let noisier = &x + Tensor::randn([2, 3, 16, 20], (Kind::Float, Device::Cpu)) * 0.5;
        let (a, b) = (ssim(&noisy, &x, 1.0).unwrap(), ssim(&noisier, &x, 1.0).unwrap());
        assert!(a < 1.0 && b < a, "{a} {b}");
        assert!(ssim(&x.narrow(2, 0, 8), &x.narrow(2, 0, 8), 1.0).is_err());
    }

    #[test]
    fn usage_and_perplexity_known_distribution() {
        // 4 codes used equally often out of 16: usage 0.25, perplexity 4.
        let c = Tensor::from_slice(&[0i64, 3, 5, 15, 0, 3, 5, 15]).view([2, 4]);
        let s = codebook_stats(&c, 16).unwrap();
        assert_eq!(s.used, 4);
        assert!((s.usage - 0.25).abs() < 1e-12);
        assert!((s.perplexity - 4.0).abs() < 1e-9);
        // Distribution (1/2, 1/4, 1/4): entropy 1.5 ln 2 → perplexity 2^1.5.
        let s = codebook_stats(&Tensor::from_slice(&[1i64, 1, 2, 7]), 8).unwrap();
        assert!((s.perplexity - 2f64.powf(1.5)).abs() < 1e-9);
        assert!(codebook_stats(&Tensor::from_slice(&[16i64]), 16).is_err());
    }
}
