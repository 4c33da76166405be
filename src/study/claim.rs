//! A claim of the paper ("forecasting helps planning", "DFL beats CE", "pretraining beats none")
//! checked on paired per-scene values: the mean difference `better − worse` with its 95 %
//! paired bootstrap interval (`stats::difference`), and a verdict read off that interval. Shared
//! by `pwm study`'s table and `pwm demo`'s report, so both say the same thing in the same words.

use super::stats::{difference, Estimate};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

/// What the interval of ΔL2 (`better − worse`; negative is the claim's direction) says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The whole interval is below 0.
    Held,
    /// The whole interval is above 0: the effect points the other way.
    NotHeld,
    /// The interval contains 0: this run cannot tell.
    Inconclusive,
}

impl Verdict {
    /// The verdict of a difference `better − worse` where lower is better.
    pub fn of(diff: &Estimate) -> Self {
        if diff.hi < 0.0 {
            Self::Held
        } else if diff.lo > 0.0 {
            Self::NotHeld
        } else {
            Self::Inconclusive
        }
    }

    pub fn word(self) -> &'static str {
        match self {
            Self::Held => "held",
            Self::NotHeld => "not held",
            Self::Inconclusive => "inconclusive",
        }
    }
}

/// A claim checked on paired values.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Claim {
    pub claim: String,
    pub better: String,
    pub worse: String,
    /// L2 (m) and collision (%) of `better` minus `worse`.
    pub l2_diff: Option<Estimate>,
    pub collision_diff: Option<Estimate>,
    /// Read off `l2_diff` (None: no finite paired values): the claim's verdict.
    pub verdict: Option<Verdict>,
    /// The same rule on `collision_diff`, reported beside it: the paper's own evidence for
    /// forecasting is mostly collisions (its horizon-5 row has a worse L2 and fewer collisions
    /// than horizon 0), so a study shows both rather than L2 alone.
    #[serde(default)]
    pub collision_verdict: Option<Verdict>,
}

/// Seeds × scenes tables of one metric for the two sides of a claim.
pub type Paired<'a> = (&'a [Vec<f64>], &'a [Vec<f64>]);

/// Checks `claim` on paired L2 and collision tables (the same seeds and scenes on both sides).
pub fn check(claim: &str, better: &str, worse: &str, l2: Paired, collision: Paired, resamples: usize) -> Claim {
    let l2_diff = difference(l2.0, l2.1, resamples, 1);
    let collision_diff = difference(collision.0, collision.1, resamples, 1);
    Claim {
        claim: claim.into(),
        better: better.into(),
        worse: worse.into(),
        verdict: l2_diff.as_ref().map(Verdict::of),
        collision_verdict: collision_diff.as_ref().map(Verdict::of),
        l2_diff,
        collision_diff,
    }
}

impl Claim {
    /// One Markdown sentence: the verdict in bold, then the differences with their intervals.
    pub fn sentence(&self) -> String {
        let Some(l2) = self.l2_diff else {
            return format!("**{}: not measured** ({} vs {}: no paired scores).", self.claim, self.better, self.worse);
        };
        let v = self.verdict.unwrap_or(Verdict::Inconclusive);
        let why = match v {
            Verdict::Held => "the whole interval is below 0",
            Verdict::NotHeld => "the whole interval is above 0: the other way round",
            Verdict::Inconclusive => "the interval contains 0",
        };
        let mut s = format!("**{}: {}** — ΔL2 ({} − {}) = {} m ({why})", self.claim, v.word(), self.better, self.worse, l2.show(3));
        if let (Some(c), Some(cv)) = (self.collision_diff, self.collision_verdict) {
            let _ = write!(s, "; Δcollision = {} % (on collisions: {})", c.show(3), cv.word());
        }
        let _ = write!(s, "; {} paired values.", l2.n);
        s
    }
}

/// The sentence of a claim the run did not test.
pub fn untested(claim: &str, why: &str) -> String {
    format!("**{claim}: not tested in the demo** (see `pwm study`): {why}")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Per-scene L2 of a planner over 40 fixed scenes, and the other side shifted by `shift`
    /// plus a scene-dependent wobble of ±`wobble`.
    fn sides(shift: f64, wobble: f64) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let a: Vec<f64> = (0..40).map(|k| 0.5 + (k % 7) as f64 * 0.1).collect();
        let b: Vec<f64> = a.iter().enumerate().map(|(k, x)| x + shift + if k % 2 == 0 { wobble } else { -wobble }).collect();
        (vec![a], vec![b])
    }

    #[test]
    fn verdicts_follow_the_interval_of_the_paired_difference() {
        // Collisions: better has fewer on every scene, so that verdict is "held" throughout,
        // independently of L2's.
        let collision = (vec![vec![0.0; 40]], vec![vec![4.0; 40]]);
        let cases = [
            // better is 0.2 m lower on every scene: held.
            (sides(0.2, 0.05), Verdict::Held, "held"),
            // better is 0.2 m higher: not held.
            (sides(-0.2, 0.05), Verdict::NotHeld, "not held"),
            // a mean shift of 0.01 m under a ±0.5 m wobble: the interval straddles 0.
            (sides(0.01, 0.5), Verdict::Inconclusive, "inconclusive"),
        ];
        for ((a, b), want, word) in cases {
            let c = check("forecasting helps planning", "with", "without", (&a, &b), (&collision.0, &collision.1), 500);
            let l2 = c.l2_diff.unwrap();
            assert_eq!(c.verdict, Some(want), "{l2:?}");
            assert!(l2.lo <= l2.mean && l2.mean <= l2.hi, "{l2:?}");
            if want == Verdict::Inconclusive {
                assert!(l2.lo < 0.0 && l2.hi > 0.0, "{l2:?}");
            }
            let s = c.sentence();
            assert!(s.starts_with(&format!("**forecasting helps planning: {word}**")), "{s}");
            assert!(s.contains(&l2.show(3)) && s.contains("with − without") && s.contains("40 paired values"), "{s}");
            assert_eq!(c.collision_verdict, Some(Verdict::Held));
            assert!(s.contains("(on collisions: held)"), "{s}");
        }
        // Ragged or empty sides: no verdict, said so.
        let c = check("x", "a", "b", (&[vec![1.0, 2.0]], &[vec![1.0]]), (&[], &[]), 200);
        assert!(c.verdict.is_none() && c.sentence().contains("not measured"), "{c:?}");
        assert!(untested("DFL beats CE", "one loss only").starts_with("**DFL beats CE: not tested in the demo** (see `pwm study`): one loss only"));
    }
}
