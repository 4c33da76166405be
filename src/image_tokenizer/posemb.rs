//! Initial values of the cross-attention position embeddings (`q_pos_emb`, `kv_pos_emb`).
//!
//! The public PWM code starts them at zero: attention is then purely content-based and a query
//! has no way to find "its" position in the context frames until the embeddings have been
//! learned, which on the tiny config did not happen within 2000 steps (the "context helps"
//! ablation showed no gain). `sincos` starts them at a 2-D sinusoidal code of the NORMALISED
//! position ((i + ½)/H, (j + ½)/W), identical for the query grid and every context frame, so a
//! query at a position attends most to the same relative position of the context from step 0:
//! channel block f holds `A·[sin(ω_f u), cos(ω_f u), sin(ω_f v), cos(ω_f v)]` with ω_f geometric
//! from π to π·max(H, W), and the amplitude A is set so the aligned score q_pos·k_pos/√C equals
//! `peak_logit`. They remain ordinary trainable variables.
//!
//! Shape legend: T frames, H/W grid, C channels.
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

/// How the cross-attention position embeddings start.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PosEmbInit {
    /// All zeros (public PWM code).
    Zeros,
    /// Aligned 2-D sinusoids of the normalised position (see the module docs).
    Sincos,
}

/// `[T·H·W, C]` sinusoidal table on `grid` repeated for `frames`; `max_side` fixes the
/// frequency range (use the same value for queries and keys so their codes agree).
pub fn sincos_table(grid: [i64; 2], frames: i64, channels: i64, max_side: i64, peak_logit: f64, device: Device) -> Result<Tensor> {
    if channels % 4 != 0 || channels < 4 {
        bail!("sincos position embeddings need a channel count divisible by 4 (got {channels})");
    }
    if peak_logit <= 0.0 {
        bail!("context_pos_peak_logit must be positive (got {peak_logit})");
    }
    let nf = channels / 4;
    let amp = (2.0 * peak_logit / (channels as f64).sqrt()).sqrt();
    let omega: Vec<f64> = (0..nf)
        .map(|f| {
            let t = if nf > 1 { f as f64 / (nf - 1) as f64 } else { 0.0 };
            std::f64::consts::PI * (max_side.max(1) as f64).powf(t)
        })
        .collect();
    let [h, w] = grid;
    let mut rows = Vec::with_capacity((frames * h * w * channels) as usize);
    for _ in 0..frames {
        for i in 0..h {
            for j in 0..w {
                let (u, v) = ((i as f64 + 0.5) / h as f64, (j as f64 + 0.5) / w as f64);
                for &om in &omega {
                    rows.extend([(om * u).sin(), (om * u).cos(), (om * v).sin(), (om * v).cos()].map(|x| (amp * x) as f32));
                }
            }
        }
    }
    Ok(Tensor::f_from_slice(&rows)?.f_view([frames * h * w, channels])?.f_to_device(device)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn aligned_positions_score_highest_at_the_peak_logit() {
        let (c, peak) = (16, 8.0);
        let q = sincos_table([4, 8], 1, c, 16, peak, Device::Cpu).unwrap();
        let k = sincos_table([8, 16], 2, c, 16, peak, Device::Cpu).unwrap();
        let s = q.matmul(&k.tr()) / (c as f64).sqrt(); // [32, 256]
        // Query (1, 2) of the 4×8 grid sits at the centre of context cells (2..3, 4..5) of 8×16;
        // the best key is one of those, in either frame, and the aligned score is near `peak`.
        let best = s.get(8 + 2).argmax(0, false).int64_value(&[]) % 128;
        let (bi, bj) = (best / 16, best % 16);
        assert!((2..=3).contains(&bi) && (4..=5).contains(&bj), "{bi} {bj}");
        let self_score = q.matmul(&q.tr()).diag(0) / (c as f64).sqrt();
        assert!((self_score - peak).abs().max().double_value(&[]) < 1e-4);
        assert_eq!(k.kind(), Kind::Float);
        assert!(sincos_table([2, 2], 1, 6, 4, 1.0, Device::Cpu).is_err());
    }
}
