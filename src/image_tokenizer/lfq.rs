//! Lookup-free quantisation (LFQ, MAGVIT-v2), exactly as Show-o's `LFQuantizer`.
//!
//! - Code of a latent vector z ∈ R^D: `sign(z)` ∈ {−1, +1}^D with z ≤ 0 → −1, passed on with a
//!   straight-through gradient (`zq = z + sg(sign(z) − z)`).
//! - Index: the binary number whose bit for channel d is `z_d > 0`, channel 0 most significant,
//!   so D = 13 bits give 8192 codes.
//! - Commitment loss: `(mean((sg(zq) − z)²) + beta · mean((zq − sg(z))²)) · commit_multiplier`.
//! - Entropy loss: `(mean per-sample entropy − entropy of the mean) · entropy_multiplier`, in the
//!   FACTORISED per-bit form of the public code: each bit has its own two-way distribution
//!   `softmax(−(z−1)², −(z+1)²)` (= softmax of minus the distance to the two code values). The
//!   per-sample term is the mean over samples and bits of the bit entropies; the batch term is
//!   the entropy of the batch-mean bit distribution, averaged over bits. Why this and not the
//!   softmax over all 2^D codes: it is what the public Show-o / PWM `LFQuantizer` computes; the per-sample
//!   term equals the full-codebook one divided by D (the full softmax over −‖z−c‖² factorises
//!   into the bits), while the batch term is a per-bit (marginal) approximation of the codebook
//!   entropy that costs O(D) instead of O(2^D).
//!   Known weakness, seen on the tiny config: the per-bit form only balances each bit's
//!   marginal, so an encoder whose bits all flip together (2 codes used) is at its optimum.
//!   `entropy = "codebook"` computes both terms on the full `softmax_c(−‖z − c‖²)` over the 2^D
//!   codes instead (MAGVIT-v2 paper; entropies in nats, not divided by D), which penalises that.
//!
//! The codebook is implicit (no parameters): entries are rebuilt from index bits when needed.
//!
//! Shape legend: B batch, D latent channels (= bits), H/W latent grid, N = B·H·W vectors.
use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};

use super::config::{EntropyMode, LfqConfig};

/// Output of one quantisation.
#[derive(Debug)]
pub struct LfqOutput {
    /// Quantised latent with straight-through gradient, `[B, D, H, W]`, values ±1.
    pub zq_BDHW: Tensor,
    /// Code indices, row-major over the grid, `[B, H·W]` int64.
    pub codes_BN: Tensor,
    /// Scalar commitment loss (multiplier included).
    pub commit_loss: Tensor,
    /// Scalar entropy loss (multiplier included).
    pub entropy_loss: Tensor,
}

/// The quantiser of one branch: `bits` channels, `2^bits` codes.
#[derive(Debug, Clone)]
pub struct Lfq {
    bits: i64,
    cfg: LfqConfig,
}

/// `[D]` int64 powers of two, channel 0 most significant: 2^(D−1), …, 2, 1.
fn powers(bits: i64, device: Device) -> Result<Tensor> {
    let p: Vec<i64> = (0..bits).rev().map(|s| 1i64 << s).collect();
    Ok(Tensor::f_from_slice(&p)?.f_to_device(device)?)
}

impl Lfq {
    /// A quantiser over `bits` channels.
    pub fn new(bits: i64, cfg: LfqConfig) -> Self {
        Self { bits, cfg }
    }

    /// Number of codes `2^bits`.
    pub fn codebook_size(&self) -> i64 {
        1i64 << self.bits
    }

