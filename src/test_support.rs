//! Helpers shared by the unit tests.

use crate::model::{Phi, PhiConfig};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::VarStore;
use tch::Tensor;

/// Overwrites every variable of `vs` from a ChaCha stream of `seed`, in name order: matrices
/// uniform with standard deviation `std`, LayerNorm weights 1 + U (std 0.1), every other vector
/// (biases, LayerNorm biases) U (std 0.1), so that a wrongly wired parameter shows up.
///
/// Why not `tch::manual_seed` and libtorch's initialisers: the test threads share libtorch's
/// global generator, so a test that draws from it after seeding gets whatever is left by the
/// tests running beside it, and weight-dependent assertions turn flaky.
pub fn reseed_variables(vs: &VarStore, seed: u64, std: f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    // A uniform draw on ±√3·s has standard deviation s.
    let mut draw = |n: i64, s: f64, offset: f64| -> Vec<f32> {
        let bound = 3f64.sqrt() * s;
        (0..n).map(|_| (offset + rng.gen_range(-bound..bound)) as f32).collect()
    };
    tch::no_grad(|| {
        for (name, mut t) in vars {
            let size = t.size();
            let vals = if size.len() >= 2 {
                draw(t.numel() as i64, std, 0.0)
            } else if name.contains("norm") && name.ends_with("weight") {
                draw(t.numel() as i64, 0.1, 1.0)
            } else {
                draw(t.numel() as i64, 0.1, 0.0)
            };
            let values = Tensor::from_slice(&vals).view(size.as_slice()).to_kind(t.kind());
            t.copy_(&values);
        }
    });
}

/// A two-layer Phi of width `hidden` with `heads` heads, an FFN of 2·hidden and a rotary
/// dimension of 4: the shape the unit tests share (Phi-1.5's structure, qk-LayerNorm included).
pub fn tiny_phi_config(vocab: i64, hidden: i64, heads: i64, max_positions: i64) -> PhiConfig {
    PhiConfig {
        vocab_size: vocab,
        hidden_size: hidden,
        num_layers: 2,
        num_heads: heads,
        intermediate_size: 2 * hidden,
        rotary_dim: 4,
        max_position_embeddings: max_positions,
        ..PhiConfig::paper()
    }
}

/// A Phi of `cfg` on the CPU with weights from [`reseed_variables`] (`seed`, `std`).
pub fn seeded_phi(cfg: &PhiConfig, seed: u64, std: f64) -> (VarStore, Phi) {
    let vs = VarStore::new(tch::Device::Cpu);
    let phi = Phi::new(&vs.root(), cfg).expect("a valid test config");
    reseed_variables(&vs, seed, std);
    (vs, phi)
}
