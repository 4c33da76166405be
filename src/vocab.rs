//! The unified token vocabulary of PWM (docs/MODEL.md §2): text ids, `[PAD]`, the special tokens, the
//! high-resolution (context) image codes, Show-o's mask token and the low-resolution (dynamic)
//! image codes, all in one id space shared by the embedding and lm_head.
//!
//! This file is the ONE place that knows where each kind of token lives. Every other module asks a
//! [`VocabLayout`] for ids instead of hard-coding numbers, so a tiny vocabulary (e.g. 64 text ids,
//! 16 + 16 codes) has the same structure as the paper's 66690-entry one.
//!
//! Layout (offsets derived from [`VocabConfig`]; paper values in parentheses):
//!
//! | ids | meaning |
//! |---|---|
//! | `0 .. T` | text (T = 50295); `<|endoftext|>` (`sot_eot_id`, 50256) doubles as `<|sot|>`/`<|eot|>` |
//! | `T` | `[PAD]` (50295) |
//! | `T+1 .. T+1+S` | specials soi eoi sod eod t2i mmu t2d act lvg (50296..50304) |
//! | `C = T+1+S` ..`C+K` | context code k (50305 + k, K = 8192) |
//! | `C+K` | Show-o's mask token (58497) |
//! | `C+K+1+d` | dynamic code d (58498 + d, D = 8192); total `C+K+1+D` (66690) |
//!
//! The public PWM code deviates in two ways that the `showo_compat_ids` switch reproduces
//! exactly: context code 0 is left as id 0 (instead of 50305), and dynamic code d is put at
//! `58497 + d`, so dynamic code 0 shares its id with the mask token and id 66689 is never used.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// Number of special tokens PWM uses (soi eoi sod eod t2i mmu t2d act lvg).
pub const NUM_NAMED_SPECIALS: u32 = 9;

/// Vocabulary sizes (TOML section `[vocab]`). All ids are derived from these.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct VocabConfig {
    /// Number of text ids of the text tokenizer (Phi-1.5 BPE: 50295). `[PAD]` follows them.
    pub text_vocab_size: u32,
    /// Id of `<|endoftext|>`, used as `<|sot|>` and `<|eot|>` (Phi-1.5: 50256). Must be `< text_vocab_size`.
    pub sot_eot_id: u32,
    /// Number of special-token ids after `[PAD]` (at least 9; extra ones are reserved, unused).
    pub num_specials: u32,
    /// Size of the high-resolution (context) codebook Q_h (8192).
    pub context_codebook_size: u32,
    /// Size of the low-resolution (dynamic) codebook Q_l (8192).
    pub dynamic_codebook_size: u32,
    /// Reproduce the public PWM ids exactly: context code 0 -> id 0 and dynamic code d -> mask id + d.
    pub showo_compat_ids: bool,
}

impl Default for VocabConfig {
    fn default() -> Self {
        Self {
            text_vocab_size: 50295,
            sot_eot_id: 50256,
            num_specials: NUM_NAMED_SPECIALS,
            context_codebook_size: 8192,
            dynamic_codebook_size: 8192,
            showo_compat_ids: false,
        }
    }
}

/// Which special token (in the order of their ids).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Special {
    /// `<|soi|>`: start of a high-resolution (context) image.
    Soi = 0,
    /// `<|eoi|>`: end of a high-resolution image.
    Eoi = 1,
    /// `<|sod|>`: start of a low-resolution (dynamic) frame.
    Sod = 2,
    /// `<|eod|>`: end of a low-resolution frame.
    Eod = 3,
    /// `<|t2i|>`: Show-o text-to-image task token.
    T2i = 4,
    /// `<|mmu|>`: multimodal understanding (captioning) task token.
    Mmu = 5,
    /// `<|t2d|>`: PWM driving task token.
    T2d = 6,
    /// `<|act|>`: action slot token.
    Act = 7,
    /// `<|lvg|>`: Show-o language-guided video generation token.
    Lvg = 8,
}

/// Resolved id layout; cheap to copy. Build it with [`VocabLayout::new`] or the presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VocabLayout {
    text: u32,
    sot_eot: u32,
    specials: u32,
    ctx: u32,
    dyn_: u32,
    compat: bool,
}

