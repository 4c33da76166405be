//! The task mix of pretraining (3:1:1 video : captioning : text, by batch): which task each
//! micro-batch belongs to, as a deterministic cycle whose cursor goes into the checkpoint.
//!
//! Every rank follows the same cycle, so a micro-batch has one task on all ranks (equal shapes,
//! balanced collectives). The cycle interleaves tasks as evenly as possible (for 3:1:1:
//! video, caption, video, text, video) rather than running them in blocks, so the loss of each
//! task is seen every few micro-batches.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// A weighted cycle of tasks (`T` names them: an enum of the schedule's tasks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskMix<T> {
    pub cycle: Vec<T>,
    /// Micro-batches consumed so far.
    pub cursor: u64,
}

impl<T: Copy> TaskMix<T> {
    /// Builds the cycle from integer weights, e.g. `[(Video, 3), (Caption, 1), (Text, 1)]`.
    pub fn new(weights: &[(T, u32)]) -> Result<Self> {
        let total: u32 = weights.iter().map(|(_, w)| w).sum();
        if total == 0 {
            bail!("task mix has no task with a positive weight");
        }
        // Smooth weighted round-robin (as nginx balances upstreams): deterministic and even.
        let mut current: Vec<i64> = vec![0; weights.len()];
        let mut cycle = Vec::with_capacity(total as usize);
        for _ in 0..total {
            for (c, (_, w)) in current.iter_mut().zip(weights) {
                *c += *w as i64;
            }
            let best = (0..weights.len()).max_by_key(|&i| (current[i], std::cmp::Reverse(i))).expect("non-empty");
            current[best] -= total as i64;
            cycle.push(weights[best].0);
        }
        Ok(Self { cycle, cursor: 0 })
    }

    /// The task of the next micro-batch; advances the cursor.
    pub fn next_task(&mut self) -> T {
        let i = (self.cursor % self.cycle.len() as u64) as usize;
        self.cursor += 1;
        self.cycle[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_one_one_interleaves_and_keeps_ratio() {
        let mut m = TaskMix::new(&[("video", 3), ("caption", 1), ("text", 1)]).unwrap();
        assert_eq!(m.cycle, ["video", "caption", "video", "text", "video"]);
        let got: Vec<&str> = (0..500).map(|_| m.next_task()).collect();
        assert_eq!(got.iter().filter(|t| **t == "video").count(), 300);
        assert_eq!(got.iter().filter(|t| **t == "text").count(), 100);
        assert!(TaskMix::new(&[("a", 0)]).is_err());
    }
}
