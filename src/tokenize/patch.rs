//! A fixed (untrained) image codec: each cell of a grid becomes the code of its mean colour,
//! quantised to `bits` bits split over R, G, B.
//!
//! It is not PWM's tokenizer. It exists so that the token-shard pipeline, pretraining and the
//! tests have real, meaningful codes (they change where the scene changes, stay where it does
//! not) without first training a VQ-GAN, and as the floor any learned tokenizer must beat.

use anyhow::{bail, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// `[data.codec.patch]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PatchCodecConfig {
    /// Code grid of a context (high-resolution) frame, rows × columns (paper: 16 × 28 = 448).
    pub context_grid: [u32; 2],
    /// Code grid of a dynamic (low-resolution) frame (paper: 4 × 7 = 28).
    pub dynamic_grid: [u32; 2],
    /// Bits per code (13 → 8192 codes); split R ≥ G ≥ B.
    pub bits: u32,
}

impl Default for PatchCodecConfig {
    fn default() -> Self {
        Self { context_grid: [16, 28], dynamic_grid: [4, 7], bits: 13 }
    }
}

/// The mean-colour codec.
#[derive(Debug, Clone)]
pub struct PatchCodec {
    pub cfg: PatchCodecConfig,
    channel_bits: [u32; 3],
}

impl PatchCodec {
    pub fn new(cfg: &PatchCodecConfig) -> Result<Self> {
        if !(3..=15).contains(&cfg.bits) {
            bail!("data.codec.patch.bits must be in 3..=15, got {}", cfg.bits);
        }
        if cfg.context_grid.iter().chain(&cfg.dynamic_grid).any(|&g| g == 0) {
            bail!("data.codec.patch grids must be non-zero");
        }
        let b = cfg.bits;
        let channel_bits = [b.div_ceil(3), (b - b.div_ceil(3)).div_ceil(2), b - b.div_ceil(3) - (b - b.div_ceil(3)).div_ceil(2)];
        Ok(Self { cfg: cfg.clone(), channel_bits })
    }

    pub fn codebook_size(&self) -> u32 {
        1 << self.cfg.bits
    }

    /// Codes of `img` on a `grid` (row-major).
    pub fn encode(&self, img: &RgbImage, grid: [u32; 2]) -> Result<Vec<u32>> {
        let (w, h) = img.dimensions();
        let [gr, gc] = grid;
        if h < gr || w < gc {
            bail!("image {w}x{h} is smaller than the code grid {gc}x{gr}");
        }
        let mut codes = Vec::with_capacity((gr * gc) as usize);
        for r in 0..gr {
            for c in 0..gc {
                let (y0, y1) = (r * h / gr, (r + 1) * h / gr);
                let (x0, x1) = (c * w / gc, (c + 1) * w / gc);
                let mut sum = [0u64; 3];
                for y in y0..y1 {
                    for x in x0..x1 {
                        let p = img.get_pixel(x, y).0;
                        for k in 0..3 {
                            sum[k] += p[k] as u64;
                        }
                    }
                }
                let n = ((y1 - y0) * (x1 - x0)).max(1) as u64;
                let mut code = 0u32;
                for k in 0..3 {
                    let levels = 1u64 << self.channel_bits[k];
                    let q = ((sum[k] / n) * levels / 256).min(levels - 1) as u32;
                    code = (code << self.channel_bits[k]) | q;
                }
                codes.push(code);
            }
        }
        Ok(codes)
    }

    /// The image of `codes` on `grid`, `width`×`height` pixels (cells filled with their colour).
    pub fn decode(&self, codes: &[u32], grid: [u32; 2], width: u32, height: u32) -> Result<RgbImage> {
        let [gr, gc] = grid;
        if codes.len() != (gr * gc) as usize {
            bail!("{} codes do not fill a {gr}x{gc} grid", codes.len());
        }
        let colour = |code: u32| {
            let mut rgb = [0u8; 3];
            let mut shift = 0;
            for k in (0..3).rev() {
                let levels = 1u32 << self.channel_bits[k];
                let q = (code >> shift) & (levels - 1);
                rgb[k] = ((q * 2 + 1) * 256 / (2 * levels)).min(255) as u8;
                shift += self.channel_bits[k];
            }
            image::Rgb(rgb)
        };
        Ok(RgbImage::from_fn(width, height, |x, y| {
            let (r, c) = ((y * gr / height).min(gr - 1), (x * gc / width).min(gc - 1));
            colour(codes[(r * gc + c) as usize])
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_colours_round_trip_and_codes_follow_the_image() {
        let codec = PatchCodec::new(&PatchCodecConfig::default()).unwrap();
        assert_eq!(codec.codebook_size(), 8192);
        let img = RgbImage::from_fn(224, 128, |x, _| if x < 112 { image::Rgb([200, 40, 40]) } else { image::Rgb([30, 90, 220]) });
        let codes = codec.encode(&img, [4, 7]).unwrap();
        assert_eq!(codes.len(), 28);
        assert!(codes.iter().all(|&c| c < 8192));
        assert_eq!(codes[0], codes[7], "same colour, same code");
        assert_ne!(codes[0], codes[6], "different colour, different code");
        let back = codec.decode(&codes, [4, 7], 224, 128).unwrap();
        let p = back.get_pixel(10, 10).0;
        assert!((p[0] as i32 - 200).abs() < 8 && (p[2] as i32 - 40).abs() < 20, "{p:?}");
        assert!(codec.encode(&RgbImage::new(3, 3), [4, 7]).is_err());
    }
}