impl VocabLayout {
    /// Validates `cfg` and derives the layout.
    pub fn new(cfg: &VocabConfig) -> Result<Self> {
        if cfg.num_specials < NUM_NAMED_SPECIALS {
            bail!("vocab.num_specials = {} but PWM needs at least {NUM_NAMED_SPECIALS}", cfg.num_specials);
        }
        if cfg.sot_eot_id >= cfg.text_vocab_size {
            bail!("vocab.sot_eot_id = {} must be < vocab.text_vocab_size = {}", cfg.sot_eot_id, cfg.text_vocab_size);
        }
        if cfg.context_codebook_size == 0 || cfg.dynamic_codebook_size == 0 {
            bail!("vocab codebook sizes must be > 0 (got context {}, dynamic {})", cfg.context_codebook_size, cfg.dynamic_codebook_size);
        }
        Ok(Self {
            text: cfg.text_vocab_size,
            sot_eot: cfg.sot_eot_id,
            specials: cfg.num_specials,
            ctx: cfg.context_codebook_size,
            dyn_: cfg.dynamic_codebook_size,
            compat: cfg.showo_compat_ids,
        })
    }

    /// The paper's sizes with the clean layout (dynamic code d at 58498 + d; total 66690).
    pub fn paper() -> Self {
        Self::new(&VocabConfig::default()).expect("default vocab config is valid")
    }

    /// The paper's sizes with the public code's ids reproduced exactly (see the module docs).
    pub fn showo_compat() -> Self {
        Self::new(&VocabConfig { showo_compat_ids: true, ..VocabConfig::default() }).expect("valid")
    }

    /// Whether the public-code quirks are on.
    pub fn is_compat(&self) -> bool {
        self.compat
    }
    /// Number of text ids.
    pub fn text_vocab_size(&self) -> u32 {
        self.text
    }
    /// Size of the context (high-resolution) codebook.
    pub fn context_codebook_size(&self) -> u32 {
        self.ctx
    }
    /// Size of the dynamic (low-resolution) codebook.
    pub fn dynamic_codebook_size(&self) -> u32 {
        self.dyn_
    }
    /// Total number of ids = rows of embed_tokens and lm_head.
    pub fn total(&self) -> u32 {
        self.mask_id() + 1 + self.dyn_
    }
    /// Vocabulary of the Show-o-style base model before PWM appends the dynamic rows
    /// (text + pad + specials + context codes + mask token; 58498 at paper scale).
    pub fn base_total(&self) -> u32 {
        self.mask_id() + 1
    }

    /// `[PAD]`.
    pub fn pad(&self) -> u32 {
        self.text
    }
    /// `<|endoftext|>`, used as start of text.
    pub fn sot(&self) -> u32 {
        self.sot_eot
    }
    /// `<|endoftext|>`, used as end of text.
    pub fn eot(&self) -> u32 {
        self.sot_eot
    }
    /// Id of a special token.
    pub fn special(&self, s: Special) -> u32 {
        self.text + 1 + s as u32
    }
    /// `<|soi|>`.
    pub fn soi(&self) -> u32 {
        self.special(Special::Soi)
    }
    /// `<|eoi|>`.
    pub fn eoi(&self) -> u32 {
        self.special(Special::Eoi)
    }
    /// `<|sod|>`.
    pub fn sod(&self) -> u32 {
        self.special(Special::Sod)
    }
    /// `<|eod|>`.
    pub fn eod(&self) -> u32 {
        self.special(Special::Eod)
    }
    /// `<|t2i|>`.
    pub fn t2i(&self) -> u32 {
        self.special(Special::T2i)
    }
    /// `<|mmu|>`.
    pub fn mmu(&self) -> u32 {
        self.special(Special::Mmu)
    }
    /// `<|t2d|>`.
    pub fn t2d(&self) -> u32 {
        self.special(Special::T2d)
    }
    /// `<|act|>`.
    pub fn act(&self) -> u32 {
        self.special(Special::Act)
    }
    /// `<|lvg|>`.
    pub fn lvg(&self) -> u32 {
        self.special(Special::Lvg)
    }
    /// Show-o's mask token (58497).
    pub fn mask_id(&self) -> u32 {
        self.context_offset() + self.ctx
    }

    /// First id of the context-code rows (50305): also the rows PWM copies into the dynamic rows.
    pub fn context_offset(&self) -> u32 {
        self.text + 1 + self.specials
    }
    /// Rows of the context codes in embed_tokens / lm_head (50305..58497).
    pub fn context_range(&self) -> Range<u32> {
        self.context_offset()..self.context_offset() + self.ctx
    }
    /// First id of the dynamic codes: 58498 clean, 58497 (= mask id) in compat mode.
    pub fn dynamic_offset(&self) -> u32 {
        if self.compat {
            self.mask_id()
        } else {
            self.mask_id() + 1
        }
    }
    /// Ids the dynamic codes occupy (argmax over these when forecasting frames).
    pub fn dynamic_range(&self) -> Range<u32> {
        self.dynamic_offset()..self.dynamic_offset() + self.dyn_
    }

