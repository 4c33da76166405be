//! Which sample each rank reads: a stream of epochs, each a permutation that depends only on
//! (seed, epoch), consumed W·B entries per step.
//!
//! The position is ONE global cursor into that stream (samples consumed by all ranks together).
//! Step with cursor c gives rank r the entries [c + r·B, c + (r+1)·B): the ranks' slices are
//! disjoint, and over an epoch their union is exactly the epoch (a batch that crosses an epoch
//! boundary takes the tail of one permutation and the head of the next). Because the cursor does
//! not depend on the world size, a checkpoint saved with N ranks resumes on M ranks at the same
//! place in the data.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Deterministic shuffled order over `len` samples.
#[derive(Debug, Clone)]
pub struct EpochSampler {
    pub len: u64,
    pub seed: u64,
    pub shuffle: bool,
    cached_epoch: Option<(u64, Vec<u64>)>,
}

/// The resumable position of a stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamPosition {
    /// Samples consumed by all ranks together since the start.
    pub cursor: u64,
}

impl StreamPosition {
    pub fn epoch(&self, len: u64) -> u64 {
        self.cursor / len.max(1)
    }
}

impl EpochSampler {
    pub fn new(len: u64, seed: u64, shuffle: bool) -> Self {
        Self { len, seed, shuffle, cached_epoch: None }
    }

    /// The permutation of epoch `epoch`.
    pub fn order(&mut self, epoch: u64) -> &[u64] {
        if self.cached_epoch.as_ref().map(|(e, _)| *e) != Some(epoch) {
            let mut order: Vec<u64> = (0..self.len).collect();
            if self.shuffle {
                let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                order.shuffle(&mut rng);
            }
            self.cached_epoch = Some((epoch, order));
        }
        &self.cached_epoch.as_ref().expect("just set").1
    }

    /// Sample index at global stream position `pos`.
    pub fn at(&mut self, pos: u64) -> u64 {
        let (epoch, offset) = (pos / self.len, (pos % self.len) as usize);
        self.order(epoch)[offset]
    }

    /// The sample indices of `rank` for the step that starts at `cursor` with per-rank batch `b`.
    pub fn rank_batch(&mut self, cursor: u64, rank: usize, b: usize) -> Vec<u64> {
        let start = cursor + (rank * b) as u64;
        (start..start + b as u64).map(|p| self.at(p)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    #[test]
    fn same_seed_same_order_different_epochs_differ() {
        let mut a = EpochSampler::new(50, 7, true);
        let mut b = EpochSampler::new(50, 7, true);
        assert_eq!(a.order(0).to_vec(), b.order(0).to_vec());
        assert_ne!(a.order(0).to_vec(), a.order(1).to_vec());
        let mut sorted = a.order(3).to_vec();
        sorted.sort();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
    }

    #[test]
    fn rank_slices_are_disjoint_and_cover_the_epoch() {
        for world in [1usize, 2, 3, 4] {
            let (n, b) = (24u64, 2usize);
            let mut s = EpochSampler::new(n, 1, true);
            let mut seen = Vec::new();
            let mut cursor = 0;
            while cursor < n {
                let mut step = BTreeSet::new();
                for r in 0..world {
                    for i in s.rank_batch(cursor, r, b) {
                        assert!(step.insert(i), "world {world}: sample {i} twice in one step");
                        seen.push(i);
                    }
                }
                cursor += (world * b) as u64;
            }
            seen.truncate(n as usize);
            let set: BTreeSet<u64> = seen.iter().copied().collect();
            assert_eq!(set.len(), n as usize, "world {world}: union is not the epoch");
        }
    }
}
