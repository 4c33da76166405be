//! Which frames of a clip window the image tokenizer trains on (appendix of the paper: "each
//! sample randomly selects a continuous 30-frame segment, from which 2 frames are randomly
//! chosen as high-resolution context frames. Subsequently, 8 future frames are randomly sampled
//! as low-resolution video inputs").
//!
//! Reading (docs/PAPER-READINGS.md, "Tokenizer windows"): the context frames are distinct
//! frames drawn at random in the window, in time order, not necessarily consecutive, leaving
//! room after the last one for the future frames; the future frames are distinct frames drawn
//! at random among those after the last context frame, in time order. This matches inference,
//! where `pwm tokenize` encodes a frame with the most recent context frames at or before it
//! (one per second in a pretraining sequence: 10 frames apart), so the tokenizer must learn
//! context gaps other than one frame and futures that follow every context frame. Evaluation
//! uses a fixed layout so that its numbers compare across steps.

use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Frame offsets inside a window.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WindowPick {
    /// The context frames, increasing.
    pub context: Vec<usize>,
    /// The future frames, increasing, all after the last context frame.
    pub future: Vec<usize>,
}

impl WindowPick {
    /// A random pick for training draw `draw` (the same draw gives the same pick, so a resumed
    /// run sees the frames it would have). Needs `window ≥ context + future`.
    pub fn random(window: usize, context: usize, future: usize, draw: u64) -> Self {
        debug_assert!(window >= context + future);
        let mut rng = ChaCha8Rng::seed_from_u64(draw);
        // The last context frame may be at most `window - future - 1`, so that `future` frames
        // remain after it; the context frames are a uniform subset of those positions.
        let mut ctx = sample(&mut rng, window - future, context).into_vec();
        ctx.sort_unstable();
        let after = ctx.last().map_or(0, |&c| c + 1);
        let mut fut: Vec<usize> = sample(&mut rng, window - after, future).into_iter().map(|k| after + k).collect();
        fut.sort_unstable();
        Self { context: ctx, future: fut }
    }

    /// The evaluation layout: context first, future frames evenly spaced over the rest.
    pub fn evenly_spaced(window: usize, context: usize, future: usize) -> Self {
        let span = window - context;
        let f = future.max(1);
        let future = (0..future).map(|j| (context + (j * span) / f + span / (2 * f)).min(window - 1)).collect();
        Self { context: (0..context).collect(), future }
    }

    /// Each future frame's distance in frames from the last context frame (the time weight of
    /// the reconstruction loss).
    pub fn distances(&self) -> Vec<f64> {
        let last = self.context.last().copied().unwrap_or(0);
        self.future.iter().map(|&f| (f - last) as f64).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_picks_are_valid_and_differ_from_draw_to_draw() {
        let (w, c, f) = (30, 2, 8);
        let picks: Vec<WindowPick> = (0..200).map(|d| WindowPick::random(w, c, f, d)).collect();
        for p in &picks {
            assert_eq!((p.context.len(), p.future.len()), (c, f));
            assert!(p.context.windows(2).all(|x| x[0] < x[1]), "contexts distinct, in time order: {p:?}");
            assert!(p.future.windows(2).all(|x| x[0] < x[1]), "futures distinct, in time order: {p:?}");
            assert!(p.future[0] > p.context[1] && *p.future.last().unwrap() < w, "futures after the context, in the window: {p:?}");
            assert!(p.distances().iter().all(|&d| d >= 1.0));
        }
        let gaps: std::collections::BTreeSet<usize> = picks.iter().map(|p| p.context[1] - p.context[0]).collect();
        let starts: std::collections::BTreeSet<usize> = picks.iter().map(|p| p.context[0]).collect();
        let futures: std::collections::BTreeSet<Vec<usize>> = picks.iter().map(|p| p.future.clone()).collect();
        assert!(gaps.len() > 5 && gaps.iter().any(|&g| g > 1), "the context gap varies: {gaps:?}");
        assert!(starts.len() > 5, "context positions vary: {starts:?}");
        assert!(futures.len() > 150, "future frames vary from draw to draw");
        // Every context position that leaves room for the futures is reachable.
        let used: std::collections::BTreeSet<usize> = picks.iter().flat_map(|p| p.context.clone()).collect();
        assert_eq!(used, (0..w - f).collect(), "context positions 0..{}", w - f);
        assert_eq!(WindowPick::random(w, c, f, 7), WindowPick::random(w, c, f, 7), "a draw is reproducible");
        assert_ne!(WindowPick::random(w, c, f, 7), WindowPick::random(w, c, f, 8), "another draw, another pick");
        // A window with no slack: everything is fixed.
        assert_eq!(WindowPick::random(4, 2, 2, 9), WindowPick { context: vec![0, 1], future: vec![2, 3] });
    }

    #[test]
    fn evenly_spaced_is_the_fixed_evaluation_layout() {
        let p = WindowPick::evenly_spaced(30, 2, 8);
        assert_eq!(p.context, vec![0, 1]);
        assert_eq!(p.future, vec![3, 6, 10, 13, 17, 20, 24, 27]);
        assert_eq!(p.distances()[0], 2.0);
    }
}
