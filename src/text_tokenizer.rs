//! Text tokenisation through the Hugging Face `tokenizers` crate.
//!
//! Real runs load Phi-1.5's `tokenizer.json`. The embedded default (the synthetic world) trains a
//! small word-level tokenizer on the world's captions, so the text part of the vocabulary is a
//! few hundred ids and a tiny model can learn it on a CPU. Either way the tokenizer is saved as a
//! `tokenizer.json` next to the data it produced, and the vocabulary layout takes its size.

use anyhow::{anyhow, bail, Result};
use std::collections::HashMap;
use std::path::Path;
use tokenizers::models::wordlevel::WordLevel;
use tokenizers::pre_tokenizers::whitespace::Whitespace;
use tokenizers::Tokenizer;

/// End-of-text token of the trained word-level tokenizers (doubles as `<|sot|>`/`<|eot|>`).
pub const EOT: &str = "<|endoftext|>";
const UNK: &str = "<unk>";

/// A text tokenizer with the ids PWM needs.
pub struct TextTokenizer {
    inner: Tokenizer,
    eot_id: u32,
}

impl TextTokenizer {
    /// Loads a `tokenizer.json` (Phi's, or one this module saved).
    pub fn load(path: &Path) -> Result<Self> {
        let inner = Tokenizer::from_file(path).map_err(|e| anyhow!("cannot load tokenizer {}: {e}", path.display()))?;
        let eot_id = inner.token_to_id(EOT).ok_or_else(|| anyhow!("tokenizer {} has no {EOT} token", path.display()))?;
        Ok(Self { inner, eot_id })
    }

    /// A word-level tokenizer over the words (and punctuation marks) of `corpus`, keeping the
    /// `max_words` most frequent (ties broken alphabetically, so the result is deterministic).
    pub fn train_word_level<'a>(corpus: impl IntoIterator<Item = &'a str>, max_words: usize) -> Result<Self> {
        let mut counts: HashMap<String, u64> = HashMap::new();
        for line in corpus {
            for w in split_words(line) {
                *counts.entry(w).or_default() += 1;
            }
        }
        let mut words: Vec<(String, u64)> = counts.into_iter().collect();
        words.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        words.truncate(max_words);
        let mut vocab: HashMap<String, u32> = HashMap::new();
        for w in [UNK, EOT] {
            let id = vocab.len() as u32;
            vocab.insert(w.to_string(), id);
        }
        for (w, _) in words {
            let id = vocab.len() as u32;
            vocab.entry(w).or_insert(id);
        }
        let model = WordLevel::builder().vocab(vocab.into_iter().collect()).unk_token(UNK.into()).build().map_err(|e| anyhow!("building word-level tokenizer: {e}"))?;
        let mut inner = Tokenizer::new(model);
        inner.with_pre_tokenizer(Some(Whitespace {}));
        inner.with_decoder(Some(tokenizers::decoders::wordpiece::WordPiece::default()));
        let eot_id = inner.token_to_id(EOT).expect("inserted above");
        Ok(Self { inner, eot_id })
    }

    /// Saves as `tokenizer.json`.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.inner.save(path, false).map_err(|e| anyhow!("cannot save tokenizer {}: {e}", path.display()))
    }

    pub fn vocab_size(&self) -> u32 {
        self.inner.get_vocab_size(true) as u32
    }

    pub fn eot_id(&self) -> u32 {
        self.eot_id
    }

    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        Ok(self.inner.encode(text, false).map_err(|e| anyhow!("tokenizing {text:?}: {e}"))?.get_ids().to_vec())
    }

    /// Whether `other` maps every token to the same id (shards tokenised by the two agree).
    pub fn same_ids(&self, other: &TextTokenizer) -> bool {
        self.eot_id == other.eot_id && self.inner.get_vocab(true) == other.inner.get_vocab(true)
    }

    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.inner.decode(ids, true).map_err(|e| anyhow!("decoding {} ids: {e}", ids.len()))
    }
}

/// Words and punctuation marks, as the `Whitespace` pre-tokenizer splits them.
fn split_words(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut word = String::new();
    for c in line.chars() {
        if c.is_alphanumeric() || c == '_' {
            word.push(c);
            continue;
        }
        if !word.is_empty() {
            out.push(std::mem::take(&mut word));
        }
        if !c.is_whitespace() {
            out.push(c.to_string());
        }
    }
    if !word.is_empty() {
        out.push(word);
    }
    out
}

/// Checks that a layout's text part can hold this tokenizer.
pub fn check_fits(tok: &TextTokenizer, text_vocab_size: u32, sot_eot_id: u32, file: &Path) -> Result<()> {
    if tok.vocab_size() > text_vocab_size {
        bail!("{}: tokenizer has {} ids, the vocabulary layout reserves {text_vocab_size} for text", file.display(), tok.vocab_size());
    }
    if tok.eot_id() != sot_eot_id {
        bail!("{}: tokenizer's {EOT} is id {}, the vocabulary layout says {sot_eot_id}", file.display(), tok.eot_id());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trained_tokenizer_round_trips_and_saves() {
        let corpus = ["The ego vehicle turns left.", "A truck ahead brakes; the ego vehicle slows down."];
        let t = TextTokenizer::train_word_level(corpus, 100).unwrap();
        let ids = t.encode("the ego vehicle slows down.").unwrap();
        assert_eq!(ids.len(), 6);
        assert!(ids.iter().all(|&i| i > 1), "no unknown words: {ids:?}");
        assert_eq!(t.decode(&ids).unwrap(), "the ego vehicle slows down.");
        assert_eq!(t.encode("zebra").unwrap(), vec![0], "unknown word -> <unk>");
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("tokenizer.json");
        t.save(&p).unwrap();
        let back = TextTokenizer::load(&p).unwrap();
        assert_eq!(back.encode("the ego vehicle").unwrap(), t.encode("the ego vehicle").unwrap());
        assert_eq!(back.vocab_size(), t.vocab_size());
        assert_eq!(back.eot_id(), 1);
        assert!(back.same_ids(&t));
        assert!(!TextTokenizer::train_word_level(["The ego vehicle stops."], 100).unwrap().same_ids(&t));
    }
}
