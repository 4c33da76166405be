//! The comfort sub-score: NAVSIM's `ego_is_comfortable` on the simulated states.
//!
//! Signals, as NAVSIM's `pdm_comfort_metrics` computes them (each filtered value rounded to
//! `round_decimals`; windows clipped to the number of states):
//! - longitudinal / lateral acceleration: Savitzky–Golay smoothing over `accel_window`;
//! - jerk of the acceleration magnitude and longitudinal jerk: SG first derivative over
//!   `jerk_window` of the accelerations smoothed over `jerk_accel_window`;
//! - yaw rate / yaw acceleration: SG first / second derivative of the unwrapped heading over
//!   `yaw_window` (polynomial orders `savgol_poly_order` / `yaw_accel_poly_order`).
//!
//! Every bound is strict and must hold at every state.

use anyhow::{Context, Result};

use super::config::ComfortConfig;
use super::geometry::unwrap_angles;
use super::savgol::savgol;
use super::tracker::EgoState;

/// Extremes of the comfort signals over the horizon (for reports and tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ComfortExtremes {
    /// Smallest smoothed longitudinal acceleration, m/s².
    pub min_lon_accel: f64,
    /// Largest smoothed longitudinal acceleration, m/s².
    pub max_lon_accel: f64,
    /// Largest |lateral acceleration|, m/s².
    pub max_abs_lat_accel: f64,
    /// Largest |jerk of the acceleration magnitude|, m/s³.
    pub max_abs_jerk: f64,
    /// Largest |longitudinal jerk|, m/s³.
    pub max_abs_lon_jerk: f64,
    /// Largest |yaw rate|, rad/s.
    pub max_abs_yaw_rate: f64,
    /// Largest |yaw acceleration|, rad/s².
    pub max_abs_yaw_accel: f64,
}