    /// Quantises `z_BDHW`; the losses are computed in fp32 whatever the activation dtype.
    pub fn forward(&self, z: &Tensor) -> Result<LfqOutput> {
        let (b, d, h, w) = match z.size()[..] {
            [b, d, h, w] if d == self.bits => (b, d, h, w),
            ref s => bail!("LFQ expects [B, {}, H, W], got {s:?}", self.bits),
        };
        let z_ND = z.f_permute([0, 2, 3, 1])?.f_reshape([-1, d])?;
        let positive = z_ND.f_gt(0.0)?;
        let sign = positive.f_to_kind(z.kind())?.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?;
        // Straight-through: the value of sign(z), the gradient of z.
        let zq_ND = z_ND.f_add(&sign.f_sub(&z_ND)?.f_detach()?)?;

        let z32 = z_ND.f_to_kind(Kind::Float)?;
        let zq32 = zq_ND.f_to_kind(Kind::Float)?;
        let commit = zq32
            .f_detach()?
            .f_sub(&z32)?
            .f_square()?
            .f_mean(Kind::Float)?
            .f_add(&zq32.f_sub(&z32.f_detach()?)?.f_square()?.f_mean(Kind::Float)?.f_mul_scalar(self.cfg.beta)?)?
            .f_mul_scalar(self.cfg.commit_multiplier)?;

        let logits = match self.cfg.entropy {
            // Per-bit logits [N, D, 2] = −distance² to +1 and to −1.
            EntropyMode::PerBit => Tensor::f_stack(&[z32.f_sub_scalar(1.0)?.f_square()?.f_neg()?, z32.f_add_scalar(1.0)?.f_square()?.f_neg()?], -1)?,
            // Codebook logits [N, 2^D] = 2 z·c, which is −‖z − c‖² up to a per-row constant (‖c‖² = D).
            EntropyMode::Codebook => {
                let all = Tensor::f_arange(self.codebook_size(), (Kind::Int64, z.device()))?.f_view([1, -1])?;
                let c_DK = self.codebook_entry(&all, [1, self.codebook_size()])?.f_view([d, -1])?;
                z32.f_matmul(&c_DK)?.f_mul_scalar(2.0)?
            }
        };
        let logp = logits.f_log_softmax(-1, Kind::Float)?;
        let p = logp.f_exp()?;
        let sample_entropy = p.f_mul(&logp)?.f_sum_dim_intlist([-1i64].as_slice(), false, Kind::Float)?.f_neg()?.f_mean(Kind::Float)?;
        let mean_p = p.f_mean_dim([0i64].as_slice(), false, Kind::Float)?; // [D, 2] or [2^D]
        // Clamp as torch.distributions does for probs → logits, so an unused value gives 0·log(ε).
        let mean_logp = mean_p.f_clamp(f32::EPSILON as f64, 1.0 - f32::EPSILON as f64)?.f_log()?;
        let mean_entropy = mean_p.f_mul(&mean_logp)?.f_sum_dim_intlist([-1i64].as_slice(), false, Kind::Float)?.f_neg()?.f_mean(Kind::Float)?;
        let entropy = sample_entropy.f_sub(&mean_entropy)?.f_mul_scalar(self.cfg.entropy_multiplier)?;

        let codes_BN = positive
            .f_to_kind(Kind::Int64)?
            .f_mul(&powers(d, z.device())?)?
            .f_sum_dim_intlist([-1i64].as_slice(), false, Kind::Int64)?
            .f_view([b, h * w])?;
        let zq_BDHW = zq_ND.f_view([b, h, w, d])?.f_permute([0, 3, 1, 2])?.f_contiguous()?;
        Ok(LfqOutput { zq_BDHW, codes_BN, commit_loss: commit, entropy_loss: entropy })
    }

