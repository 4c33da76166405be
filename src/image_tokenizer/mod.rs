//! PWM's two-branch context-guided VQ tokenizer (docs/MODEL.md §5).
//!
//! - [`magvit`]: Show-o's MAGVIT-v2 (encoder, decoder, LFQ), the frozen high-resolution context
//!   branch Q_h: 256×448 → 16×28 = 448 codes of an 8192-entry implicit codebook.
//! - [`lowres`]: the trainable low-resolution dynamic branch Q_l: 128×224 → 8×14 latent, attending
//!   to Q_h features of two context frames, compressed 2×2 → 4×7 = 28 codes.
//! - [`context`]: [`ContextTokenizer`], both branches with their own VarStores, and the
//!   encode/decode API (`encode_context`, `encode_dynamic`, `decode_dynamic`, `decode_context`).
//! - [`losses`], [`perceptual`], [`discriminator`]: the VQ-GAN schedule's losses.
//! - [`quality`]: reconstruction quality: PSNR, SSIM, codebook usage / perplexity. [`bench`]: the calls `pwm bench tokenizer` times.
//! - [`weights`]: PyTorch-layout safetensors loading (Show-o and PWM key names).
//! - [`posemb`]: initial values of the cross-attention position embeddings.
//!
//! Images are float in [−1, 1], `[B, 3, H, W]`; codes are int64 `[B, N]`, row-major on the grid.
#![allow(non_snake_case)] // shape-suffixed tensor names (`x_BCHW`) are the house style

pub mod bench;
pub mod blocks;
pub mod config;
pub mod context;
pub mod discriminator;
pub mod layers;
pub mod lfq;
pub mod losses;
pub mod lowres;
pub mod magvit;
pub mod perceptual;
pub mod posemb;
pub mod quality;
pub mod weights;

pub use bench::{Branch, TokenizerBench};
pub use config::{EntropyMode, LfqConfig, LowResConfig, MagvitConfig, PosEmbInit, TokenizerConfig};
pub use context::{ContextEncoding, ContextTokenizer, DecoderContext, EncoderContext, TrainForward};
pub use discriminator::{DiscNorm, DiscriminatorConfig, PatchDiscriminator};
pub use lfq::{Lfq, LfqOutput};
pub use losses::{DiscLossTerms, LossConfig, LossTerms, PerceptualKind, TokenizerLoss};
pub use lowres::{LowEncoding, LowResBranch};
pub use magvit::{DecoderFeatures, EncoderFeatures, HighEncoding, MagvitV2};
pub use quality::{codebook_stats, psnr, ssim, CodebookStats};
pub use weights::{load_safetensors, LoadReport};