impl ComfortExtremes {
    /// True when every bound of `cfg` holds strictly.
    pub fn is_comfortable(&self, cfg: &ComfortConfig) -> bool {
        cfg.min_lon_accel < self.min_lon_accel
            && self.max_lon_accel < cfg.max_lon_accel
            && self.max_abs_lat_accel < cfg.max_abs_lat_accel
            && self.max_abs_jerk < cfg.max_abs_jerk
            && self.max_abs_lon_jerk < cfg.max_abs_lon_jerk
            && self.max_abs_yaw_rate < cfg.max_abs_yaw_rate
            && self.max_abs_yaw_accel < cfg.max_abs_yaw_accel
    }
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn round_to(v: Vec<f64>, decimals: i32) -> Vec<f64> {
    let scale = 10f64.powi(decimals);
    // numpy's np.round rounds halves to even
    v.into_iter().map(|x| (x * scale).round_ties_even() / scale).collect()
}

/// Computes the comfort signals of `states` (spaced `dt` seconds apart).
pub fn comfort_extremes(states: &[EgoState], dt: f64, cfg: &ComfortConfig) -> Result<ComfortExtremes> {
    let p = cfg.savgol_poly_order;
    let d = cfg.round_decimals;
    let filter = |v: &[f64], window: usize, order: usize, deriv: usize, what: &str| -> Result<Vec<f64>> {
        let delta = if deriv == 0 { 1.0 } else { dt };
        Ok(round_to(savgol(v, window, order, deriv, delta).with_context(|| format!("comfort: {what}"))?, d))
    };
    let ax: Vec<f64> = states.iter().map(|s| s.acceleration_x).collect();
    let ay: Vec<f64> = states.iter().map(|s| s.acceleration_y).collect();
    let mag: Vec<f64> = states.iter().map(|s| s.acceleration_x.hypot(s.acceleration_y)).collect();
    let lon = filter(&ax, cfg.accel_window, p, 0, "lon accel")?;
    let lat = filter(&ay, cfg.accel_window, p, 0, "lat accel")?;
    let jerk = filter(&filter(&mag, cfg.jerk_accel_window, p, 0, "accel magnitude")?, cfg.jerk_window, p, 1, "jerk")?;
    let lon_jerk = filter(&filter(&ax, cfg.jerk_accel_window, p, 0, "lon accel")?, cfg.jerk_window, p, 1, "lon jerk")?;
    let heading = unwrap_angles(&states.iter().map(|s| s.heading).collect::<Vec<_>>());
    let yaw_rate = filter(&heading, cfg.yaw_window, p, 1, "yaw rate")?;
    let yaw_accel = filter(&heading, cfg.yaw_window, cfg.yaw_accel_poly_order, 2, "yaw accel")?;
    Ok(ComfortExtremes {
        min_lon_accel: lon.iter().copied().fold(f64::INFINITY, f64::min),
        max_lon_accel: lon.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        max_abs_lat_accel: max_abs(&lat),
        max_abs_jerk: max_abs(&jerk),
        max_abs_lon_jerk: max_abs(&lon_jerk),
        max_abs_yaw_rate: max_abs(&yaw_rate),
        max_abs_yaw_accel: max_abs(&yaw_accel),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn states_with_accel(accel: impl Fn(f64) -> f64) -> Vec<EgoState> {
        (0..41)
            .map(|k| EgoState { time_s: k as f64 * 0.1, acceleration_x: accel(k as f64 * 0.1), ..Default::default() })
            .collect()
    }

    #[test]
    fn bounds_are_strict() {
        let cfg = ComfortConfig::default();
        let gentle = comfort_extremes(&states_with_accel(|_| -1.0), 0.1, &cfg).unwrap();
        assert!((gentle.min_lon_accel + 1.0).abs() < 1e-9 && gentle.max_abs_lon_jerk < 1e-9);
        assert!(gentle.is_comfortable(&cfg));
        assert!(!comfort_extremes(&states_with_accel(|_| -5.0), 0.1, &cfg).unwrap().is_comfortable(&cfg));
        // exactly at a bound fails (strict)
        let at_bound = comfort_extremes(&states_with_accel(|_| 2.40), 0.1, &cfg).unwrap();
        assert!(!at_bound.is_comfortable(&cfg));
    }

    fn check(e: &ComfortExtremes, expect: [f64; 7]) {
        let got = [
            e.min_lon_accel,
            e.max_lon_accel,
            e.max_abs_lat_accel,
            e.max_abs_jerk,
            e.max_abs_lon_jerk,
            e.max_abs_yaw_rate,
            e.max_abs_yaw_accel,
        ];
        for (g, x) in got.iter().zip(expect) {
            assert!((g - x).abs() < 2e-8, "{got:?} vs {expect:?}");
        }
    }

    #[test]
    fn matches_navsim_pipeline_in_scipy() {
        // Reference: NAVSIM's pdm_comfort_metrics recipe run with scipy 1.17.1 on the same
        // signals (t = 0, 0.1, …, 4): [min lon, max lon, |lat|, |jerk|, |lon jerk|, |yaw rate|,
        // |yaw accel|].
        let cfg = ComfortConfig::default();
        // a = −t: the window-8 smoothing leads by half a sample in the interior only, so the
        // jerk of a linear ramp is not exactly 1 (scipy agrees)
        let ramp = comfort_extremes(&states_with_accel(|t| -t), 0.1, &cfg).unwrap();
        check(&ramp, [-4.0, 0.0, 0.0, 1.05073769, 1.05073769, 0.0, 0.0]);
        let steep = comfort_extremes(&states_with_accel(|t| 5.0 * t - 5.0), 0.1, &cfg).unwrap();
        check(&steep, [-5.0, 15.0, 0.0, 8.420885, 5.25368846, 0.0, 0.0]);
        let states: Vec<EgoState> = (0..41)
            .map(|k| {
                let t = k as f64 * 0.1;
                EgoState {
                    heading: 0.3 * t.sin() + 0.1 * t.powi(3),
                    acceleration_x: t.sin(),
                    acceleration_y: 0.5 * (3.0 * t).cos(),
                    ..Default::default()
                }
            })
            .collect();
        let e = comfort_extremes(&states, 0.1, &cfg).unwrap();
        check(&e, [-1.00451521, 0.91346347, 0.18758528, 0.43063754, 1.59098715, 4.59202794, 2.63022041]);
    }

    #[test]
    fn yaw_rate_from_headings() {
        let cfg = ComfortConfig::default();
        let turning: Vec<EgoState> =
            (0..41).map(|k| EgoState { heading: 0.5 * k as f64 * 0.1, ..Default::default() }).collect();
        let e = comfort_extremes(&turning, 0.1, &cfg).unwrap();
        assert!((e.max_abs_yaw_rate - 0.5).abs() < 1e-9 && e.max_abs_yaw_accel < 1e-7);
        assert!(e.is_comfortable(&cfg));
        let fast: Vec<EgoState> =
            (0..41).map(|k| EgoState { heading: 1.0 * k as f64 * 0.1, ..Default::default() }).collect();
        assert!(!comfort_extremes(&fast, 0.1, &cfg).unwrap().is_comfortable(&cfg));
    }
}