    /// Codebook entries (±1) of `codes_BN` laid out on a `grid` `[h, w]`: `[B, D, h, w]` float.
    /// Errors when a code is outside `0..2^D` or the count does not match the grid.
    pub fn codebook_entry(&self, codes_BN: &Tensor, grid: [i64; 2]) -> Result<Tensor> {
        let (b, n) = match codes_BN.size()[..] {
            [b, n] => (b, n),
            ref s => bail!("codes must be [B, N], got {s:?}"),
        };
        if n != grid[0] * grid[1] {
            bail!("{n} codes per frame do not fill the {}x{} code grid", grid[0], grid[1]);
        }
        if !matches!(codes_BN.kind(), Kind::Int64 | Kind::Int) {
            bail!("codes must be int64, got {:?}", codes_BN.kind());
        }
        if codes_BN.numel() > 0 {
            // One host sync; a bad id must be an error, not garbage pixels.
            let lo = codes_BN.f_min()?.int64_value(&[]);
            let hi = codes_BN.f_max()?.int64_value(&[]);
            if lo < 0 || hi >= self.codebook_size() {
                bail!("code ids must be in 0..{} (got min {lo}, max {hi})", self.codebook_size());
            }
        }
        let codes = codes_BN.f_to_kind(Kind::Int64)?.f_unsqueeze(-1)?; // [B, N, 1]
        let bits = codes
            .f_div_tensor_mode(&powers(self.bits, codes_BN.device())?, "floor")?
            .f_remainder(2)?; // [B, N, D]
        let entry = bits.f_to_kind(Kind::Float)?.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?;
        entry.f_view([b, grid[0], grid[1], self.bits])?.f_permute([0, 3, 1, 2])?.f_contiguous().context("codebook entry")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lfq(bits: i64) -> Lfq {
        Lfq::new(bits, LfqConfig::default())
    }

    #[test]
    fn index_is_binary_with_channel0_msb() {
        // z = [+, −, +] → bits 101 → 5; zero counts as negative.
        let z = Tensor::from_slice(&[0.3f32, -2.0, 1.5, 0.0, 0.0, 1.0]).view([2, 3, 1, 1]);
        let out = lfq(3).forward(&z).unwrap();
        assert_eq!(Vec::<i64>::try_from(out.codes_BN.flatten(0, -1)).unwrap(), vec![5, 1]);
        let zq = Vec::<f32>::try_from(out.zq_BDHW.flatten(0, -1)).unwrap();
        assert_eq!(zq, vec![1.0, -1.0, 1.0, -1.0, -1.0, 1.0]);
    }

    #[test]
    fn codebook_entry_inverts_indices() {
        let q = lfq(13);
        let z = Tensor::randn([2, 13, 3, 5], (Kind::Float, Device::Cpu));
        let out = q.forward(&z).unwrap();
        let back = q.codebook_entry(&out.codes_BN, [3, 5]).unwrap();
        assert!(back.equal(&out.zq_BDHW.detach()));
        let bad = Tensor::from_slice(&[8192i64]).view([1, 1]);
        assert!(q.codebook_entry(&bad, [1, 1]).is_err());
    }

    #[test]
    fn losses_match_closed_forms() {
        // One bit, z = 0.5: sign 1; commit = (0.25 + 0.25·0.25)·0.1.
        let z = Tensor::from_slice(&[0.5f32]).view([1, 1, 1, 1]);
        let out = lfq(1).forward(&z).unwrap();
        let commit = out.commit_loss.double_value(&[]);
        assert!((commit - 0.03125).abs() < 1e-7, "{commit}");
        // p(+1) = σ(4z); with one sample, the mean distribution equals it: entropy loss 0.
        assert!(out.entropy_loss.double_value(&[]).abs() < 1e-7);
        // Two samples ±3 are confident and balanced: per-sample ≈ 0, batch = ln 2.
        let z = Tensor::from_slice(&[3.0f32, -3.0]).view([2, 1, 1, 1]);
        let e = lfq(1).forward(&z).unwrap().entropy_loss.double_value(&[]);
        assert!((e + 0.1 * std::f64::consts::LN_2).abs() < 1e-4, "{e}");
    }

    #[test]
    fn codebook_entropy_sees_correlated_bits() {
        // Two 2-bit samples with bits flipping together: per-bit marginals are balanced (the
        // per-bit loss is at its minimum −0.1·ln 2), but only 2 of 4 codes are used, so the
        // codebook form gives ≈ −0.1·ln 2 instead of its minimum −0.1·ln 4.
        let z = Tensor::from_slice(&[4.0f32, 4.0, -4.0, -4.0]).view([2, 2, 1, 1]);
        let per_bit = lfq(2).forward(&z).unwrap().entropy_loss.double_value(&[]);
        let cfg = LfqConfig { entropy: EntropyMode::Codebook, ..LfqConfig::default() };
        let book = Lfq::new(2, cfg.clone()).forward(&z).unwrap().entropy_loss.double_value(&[]);
        let ln2 = std::f64::consts::LN_2;
        assert!((per_bit + 0.1 * ln2).abs() < 1e-4, "{per_bit}");
        assert!((book + 0.1 * ln2).abs() < 1e-4, "{book}");
        // Four samples using all four codes reach −0.1·ln 4.
        let z = Tensor::from_slice(&[4.0f32, 4.0, 4.0, -4.0, -4.0, 4.0, -4.0, -4.0]).view([4, 2, 1, 1]);
        let book = Lfq::new(2, cfg).forward(&z).unwrap().entropy_loss.double_value(&[]);
        assert!((book + 0.2 * ln2).abs() < 1e-4, "{book}");
    }

    #[test]
    fn straight_through_gradient() {
        let z = Tensor::from_slice(&[0.5f32, -0.2]).view([1, 2, 1, 1]).set_requires_grad(true);
        let out = lfq(2).forward(&z).unwrap();
        out.zq_BDHW.sum(Kind::Float).backward();
        assert_eq!(Vec::<f32>::try_from(z.grad().flatten(0, -1)).unwrap(), vec![1.0, 1.0]);
    }
}
