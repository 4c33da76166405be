//! Sequences of the two language tasks of pretraining (docs/MODEL.md §3, §6), Show-o style:
//!
//! - captioning: `<|mmu|> <|soi|> codes <|eoi|> <|sot|> caption <|eot|>`; everything up to
//!   `<|eoi|>` is one bidirectional prefix (visible to every row), the text is causal, and the
//!   caption plus `<|eot|>` are supervised;
//! - text-only language modelling: `<|sot|> text <|eot|>`, causal, every token supervised.
//!
//! Text labels follow the Hugging Face convention (label = own id; the loss shifts by one).

use crate::sequence::builder::SampleBuilder;
use crate::sequence::Sample;
use crate::vocab::VocabLayout;
use anyhow::{bail, Context, Result};

/// Checks that every id is a text id of `layout`.
fn check_text(layout: &VocabLayout, text: &[u32], what: &str) -> Result<()> {
    if let Some((i, &t)) = text.iter().enumerate().find(|(_, &t)| !layout.is_text_token(t)) {
        bail!("{what}: token {i} = {t} is not a text id (text vocabulary is 0..{})", layout.text_vocab_size());
    }
    Ok(())
}

/// Image captioning sample from context codes and caption text ids (without sot/eot).
pub fn build_caption_sample(layout: &VocabLayout, image_codes: &[u32], caption: &[u32]) -> Result<Sample> {
    check_text(layout, caption, "caption")?;
    let mut ids = vec![layout.mmu(), layout.soi()];
    for &c in image_codes {
        ids.push(layout.context_code(c).context("caption image")?);
    }
    ids.push(layout.eoi());
    let mut b = SampleBuilder::new(layout);
    b.push_block(&ids);
    b.push_causal(&[layout.sot()], false);
    b.push_causal(caption, true);
    b.push_causal(&[layout.eot()], true);
    Ok(b.finish())
}

/// Text-only language-modelling sample from text ids (without sot/eot).
pub fn build_text_sample(layout: &VocabLayout, text: &[u32]) -> Result<Sample> {
    check_text(layout, text, "text")?;
    let mut b = SampleBuilder::new(layout);
    b.push_causal(&[layout.sot()], true);
    b.push_causal(text, true);
    b.push_causal(&[layout.eot()], true);
    Ok(b.finish())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::IGNORE_INDEX;

    #[test]
    fn caption_layout() {
        let v = VocabLayout::paper();
        let s = build_caption_sample(&v, &[0, 1], &[11, 12]).unwrap();
        assert_eq!(s.ids, vec![50301, 50296, 50305, 50306, 50297, 50256, 11, 12, 50256]);
        let x = IGNORE_INDEX;
        assert_eq!(s.text_labels, vec![x, x, x, x, x, x, 11, 12, 50256]);
        // Prefix (5 tokens) bidirectional, text causal after it.
        assert_eq!(s.attn.horizon, vec![5, 5, 5, 5, 5, 6, 7, 8, 9]);
        assert!(build_caption_sample(&v, &[0], &[50300]).is_err());
    }

    #[test]
    fn text_layout() {
        let v = VocabLayout::paper();
        let s = build_text_sample(&v, &[5, 6]).unwrap();
        assert_eq!(s.ids, vec![50256, 5, 6, 50256]);
        assert_eq!(s.text_labels, s.ids);
        assert_eq!(s.attn.horizon, vec![1, 2, 3, 4]);
        assert!(s.frame_labels.iter().all(|&l| l == IGNORE_INDEX));
    }
}
