//! Configuration of the two-branch context-guided tokenizer (docs/MODEL.md §5).
//!
//! `TokenizerConfig::paper()` (= `Default`) gives the paper-scale sizes: Show-o's MAGVIT-v2 for the
//! high-resolution context branch Q_h and the same structure, plus cross-attention and a 2×2
//! sequence compression, for the low-resolution dynamic branch Q_l. `TokenizerConfig::tiny()` keeps
//! the structure with a few channels so that tests and the debug schedule run on a CPU in seconds.
//!
//! Level bookkeeping (how the stated resolutions come out): a MAGVIT-v2 encoder with `L` channel
//! multipliers has `L` levels; every level but the last ends with a stride-2 downsample, so the
//! latent grid is the image size divided by `2^(L-1)` (5 levels → factor 16: 256×448 → 16×28).
//! Level `i` has `base_channels · encoder_channel_mult[i]` channels, so the mid block runs at
//! `base_channels · encoder_channel_mult[L-1]` = 128·4 = 512 channels. The decoder mirrors this:
//! conv_in maps the latent to `base_channels · decoder_channel_mult[L-1]` (= 512), the up levels run
//! from `L-1` down to 0 and every level but level 0 ends with a nearest ×2 upsample. These are the
//! conventions of Show-o's `VQGANEncoder` / `VQGANDecoder` (taming-transformers layout).
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

pub use super::posemb::PosEmbInit;

/// Sizes of one MAGVIT-v2 encoder/decoder pair and its LFQ quantiser (used by both branches).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MagvitConfig {
    /// Input image size `[height, width]` in pixels. The network is convolutional, but the
    /// cross-attention position embeddings and the code grid are derived from it.
    pub image_size: [i64; 2],
    /// Channels of the first convolution (`ch` in Show-o); every level width is a multiple of it.
    pub base_channels: i64,
    /// Image channels in and out (3 for RGB).
    pub image_channels: i64,
    /// Encoder channel multiplier per level; the number of entries is the number of levels.
    pub encoder_channel_mult: Vec<i64>,
    /// Encoder ResNet blocks per level (same length as `encoder_channel_mult`).
    pub encoder_res_blocks: Vec<usize>,
    /// Decoder channel multiplier per level, level 0 = full resolution (same length as the encoder's).
    pub decoder_channel_mult: Vec<i64>,
    /// Decoder ResNet blocks per level, level 0 = full resolution.
    pub decoder_res_blocks: Vec<usize>,
    /// Latent channels = LFQ bits; the codebook has `2^latent_channels` entries (13 → 8192).
    pub latent_channels: i64,
    /// Groups of every GroupNorm (32 in MAGVIT-v2); must divide every channel count.
    pub norm_groups: i64,
    /// Epsilon of every GroupNorm (1e-6 in MAGVIT-v2).
    pub norm_eps: f64,
    /// Dropout inside the ResNet blocks (0 in Show-o).
    pub dropout: f64,
    /// LFQ quantiser loss settings.
    pub lfq: LfqConfig,
}

/// Loss multipliers of the lookup-free quantiser (Show-o's `LFQuantizer`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LfqConfig {
    /// Weight of the encoder-side term: commitment = `mean((sg(zq)−z)²) + beta·mean((zq−sg(z))²)`.
    pub beta: f64,
    /// Multiplier of the whole commitment loss (0.1).
    pub commit_multiplier: f64,
    /// Multiplier of the entropy loss `mean per-sample entropy − entropy of the mean` (0.1).
    pub entropy_multiplier: f64,
    /// Distribution the entropy loss is computed on: `"per_bit"` (Show-o / PWM code, default) or
    /// `"codebook"` (softmax over all 2^D codes, MAGVIT-v2 paper; D ≤ 16). See `lfq.rs`.
    pub entropy: EntropyMode,
}

/// Which code distribution the LFQ entropy loss uses.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum EntropyMode {
    /// One two-way distribution per bit; entropies averaged over bits (the public code).
    PerBit,
    /// One distribution over the 2^D codes, `softmax(−‖z − c‖²)`; entropies in nats.
    Codebook,
}

