//! Means with 95 % bootstrap intervals over scenes and seeds.
//!
//! The values of one cell form a seeds × scenes table (every cell is scored on the same held-out
//! scenes). A resample draws seeds with replacement and, independently, scenes with replacement,
//! and takes the mean of the drawn rows and columns: the interval then covers both the
//! training-run noise (seeds) and the choice of test scenes. A difference between two cells
//! resamples the same scenes and seeds for both (paired), which is what a claim such as "DFL
//! beats CE" needs.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A mean and its 95 % percentile-bootstrap interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
    /// Values averaged (seeds × scenes with a finite value).
    pub n: usize,
}

impl Estimate {
    /// `mean [lo, hi]` with `digits` decimals.
    pub fn show(&self, digits: usize) -> String {
        format!("{:.d$} [{:.d$}, {:.d$}]", self.mean, self.lo, self.hi, d = digits)
    }
}

/// Mean over the finite entries of the drawn rows and columns.
fn drawn_mean(v: &[Vec<f64>], rows: &[usize], cols: &[usize]) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for &r in rows {
        for &c in cols {
            let x = v[r][c];
            if x.is_finite() {
                sum += x;
                n += 1;
            }
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// The estimate of a statistic `stat(rows, cols)` of seeds × scenes tables with `seeds` rows and
/// `scenes` columns; None when no value is finite.
fn bootstrap(seeds: usize, scenes: usize, resamples: usize, seed: u64, stat: impl Fn(&[usize], &[usize]) -> Option<f64>) -> Option<Estimate> {
    let all_r: Vec<usize> = (0..seeds).collect();
    let all_c: Vec<usize> = (0..scenes).collect();
    let mean = stat(&all_r, &all_c)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut draws: Vec<f64> = (0..resamples)
        .filter_map(|_| {
            let r: Vec<usize> = (0..seeds).map(|_| rng.gen_range(0..seeds)).collect();
            let c: Vec<usize> = (0..scenes).map(|_| rng.gen_range(0..scenes)).collect();
            stat(&r, &c)
        })
        .collect();
    draws.sort_by(f64::total_cmp);
    let q = |p: f64| draws[((p * (draws.len() - 1) as f64).round() as usize).min(draws.len() - 1)];
    Some(Estimate { mean, lo: q(0.025), hi: q(0.975), n: 0 })
}

fn shape(v: &[Vec<f64>]) -> (usize, usize) {
    (v.len(), v.first().map_or(0, Vec::len))
}

/// Mean of a seeds × scenes table with its interval (None without finite values).
pub fn estimate(v: &[Vec<f64>], resamples: usize, seed: u64) -> Option<Estimate> {
    let (s, c) = shape(v);
    if s == 0 || c == 0 || v.iter().any(|r| r.len() != c) {
        return None;
    }
    let n = v.iter().flatten().filter(|x| x.is_finite()).count();
    bootstrap(s, c, resamples, seed, |r, k| drawn_mean(v, r, k)).map(|e| Estimate { n, ..e })
}

/// Mean of `a − b` (paired: the same seeds and scenes drawn for both) with its interval.
pub fn difference(a: &[Vec<f64>], b: &[Vec<f64>], resamples: usize, seed: u64) -> Option<Estimate> {
    let (s, c) = shape(a);
    if shape(b) != (s, c) || s == 0 || c == 0 {
        return None;
    }
    let n = a.iter().flatten().zip(b.iter().flatten()).filter(|(x, y)| x.is_finite() && y.is_finite()).count();
    bootstrap(s, c, resamples, seed, |r, k| Some(drawn_mean(a, r, k)? - drawn_mean(b, r, k)?)).map(|e| Estimate { n, ..e })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interval_covers_the_mean_and_shrinks_with_more_scenes() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let table = |scenes: usize, rng: &mut ChaCha8Rng| -> Vec<Vec<f64>> { (0..3).map(|_| (0..scenes).map(|_| 1.0 + rng.gen_range(-0.5..0.5)).collect()).collect() };
        let small = estimate(&table(20, &mut rng), 500, 0).unwrap();
        let large = estimate(&table(500, &mut rng), 500, 0).unwrap();
        for e in [small, large] {
            assert!(e.lo <= e.mean && e.mean <= e.hi, "{e:?}");
            assert!((e.mean - 1.0).abs() < 0.15, "{e:?}");
        }
        assert!(large.hi - large.lo < 0.5 * (small.hi - small.lo), "{small:?} vs {large:?}");
        assert_eq!(large.n, 1500);
        // A constant table has a zero-width interval; NaNs (missing values) are skipped.
        let c = estimate(&[vec![2.0, 2.0, f64::NAN]], 200, 0).unwrap();
        assert_eq!((c.mean, c.lo, c.hi, c.n), (2.0, 2.0, 2.0, 2));
        assert!(estimate(&[vec![f64::NAN]], 200, 0).is_none());
        assert!(estimate(&[vec![1.0], vec![1.0, 2.0]], 200, 0).is_none(), "ragged table");
    }

    #[test]
    fn paired_difference_sees_a_shift_that_scene_noise_hides() {
        // Scenes vary a lot (0 … 10), b is a plus 0.1 everywhere: the per-cell intervals overlap,
        // the paired difference is exactly −0.1.
        let a: Vec<Vec<f64>> = vec![(0..50).map(|k| (k % 10) as f64).collect()];
        let b: Vec<Vec<f64>> = vec![a[0].iter().map(|x| x + 0.1).collect()];
        let (ea, eb) = (estimate(&a, 300, 0).unwrap(), estimate(&b, 300, 0).unwrap());
        assert!(ea.hi > eb.lo, "per-cell intervals overlap");
        let d = difference(&a, &b, 300, 0).unwrap();
        assert!((d.mean + 0.1).abs() < 1e-9 && d.hi < 0.0 && (d.hi - d.lo) < 1e-9, "{d:?}");
    }
}
