//! Partial rotary position embedding of Phi (docs/MODEL.md §1): the first `rotary_dim` dims of every
//! head are rotated with the rotate-half convention (`emb = cat(freqs, freqs)`,
//! `rotate_half(x) = cat(-x2, x1)`), the remaining head dims pass through unchanged.
//!
//! Nothing is cached: the angles are recomputed from the position ids on each call (a [L, R]
//! outer product, negligible next to attention), so there is no table whose length or device
//! could go stale, and positions beyond any precomputed length cannot be silently wrong.
//!
//! Legend: B batch, H heads, L tokens, Dh head dim, R rotary dims.

use anyhow::{bail, Result};
use tch::{Kind, Tensor};

/// cos / sin of the rotary angles, shaped `[B or 1, 1, L, R]` to broadcast over heads.
#[derive(Debug)]
pub struct RotaryAngles {
    /// cos, in the activation dtype (as transformers does).
    pub cos: Tensor,
    /// sin, in the activation dtype.
    pub sin: Tensor,
}

/// Computes the angles for `positions` (`[L]` or `[B, L]`, int64) in fp32, then casts to `kind`.
pub fn angles(positions: &Tensor, rotary_dim: i64, theta: f64, kind: Kind) -> Result<RotaryAngles> {
    let dev = positions.device();
    let pos_BL = match positions.dim() {
        1 => positions.f_unsqueeze(0)?,
        2 => positions.shallow_clone(),
        d => bail!("position ids must be [L] or [B, L], got {d} dims ({:?})", positions.size()),
    };
    // inv_freq = 1 / theta^(arange(0, R, 2) / R), in fp32 exactly like transformers.
    let exponent = Tensor::f_arange_start_step(0, rotary_dim, 2, (Kind::Float, dev))?.f_div_scalar(rotary_dim as f64)?;
    let inv_freq_R2 = Tensor::f_pow_scalar(theta, &exponent)?.f_reciprocal()?;
    let freqs_BLR2 = pos_BL.f_to_kind(Kind::Float)?.f_unsqueeze(-1)?.f_mul(&inv_freq_R2)?;
    let emb_B1LR = Tensor::f_cat(&[&freqs_BLR2, &freqs_BLR2], -1)?.f_unsqueeze(1)?;
    Ok(RotaryAngles { cos: emb_B1LR.f_cos()?.f_to_kind(kind)?, sin: emb_B1LR.f_sin()?.f_to_kind(kind)? })
}

/// `cat(-x2, x1)` over the last dim.
fn rotate_half(x: &Tensor) -> Result<Tensor> {
    let half = x.size()[x.dim() - 1] / 2;
    let x1 = x.f_narrow(-1, 0, half)?;
    let x2 = x.f_narrow(-1, half, half)?;
    Ok(Tensor::f_cat(&[&x2.f_neg()?, &x1], -1)?)
}

/// Rotates the first R dims of `x_BHLDh` and passes the rest through.
pub fn apply(x_BHLDh: &Tensor, a: &RotaryAngles, rotary_dim: i64) -> Result<Tensor> {
    if rotary_dim == 0 {
        return Ok(x_BHLDh.shallow_clone());
    }
    let dh = x_BHLDh.size()[3];
    let rot = x_BHLDh.f_narrow(-1, 0, rotary_dim)?;
    let rotated = rot.f_mul(&a.cos)?.f_add(&rotate_half(&rot)?.f_mul(&a.sin)?)?;
    if rotary_dim == dh {
        return Ok(rotated);
    }
    let pass = x_BHLDh.f_narrow(-1, rotary_dim, dh - rotary_dim)?;
    Ok(Tensor::f_cat(&[&rotated, &pass], -1)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn position_zero_is_identity_and_norm_is_kept() {
        let x = Tensor::randn([1, 2, 3, 8], (Kind::Float, tch::Device::Cpu));
        let pos = Tensor::from_slice(&[0i64, 5, 17]);
        let a = angles(&pos, 4, 10000.0, Kind::Float).unwrap();
        let y = apply(&x, &a, 4).unwrap();
        // Position 0: no rotation at all.
        assert!(y.narrow(2, 0, 1).allclose(&x.narrow(2, 0, 1), 1e-6, 1e-6, false));
        // Pass-through dims are untouched everywhere.
        assert!(y.narrow(3, 4, 4).equal(&x.narrow(3, 4, 4)));
        // A rotation keeps the norm of the rotated pairs.
        let n = |t: &Tensor| t.narrow(3, 0, 4).square().sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
        assert!(n(&y).allclose(&n(&x), 1e-5, 1e-5, false));
    }

    #[test]
    fn matches_hand_computed_rotation() {
        // R = 2: pair (x0, x1) at position p rotates by angle p * theta^0 = p.
        let x = Tensor::from_slice(&[1.0f32, 0.0]).view([1, 1, 1, 2]);
        let a = angles(&Tensor::from_slice(&[1i64]), 2, 10000.0, Kind::Float).unwrap();
        let y = apply(&x, &a, 2).unwrap();
        let (c, s) = (1f64.cos(), 1f64.sin());
        let got: Vec<f32> = Vec::try_from(y.flatten(0, -1)).unwrap();
        assert!((got[0] as f64 - c).abs() < 1e-6 && (got[1] as f64 - s).abs() < 1e-6, "{got:?}");
    }
}