/// The low-resolution dynamic branch Q_l: MAGVIT-v2 structure plus context cross-attention and the
/// 2×2 sequence compression (8×14×13 → 4×7 codes).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LowResConfig {
    /// Encoder/decoder/LFQ sizes of the branch (`image_size` is the low resolution, 128×224).
    pub arch: MagvitConfig,
    /// Side of the square patch merged by the sequence compression (2: 8×14 → 4×7).
    pub patch_size: i64,
    /// Hidden width of the compression MLPs (52→512→512→13 and 13→512→512→52).
    pub mlp_hidden: i64,
    /// Dropout after each hidden SiLU of the compression MLPs (0.005 in the public PWM code).
    pub mlp_dropout: f64,
    /// High-resolution context frames every future frame attends to (2).
    pub context_frames: i64,
    /// Initial cross-attention position embeddings: `"zeros"` (public PWM code, the paper-scale
    /// default) or `"sincos"` (aligned 2-D sinusoids; lets a freshly initialised Q_l use the
    /// context within a few hundred steps, see `posemb.rs`). Loaded weights replace either.
    pub context_pos_init: PosEmbInit,
    /// Score of an aligned query/key position pair under the `sincos` initialisation.
    pub context_pos_peak_logit: f64,
}

/// Both branches of the context-guided tokenizer.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TokenizerConfig {
    /// High-resolution context branch Q_h (Show-o's MAGVIT-v2, frozen by default).
    pub high: MagvitConfig,
    /// Low-resolution dynamic branch Q_l (trainable, own codebook).
    pub low: LowResConfig,
    /// Train Q_h too. False (the paper) freezes it and runs it without autograd.
    pub train_high: bool,
}

impl Default for LfqConfig {
    fn default() -> Self {
        Self { beta: 0.25, commit_multiplier: 0.1, entropy_multiplier: 0.1, entropy: EntropyMode::PerBit }
    }
}

impl Default for MagvitConfig {
    fn default() -> Self {
        Self {
            image_size: [256, 448],
            base_channels: 128,
            image_channels: 3,
            encoder_channel_mult: vec![1, 2, 2, 4, 4],
            encoder_res_blocks: vec![4, 3, 4, 3, 4],
            decoder_channel_mult: vec![1, 1, 2, 2, 4],
            decoder_res_blocks: vec![4, 4, 3, 4, 3],
            latent_channels: 13,
            norm_groups: 32,
            norm_eps: 1e-6,
            dropout: 0.0,
            lfq: LfqConfig::default(),
        }
    }
}

impl Default for LowResConfig {
    fn default() -> Self {
        Self {
            arch: MagvitConfig { image_size: [128, 224], ..MagvitConfig::default() },
            patch_size: 2,
            mlp_hidden: 512,
            mlp_dropout: 0.005,
            context_frames: 2,
            context_pos_init: PosEmbInit::Zeros,
            context_pos_peak_logit: 16.0,
        }
    }
}

impl Default for TokenizerConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl MagvitConfig {
    /// Number of resolution levels (= entries of `encoder_channel_mult`).
    pub fn levels(&self) -> usize {
        self.encoder_channel_mult.len()
    }

    /// Spatial reduction factor `2^(levels-1)` between image and latent grid.
    pub fn factor(&self) -> i64 {
        1 << (self.levels().saturating_sub(1))
    }

    /// Latent grid `[h, w]` = image size / factor (16×28 for 256×448).
    pub fn latent_grid(&self) -> [i64; 2] {
        [self.image_size[0] / self.factor(), self.image_size[1] / self.factor()]
    }

    /// Codebook entries `2^latent_channels`.
    pub fn codebook_size(&self) -> i64 {
        1i64 << self.latent_channels
    }

    /// Channels of the encoder's mid block (and of its last downsample): base · mult[L-1].
    pub fn encoder_mid_channels(&self) -> i64 {
        self.base_channels * self.encoder_channel_mult.last().copied().unwrap_or(1)
    }

