//! Model sizes of the benchmarks and the FLOP counts behind TFLOP/s and MFU.
//!
//! One formula for pwm and the PyTorch reference (`benches/reference/pwm_reference.py` computes
//! the same):
//! - training, per token: `6 · N + 12 · layers · hidden · L` — N the parameters that take part
//!   in matrix products (all but the token-embedding table, whose lookup is not one), L the
//!   sequence length; the attention term counts the full L × L score and value products
//!   (Megatron's convention), although the block mask hides about half of them;
//! - inference (forward only), per processed token: `2 · N + 4 · layers · hidden · K`, K the
//!   number of keys the token attends over (cache included).

use super::Size;
use crate::model::PhiConfig;
use crate::vocab::{VocabConfig, VocabLayout};
use tch::Tensor;

/// The vocabulary layout of a size: the paper's 66690 ids, or a small one (512 text ids, 512 +
/// 512 codes, 1547 ids) for the tiny model.
pub fn layout(size: Size) -> VocabLayout {
    match size {
        Size::Paper => VocabLayout::paper(),
        Size::Tiny => VocabLayout::new(&VocabConfig { text_vocab_size: 512, sot_eot_id: 511, context_codebook_size: 512, dynamic_codebook_size: 512, ..VocabConfig::default() })
            .expect("tiny vocabulary is valid"),
    }
}

/// The transformer of a size: the paper's (2048 / 24 / 32 / 8192) or a tiny one (64 / 2 / 4 / 256).
pub fn model_config(size: Size) -> PhiConfig {
    let vocab = layout(size).total() as i64;
    match size {
        Size::Paper => PhiConfig { vocab_size: vocab, ..PhiConfig::paper() },
        Size::Tiny => PhiConfig { vocab_size: vocab, hidden_size: 64, num_layers: 2, num_heads: 4, intermediate_size: 256, rotary_dim: 8, ..PhiConfig::paper() },
    }
}

/// Parameter counts: (all, the ones in matrix products = all but `model.embed_tokens.weight`).
pub fn param_counts(named: &[(String, Tensor)]) -> (i64, i64) {
    let all: i64 = named.iter().map(|(_, t)| t.numel() as i64).sum();
    let embed: i64 = named.iter().filter(|(n, _)| n == "model.embed_tokens.weight").map(|(_, t)| t.numel() as i64).sum();
    (all, all - embed)
}

/// Training FLOPs per token (forward + backward) at sequence length `seq_len`.
pub fn train_flops_per_token(cfg: &PhiConfig, matmul_params: i64, seq_len: i64) -> f64 {
    6.0 * matmul_params as f64 + 12.0 * (cfg.num_layers * cfg.hidden_size * seq_len) as f64
}

/// Forward FLOPs of `tokens` tokens that attend over `keys` keys each on average.
pub fn forward_flops(cfg: &PhiConfig, matmul_params: i64, tokens: f64, keys: f64) -> f64 {
    tokens * (2.0 * matmul_params as f64 + 4.0 * (cfg.num_layers * cfg.hidden_size) as f64 * keys)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_formula() {
        assert_eq!(layout(Size::Paper).total(), 66690);
        assert_eq!(layout(Size::Tiny).total(), 1547);
        let c = model_config(Size::Tiny);
        c.validate().unwrap();
        assert_eq!(c.vocab_size, 1547);
        let f = train_flops_per_token(&PhiConfig::paper(), 1_000, 10);
        assert_eq!(f, 6000.0 + 12.0 * 24.0 * 2048.0 * 10.0);
    }
}