    /// Token id of context code `k`; errors when `k` is outside the codebook.
    pub fn context_code(&self, k: u32) -> Result<u32> {
        if k >= self.ctx {
            bail!("context code {k} outside codebook of size {}", self.ctx);
        }
        // Quirk of the public code: code 0 keeps id 0 (it collides with text id 0).
        Ok(if self.compat && k == 0 { 0 } else { self.context_offset() + k })
    }
    /// Token id of dynamic code `d`; errors when `d` is outside the codebook.
    pub fn dynamic_code(&self, d: u32) -> Result<u32> {
        if d >= self.dyn_ {
            bail!("dynamic code {d} outside codebook of size {}", self.dyn_);
        }
        Ok(self.dynamic_offset() + d)
    }
    /// Inverse of [`Self::dynamic_code`]. In compat mode the mask id decodes as code 0.
    pub fn dynamic_code_of(&self, id: u32) -> Option<u32> {
        self.dynamic_range().contains(&id).then(|| id - self.dynamic_offset())
    }
    /// Inverse of [`Self::context_code`]; id 0 in compat mode is ambiguous and decodes as text (None).
    pub fn context_code_of(&self, id: u32) -> Option<u32> {
        self.context_range().contains(&id).then(|| id - self.context_offset())
    }
    /// True for ids of either codebook (and, in compat mode, the shared mask/dynamic-0 id).
    pub fn is_image_token(&self, id: u32) -> bool {
        self.context_range().contains(&id) || self.dynamic_range().contains(&id)
    }
    /// True for text ids (including `<|endoftext|>`).
    pub fn is_text_token(&self, id: u32) -> bool {
        id < self.text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn showo_compat_ids_are_exact() {
        let v = VocabLayout::showo_compat();
        assert_eq!(v.pad(), 50295);
        let specials = [v.soi(), v.eoi(), v.sod(), v.eod(), v.t2i(), v.mmu(), v.t2d(), v.act(), v.lvg()];
        assert_eq!(specials, [50296, 50297, 50298, 50299, 50300, 50301, 50302, 50303, 50304]);
        assert_eq!(v.sot(), 50256);
        assert_eq!(v.context_code(0).unwrap(), 0, "public-code quirk");
        assert_eq!(v.context_code(1).unwrap(), 50306);
        assert_eq!(v.context_code(8191).unwrap(), 58496);
        assert_eq!(v.mask_id(), 58497);
        assert_eq!(v.dynamic_code(0).unwrap(), 58497, "shares the mask id");
        assert_eq!(v.dynamic_code(8191).unwrap(), 66688);
        assert_eq!(v.total(), 66690);
        assert_eq!(v.base_total(), 58498);
        assert_eq!(v.context_range(), 50305..58497);
        assert_eq!(v.dynamic_code_of(58497), Some(0));
        assert_eq!(v.context_code_of(0), None);
        assert!(v.context_code(8192).is_err());
        assert!(v.dynamic_code(8192).is_err());
    }

    #[test]
    fn clean_paper_layout() {
        let v = VocabLayout::paper();
        assert_eq!(v.context_code(0).unwrap(), 50305);
        assert_eq!(v.dynamic_code(0).unwrap(), 58498);
        assert_eq!(v.dynamic_code(8191).unwrap(), 66689);
        assert_eq!(v.total(), 66690);
        assert!(v.is_image_token(50305) && v.is_image_token(66689));
        assert!(!v.is_image_token(58497) && !v.is_image_token(50304) && !v.is_image_token(0));
        assert!(v.is_text_token(50294) && !v.is_text_token(50295));
    }

    #[test]
    fn tiny_layout_is_derived() {
        let cfg = VocabConfig {
            text_vocab_size: 20,
            sot_eot_id: 19,
            num_specials: 9,
            context_codebook_size: 4,
            dynamic_codebook_size: 3,
            showo_compat_ids: false,
        };
        let v = VocabLayout::new(&cfg).unwrap();
        assert_eq!((v.pad(), v.soi(), v.lvg()), (20, 21, 29));
        assert_eq!(v.context_range(), 30..34);
        assert_eq!(v.mask_id(), 34);
        assert_eq!(v.dynamic_range(), 35..38);
        assert_eq!(v.total(), 38);
        assert!(VocabLayout::new(&VocabConfig { num_specials: 3, ..cfg.clone() }).is_err());
        assert!(VocabLayout::new(&VocabConfig { sot_eot_id: 20, ..cfg }).is_err());
    }
}