    /// Channels of the encoder's last downsample output: base · mult[L-2].
    pub fn encoder_last_down_channels(&self) -> i64 {
        let l = self.levels();
        self.base_channels * self.encoder_channel_mult[l.saturating_sub(2)]
    }

    /// Channels of the decoder's mid block and of its first upsample: base · dmult[L-1].
    pub fn decoder_mid_channels(&self) -> i64 {
        self.base_channels * self.decoder_channel_mult.last().copied().unwrap_or(1)
    }

    /// Checks the sizes; `what` names the config section in the error.
    pub fn validate(&self, what: &str) -> Result<()> {
        let l = self.levels();
        if l < 2 {
            bail!("{what}.encoder_channel_mult must have at least 2 levels (got {l})");
        }
        if self.encoder_res_blocks.len() != l
            || self.decoder_channel_mult.len() != l
            || self.decoder_res_blocks.len() != l
        {
            bail!(
                "{what}: encoder_channel_mult ({l}), encoder_res_blocks ({}), decoder_channel_mult ({}) \
                 and decoder_res_blocks ({}) must have the same length",
                self.encoder_res_blocks.len(),
                self.decoder_channel_mult.len(),
                self.decoder_res_blocks.len()
            );
        }
        if !(1..=30).contains(&self.latent_channels) {
            bail!("{what}.latent_channels must be in 1..=30 (got {})", self.latent_channels);
        }
        if self.lfq.entropy == EntropyMode::Codebook && self.latent_channels > 16 {
            bail!("{what}.lfq.entropy = \"codebook\" needs latent_channels <= 16 (got {})", self.latent_channels);
        }
        if self.base_channels < 1 || self.image_channels < 1 {
            bail!("{what}: base_channels and image_channels must be positive");
        }
        let f = self.factor();
        let [h, w] = self.image_size;
        if h < f || w < f || h % f != 0 || w % f != 0 {
            bail!("{what}.image_size {h}x{w} must be a positive multiple of the factor {f}");
        }
        let widths = self
            .encoder_channel_mult
            .iter()
            .chain(self.decoder_channel_mult.iter())
            .map(|m| self.base_channels * m);
        for c in std::iter::once(self.base_channels).chain(widths) {
            if c < 1 || self.norm_groups < 1 || c % self.norm_groups != 0 {
                bail!("{what}.norm_groups {} must divide every channel count (got {c})", self.norm_groups);
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            bail!("{what}.dropout must be in [0, 1) (got {})", self.dropout);
        }
        Ok(())
    }
}

impl LowResConfig {
    /// Code grid `[h, w]` of one dynamic frame: latent grid / patch size (4×7 for 128×224).
    pub fn code_grid(&self) -> [i64; 2] {
        let [h, w] = self.arch.latent_grid();
        [h / self.patch_size, w / self.patch_size]
    }

    /// Codes per dynamic frame (28).
    pub fn codes_per_frame(&self) -> i64 {
        let [h, w] = self.code_grid();
        h * w
    }
}

impl TokenizerConfig {
    /// Paper scale (docs/MODEL.md §5): Q_h 256×448 → 16×28 = 448 codes, Q_l 128×224 → 4×7 = 28 codes.
    pub fn paper() -> Self {
        Self { high: MagvitConfig::default(), low: LowResConfig::default(), train_high: false }
    }

    /// A tiny variant with the same structure (3 levels, 1 block each, 8 base channels, 6-bit
    /// codebooks): Q_h 32×64 → 8×16 codes, Q_l 16×32 → 4×8 → 2×4 codes. Trains on a CPU in seconds.
    pub fn tiny() -> Self {
        let arch = MagvitConfig {
            image_size: [32, 64],
            base_channels: 8,
            image_channels: 3,
            encoder_channel_mult: vec![1, 2, 2],
            encoder_res_blocks: vec![1, 1, 1],
            decoder_channel_mult: vec![1, 1, 2],
            decoder_res_blocks: vec![1, 1, 1],
            latent_channels: 6,
            norm_groups: 4,
            norm_eps: 1e-6,
            dropout: 0.0,
            lfq: LfqConfig::default(),
        };
        let low = LowResConfig {
            arch: MagvitConfig { image_size: [16, 32], ..arch.clone() },
            patch_size: 2,
            mlp_hidden: 32,
            mlp_dropout: 0.0,
            context_frames: 2,
            context_pos_init: PosEmbInit::Sincos,
            context_pos_peak_logit: 16.0,
        };
        Self { high: arch, low, train_high: false }
    }

