//! Speed and curvature profiles of a reference pose sequence, estimated as nuPlan's LQR tracker
//! does: two regularised least-squares fits (speed with a jerk penalty, then curvature with a
//! curvature-rate penalty), rather than raw finite differences, so that the stair-steps of
//! linearly interpolated poses are smoothed before the controller sees them.
//!
//! With `M` displacements `Δp_i = p_{i+1} − p_i` (poses `dt` apart, headings `θ_i`):
//! - speed: `Δp_i ≈ v_i·dt·(cos θ_i, sin θ_i)` with `v_i = v_0 + dt·Σ_{j<i} a_j`; unknowns
//!   `v_0, a_0 … a_{M−2}`; penalty `jerk_penalty·Σ (a_{j+1} − a_j)²`;
//! - curvature: `wrap(θ_{i+1} − θ_i) ≈ v_i·dt·κ_i` with `κ_i = κ_0 + dt·Σ_{j<i} r_j`; unknowns
//!   `κ_0, r_0 … r_{M−2}`; penalty `curvature_rate_penalty·Σ r_j² + initial_curvature_penalty·κ_0²`
//!   (the tiny last term keeps the problem regular when the speed is 0).

use anyhow::{ensure, Context, Result};

use super::geometry::wrap_angle;
use super::linalg::regularised_least_squares;

/// Per-displacement speed (m/s) and curvature (1/m), `M = poses − 1` values each.
#[derive(Debug, Clone)]
pub struct Profiles {
    /// Speed over displacement i (m/s).
    pub velocity: Vec<f64>,
    /// Curvature over displacement i (1/m).
    pub curvature: Vec<f64>,
}

fn integrate(initial: f64, rates: &[f64], dt: f64, len: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(len);
    let mut value = initial;
    for i in 0..len {
        out.push(value);
        if let Some(r) = rates.get(i) {
            value += r * dt;
        }
    }
    out
}

/// Fits the speed and curvature profiles of `poses` (x, y, heading), spaced `dt` seconds.
pub fn fit_profiles(
    poses: &[[f64; 3]],
    dt: f64,
    jerk_penalty: f64,
    curvature_rate_penalty: f64,
    initial_curvature_penalty: f64,
) -> Result<Profiles> {
    ensure!(poses.len() >= 2, "profile fit needs ≥ 2 poses, got {}", poses.len());
    let m = poses.len() - 1;
    let disp: Vec<[f64; 3]> = poses
        .windows(2)
        .map(|w| [w[1][0] - w[0][0], w[1][1] - w[0][1], wrap_angle(w[1][2] - w[0][2])])
        .collect();

    // Speed: rows interleave x and y components of each displacement.
    let y: Vec<f64> = disp.iter().flat_map(|d| [d[0], d[1]]).collect();
    let heading_rows: Vec<f64> = poses[..m].iter().flat_map(|p| [p[2].cos(), p[2].sin()]).collect();
    let cols: Vec<Vec<f64>> = (0..m)
        .map(|c| {
            (0..2 * m)
                .map(|row| match c {
                    0 => heading_rows[row] * dt,
                    c if row / 2 >= c => heading_rows[row] * dt * dt,
                    _ => 0.0,
                })
                .collect()
        })
        .collect();
    // jerk penalty λ·DᵀD on the accelerations (unknowns 1 … m−1): tridiagonal [1 2 … 2 1], −1
    let mut p = vec![vec![0.0; m]; m];
    for j in 1..m.saturating_sub(1) {
        let (a, b) = (j, j + 1);
        p[a][a] += jerk_penalty;
        p[b][b] += jerk_penalty;
        p[a][b] -= jerk_penalty;
        p[b][a] -= jerk_penalty;
    }
    let x = regularised_least_squares(&cols, &y, &p).context("speed profile fit")?;
    let velocity = integrate(x[0], &x[1..], dt, m);

    // Curvature.
    let y: Vec<f64> = disp.iter().map(|d| d[2]).collect();
    let cols: Vec<Vec<f64>> = (0..m)
        .map(|c| {
            (0..m)
                .map(|row| match c {
                    0 => velocity[row] * dt,
                    c if row >= c => velocity[row] * dt * dt,
                    _ => 0.0,
                })
                .collect()
        })
        .collect();
    let mut p = vec![vec![0.0; m]; m];
    for (i, row) in p.iter_mut().enumerate() {
        row[i] = if i == 0 { initial_curvature_penalty } else { curvature_rate_penalty };
    }
    let x = regularised_least_squares(&cols, &y, &p).context("curvature profile fit")?;
    let curvature = integrate(x[0], &x[1..], dt, m);
    Ok(Profiles { velocity, curvature })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_constant_speed_and_curvature() {
        // an arc of radius 50 m driven at 8 m/s, poses every 0.1 s
        let (r, v, dt) = (50.0, 8.0, 0.1);
        let poses: Vec<[f64; 3]> = (0..41)
            .map(|k| {
                let th = v * k as f64 * dt / r;
                [r * th.sin(), r * (1.0 - th.cos()), th]
            })
            .collect();
        let p = fit_profiles(&poses, dt, 1e-4, 1e-2, 1e-10).unwrap();
        assert_eq!(p.velocity.len(), 40);
        // chord speed of an arc is slightly below the arc speed: 2r·sin(θ/2)/dt
        let chord = 2.0 * r * (v * dt / r / 2.0).sin() / dt;
        assert!(p.velocity.iter().all(|x| (x - chord).abs() < 1e-3), "{:?}", p.velocity);
        assert!(p.curvature.iter().all(|k| (k - 1.0 / r).abs() < 1e-4), "{:?}", p.curvature);
    }

    #[test]
    fn standing_still_is_regular() {
        let poses = vec![[0.0; 3]; 41];
        let p = fit_profiles(&poses, 0.1, 1e-4, 1e-2, 1e-10).unwrap();
        assert!(p.velocity.iter().chain(&p.curvature).all(|x| x.abs() < 1e-9));
    }

    #[test]
    fn smooths_speed_steps() {
        // speed 10 m/s for 2 s, then 5 m/s: the fit ramps instead of jumping
        let mut x = 0.0;
        let poses: Vec<[f64; 3]> = (0..41)
            .map(|k| {
                let pose = [x, 0.0, 0.0];
                x += if k < 20 { 1.0 } else { 0.5 };
                pose
            })
            .collect();
        let p = fit_profiles(&poses, 0.1, 1e-4, 1e-2, 1e-10).unwrap();
        assert!((p.velocity[5] - 10.0).abs() < 0.2 && (p.velocity[35] - 5.0).abs() < 0.2);
        assert!(p.velocity[19] < 10.0 && p.velocity[20] > 5.0);
    }
}