    /// Checks every size, including the couplings between the branches (the cross-attention reads
    /// Q_h features with a shared GroupNorm, so their channel counts must equal Q_l's).
    pub fn validate(&self) -> Result<()> {
        self.high.validate("tokenizer.high")?;
        self.low.arch.validate("tokenizer.low.arch")?;
        let (h, l) = (&self.high, &self.low.arch);
        if h.levels() != l.levels() {
            bail!(
                "tokenizer.high and tokenizer.low.arch must have the same number of levels ({} vs {})",
                h.levels(),
                l.levels()
            );
        }
        let pairs = [
            ("encoder last downsample", h.encoder_last_down_channels(), l.encoder_last_down_channels()),
            ("encoder mid", h.encoder_mid_channels(), l.encoder_mid_channels()),
            ("decoder mid / first upsample", h.decoder_mid_channels(), l.decoder_mid_channels()),
        ];
        for (what, ch, cl) in pairs {
            if ch != cl {
                bail!("tokenizer: {what} channels of Q_h ({ch}) and Q_l ({cl}) must be equal for the cross-attention");
            }
        }
        let p = self.low.patch_size;
        let [gh, gw] = l.latent_grid();
        if p < 1 || gh % p != 0 || gw % p != 0 {
            bail!("tokenizer.low.patch_size {p} must divide the Q_l latent grid {gh}x{gw}");
        }
        if self.low.context_pos_init == PosEmbInit::Sincos {
            let widths = [l.encoder_last_down_channels(), l.encoder_mid_channels(), l.decoder_mid_channels()];
            if widths.iter().any(|c| c % 4 != 0) || self.low.context_pos_peak_logit <= 0.0 {
                bail!("tokenizer.low.context_pos_init = \"sincos\" needs attention widths divisible by 4 (got {widths:?}) and a positive context_pos_peak_logit");
            }
        }
        if self.low.mlp_hidden < 1 || self.low.context_frames < 1 {
            bail!("tokenizer.low: mlp_hidden and context_frames must be positive");
        }
        if !(0.0..1.0).contains(&self.low.mlp_dropout) {
            bail!("tokenizer.low.mlp_dropout must be in [0, 1) (got {})", self.low.mlp_dropout);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_sizes_match_model_md() {
        let c = TokenizerConfig::paper();
        c.validate().unwrap();
        assert_eq!(c.high.latent_grid(), [16, 28]);
        assert_eq!(c.high.codebook_size(), 8192);
        assert_eq!(c.high.encoder_mid_channels(), 512);
        assert_eq!(c.low.arch.latent_grid(), [8, 14]);
        assert_eq!(c.low.codes_per_frame(), 28);
        TokenizerConfig::tiny().validate().unwrap();
    }

    #[test]
    fn bad_sizes_are_errors() {
        let mut c = TokenizerConfig::tiny();
        c.low.arch.norm_groups = 3;
        assert!(c.validate().is_err());
        let mut c = TokenizerConfig::tiny();
        c.high.image_size = [30, 64];
        assert!(c.validate().unwrap_err().to_string().contains("image_size"));
    }

    #[test]
    fn toml_round_trip_and_unknown_keys() {
        let c = TokenizerConfig::tiny();
        let s = toml::to_string(&c).unwrap();
        let back: TokenizerConfig = toml::from_str(&s).unwrap();
        assert_eq!(back, c);
        assert!(toml::from_str::<TokenizerConfig>("[high]\nbase_chanels = 3\n").is_err());
    }
}
