//! Turning the planner's poses into the simulated states the PDM score judges: interpolation,
//! an LQR tracker and a kinematic bicycle model at the rear axle (docs/METRICS.md §2), as NAVSIM's
//! `PDMSimulator` (`BatchLQRTracker` + `BatchKinematicBicycleModel`) does it.
//!
//! - Interpolation: the current pose (origin, heading 0) is prepended at t = 0 and x, y and the
//!   unwrapped heading are interpolated linearly in time (nuPlan's `InterpolatedTrajectory`).
//! - Reference speed / curvature: regularised least-squares fits over the whole reference
//!   ([`super::profiles`]).
//! - Controller, every 0.1 s step k: the reference is indexed by time. Lateral errors are taken
//!   against reference pose k; the longitudinal target is the fitted speed at k + horizon
//!   (one-step LQR) or the speeds along the horizon (Riccati); the curvature over the horizon
//!   feeds the lateral model. When both the current speed and the target speed are below
//!   `stopping_velocity`, a P controller `a = −k_p·(v − v_ref)` with zero steering rate replaces
//!   the LQR (nuPlan's stopping controller). See [`super::lqr`] for the two LQR variants.
//! - Plant: the commands pass first-order lags `x ← x + (x_cmd − x)·dt/(dt + τ)`; position and
//!   heading integrate with the current speed and current steering angle (forward Euler), speed
//!   with the lagged acceleration; δ is clipped to ±δ_max. No lateral velocity at the rear axle.
//!   NAVSIM wraps the heading; here it stays continuous (comfort unwraps it anyway).

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::config::{LqrSolver, TrackerConfig, VehicleParams};
use super::geometry::{unwrap_angles, wrap_angle};
use super::lqr::{lateral_step, one_step_lateral, one_step_longitudinal, riccati_first_input, M};
use super::profiles::fit_profiles;
use super::scene::InitialEgoState;

/// One simulated ego state at the rear axle.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
pub struct EgoState {
    /// Time since the scene's t = 0, seconds.
    pub time_s: f64,
    /// Rear-axle x, metres.
    pub x: f64,
    /// Rear-axle y, metres.
    pub y: f64,
    /// Heading, radians (unwrapped along the simulation, so it may leave (−π, π]).
    pub heading: f64,
    /// Longitudinal velocity in the body frame, m/s.
    pub velocity_x: f64,
    /// Lateral velocity in the body frame, m/s (0 after t = 0: no slip at the rear axle).
    pub velocity_y: f64,
    /// Longitudinal acceleration (the lagged actuator value), m/s².
    pub acceleration_x: f64,
    /// Lateral acceleration, m/s²: centripetal v·ω, or 0 as nuPlan stores (see ComfortConfig).
    pub acceleration_y: f64,
    /// Front-wheel steering angle, radians.
    pub steering_angle: f64,
    /// Yaw rate v·tan(δ)/L, rad/s.
    pub yaw_rate: f64,
}

impl EgoState {
    /// Speed magnitude, m/s.
    pub fn speed(&self) -> f64 {
        self.velocity_x.hypot(self.velocity_y)
    }
}

/// Poses (x, y, heading) at t = 0, dt, …, n·dt, where `n = round(len·interval/dt)`, linearly
/// interpolated from the origin pose and the planner's `traj` (poses at interval, 2·interval…).
pub fn interpolate_trajectory(traj: &[[f64; 3]], interval: f64, dt: f64) -> Result<Vec<[f64; 3]>> {
    ensure!(!traj.is_empty(), "trajectory has no poses");
    ensure!(
        traj.iter().flatten().all(|v| v.is_finite()),
        "trajectory has a non-finite value: {traj:?}"
    );
    let headings: Vec<f64> = std::iter::once(0.0).chain(traj.iter().map(|p| p[2])).collect();
    let headings = unwrap_angles(&headings);
    let knots: Vec<[f64; 3]> = std::iter::once([0.0, 0.0])
        .chain(traj.iter().map(|p| [p[0], p[1]]))
        .zip(headings)
        .map(|(p, h)| [p[0], p[1], h])
        .collect();
    let n = (traj.len() as f64 * interval / dt).round() as usize;
    Ok((0..=n)
        .map(|k| {
            let u = (k as f64 * dt / interval).min(traj.len() as f64);
            let i = (u.floor() as usize).min(traj.len() - 1);
            let f = u - i as f64;
            let (a, b) = (knots[i], knots[i + 1]);
            [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])]
        })
        .collect())
}

/// Simulates the ego tracking `reference` (poses at t = 0, dt, …; the first must be the origin)
/// from `init`. Returns one state per reference pose, the first being the initial state.
pub fn track(
    reference: &[[f64; 3]],
    init: &InitialEgoState,
    vehicle: &VehicleParams,
    cfg: &TrackerConfig,
    centripetal_lateral_accel: bool,
) -> Result<Vec<EgoState>> {
    ensure!(reference.len() >= 2, "tracker needs ≥ 2 reference poses, got {}", reference.len());
    let dt = cfg.sim_dt_s;
    let wb = vehicle.wheelbase;
    let profiles = fit_profiles(
        reference,
        dt,
        cfg.jerk_penalty,
        cfg.curvature_rate_penalty,
        cfg.initial_curvature_penalty,
    )?;
    let last = profiles.velocity.len() - 1;
    let v_ref = |i: usize| profiles.velocity[i.min(last)];
    let kappa_ref = |i: usize| profiles.curvature[i.min(last)];
    let horizon = cfg.lqr_horizon;

    let delta0 = init.steering_angle.unwrap_or(0.0).clamp(-cfg.max_steering_angle, cfg.max_steering_angle);
    let mut states = vec![EgoState {
        time_s: 0.0,
        velocity_x: init.velocity_x,
        velocity_y: init.velocity_y,
        acceleration_x: init.acceleration_x,
        acceleration_y: init.acceleration_y,
        steering_angle: delta0,
        yaw_rate: init.yaw_rate,
        ..EgoState::default()
    }];
    let accel_gain = dt / (dt + cfg.accel_time_constant_s);
    let steer_gain = dt / (dt + cfg.steering_time_constant_s);

    for k in 0..reference.len() - 1 {
        let s = states[k];
        let v = s.velocity_x;
        let target = v_ref(k + horizon);

        let (accel_cmd, steer_rate_cmd) = if target <= cfg.stopping_velocity && v <= cfg.stopping_velocity {
            (-cfg.stopping_gain * (v - target), 0.0)
        } else {
            let accel_cmd = match cfg.solver {
                LqrSolver::OneStep => {
                    one_step_longitudinal(v, target, horizon, dt, cfg.q_longitudinal, cfg.r_longitudinal)
                }
                LqrSolver::Riccati => {
                    // e_j = v_j − v_ref(k+j): e_{j+1} = e_j + dt·a_j + (v_ref(k+j) − v_ref(k+j+1))
                    let steps: Vec<(M<1>, [f64; 1], [f64; 1])> =
                        (0..horizon).map(|j| ([[1.0]], [dt], [v_ref(k + j) - v_ref(k + j + 1)])).collect();
                    riccati_first_input(&steps, [cfg.q_longitudinal], cfg.r_longitudinal, [v - v_ref(k)])
                }
            };
            // lateral errors about the reference pose of this step
            let [xr, yr, hr] = reference[k];
            let (sr, cr) = hr.sin_cos();
            let x0 = [-sr * (s.x - xr) + cr * (s.y - yr), wrap_angle(s.heading - hr), s.steering_angle];
            // speed over the horizon as the chosen acceleration predicts it
            let steps: Vec<_> = (0..horizon)
                .map(|j| lateral_step(v + accel_cmd * dt * j as f64, kappa_ref(k + j), dt, wb))
                .collect();
            let rate = match cfg.solver {
                LqrSolver::OneStep => one_step_lateral(&steps, x0, cfg.q_lateral, cfg.r_lateral),
                LqrSolver::Riccati => riccati_first_input(&steps, cfg.q_lateral, cfg.r_lateral, x0),
            };
            (accel_cmd, rate)
        };

        // Plant: lagged actuators, then forward Euler of the kinematic bicycle.
        let accel = s.acceleration_x + (accel_cmd - s.acceleration_x) * accel_gain;
        let delta_ideal = s.steering_angle + steer_rate_cmd * dt;
        let delta = (s.steering_angle + (delta_ideal - s.steering_angle) * steer_gain)
            .clamp(-cfg.max_steering_angle, cfg.max_steering_angle);
        let (sh, ch) = s.heading.sin_cos();
        let v_next = v + accel * dt;
        let yaw_rate = v_next * delta.tan() / wb;
        states.push(EgoState {
            time_s: (k + 1) as f64 * dt,
            x: s.x + v * ch * dt,
            y: s.y + v * sh * dt,
            heading: s.heading + v * s.steering_angle.tan() / wb * dt,
            velocity_x: v_next,
            velocity_y: 0.0,
            acceleration_x: accel,
            acceleration_y: if centripetal_lateral_accel { v_next * yaw_rate } else { 0.0 },
            steering_angle: delta,
            yaw_rate,
        });
    }
    Ok(states)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_position_error(reference: &[[f64; 3]], states: &[EgoState]) -> f64 {
        reference
            .iter()
            .zip(states)
            .map(|(r, s)| (r[0] - s.x).hypot(r[1] - s.y))
            .fold(0.0, f64::max)
    }

    fn run(traj: &[[f64; 3]], v0: f64, solver: LqrSolver) -> (Vec<[f64; 3]>, Vec<EgoState>) {
        let cfg = TrackerConfig { solver, ..Default::default() };
        let reference = interpolate_trajectory(traj, 0.5, 0.1).unwrap();
        let init = InitialEgoState { velocity_x: v0, ..Default::default() };
        let states = track(&reference, &init, &VehicleParams::default(), &cfg, true).unwrap();
        (reference, states)
    }

    const SOLVERS: [LqrSolver; 2] = [LqrSolver::OneStep, LqrSolver::Riccati];

    #[test]
    fn interpolation_prepends_origin_and_unwraps() {
        let traj: Vec<[f64; 3]> = (1..=8).map(|i| [i as f64, 0.0, if i % 2 == 0 { 3.1 } else { -3.1 }]).collect();
        let r = interpolate_trajectory(&traj, 0.5, 0.1).unwrap();
        assert_eq!(r.len(), 41);
        assert_eq!(r[0], [0.0, 0.0, 0.0]);
        assert!((r[5][0] - 1.0).abs() < 1e-12 && (r[40][0] - 8.0).abs() < 1e-12);
        assert!((r[3][0] - 0.6).abs() < 1e-12);
        // headings −3.1 → 3.1 go the short way round (through ±π), not through 0
        assert!(r[7][2].abs() > 3.0);
    }

    #[test]
    fn lqr_tracks_straight_constant_speed() {
        let traj: Vec<[f64; 3]> = (1..=8).map(|i| [10.0 * 0.5 * i as f64, 0.0, 0.0]).collect();
        for solver in SOLVERS {
            let (reference, states) = run(&traj, 10.0, solver);
            assert_eq!(states.len(), 41);
            assert!(max_position_error(&reference, &states) < 0.1);
            assert!(states.iter().all(|s| (s.velocity_x - 10.0).abs() < 1e-6 && s.steering_angle.abs() < 1e-9));
        }
    }

    #[test]
    fn lqr_tracks_gentle_curve() {
        // radius 100 m at 10 m/s: yaw rate 0.1 rad/s, the pose heading following the arc
        let (radius, speed) = (100.0, 10.0);
        let traj: Vec<[f64; 3]> = (1..=8)
            .map(|i| {
                let th = speed * 0.5 * i as f64 / radius;
                [radius * th.sin(), radius * (1.0 - th.cos()), th]
            })
            .collect();
        for (solver, tolerance) in SOLVERS.into_iter().zip([0.5, 0.2]) {
            let (reference, states) = run(&traj, speed, solver);
            let err = max_position_error(&reference, &states);
            assert!(err < tolerance, "{solver:?}: max error {err}");
            let last = states.last().unwrap();
            assert!((last.heading - 0.4).abs() < 0.05, "{solver:?}: final heading {}", last.heading);
        }
    }

    #[test]
    fn lqr_follows_speed_changes() {
        // brake gently from 10 m/s to a stop at 4 s (−2.5 m/s²). NAVSIM's one-step LQR only aims
        // at the speed 1 s ahead and lags into the stop; the Riccati variant follows closer.
        let traj: Vec<[f64; 3]> = (1..=8)
            .map(|i| {
                let t = 0.5 * i as f64;
                [10.0 * t - 1.25 * t * t, 0.0, 0.0]
            })
            .collect();
        for (solver, tolerance) in SOLVERS.into_iter().zip([2.0, 0.8]) {
            let (reference, states) = run(&traj, 10.0, solver);
            let err = max_position_error(&reference, &states);
            assert!(err < tolerance, "{solver:?}: max error {err}");
            assert!(states.windows(2).all(|w| w[1].velocity_x <= w[0].velocity_x + 1e-9));
            assert!(states.last().unwrap().velocity_x < 1.5);
        }
    }

    #[test]
    fn stopping_controller_holds_still() {
        let (_, states) = run(&[[0.0; 3]; 8], 0.0, LqrSolver::OneStep);
        assert!(states.iter().all(|s| s.x == 0.0 && s.y == 0.0 && s.velocity_x == 0.0));
    }

    #[test]
    fn steering_respects_the_limit() {
        // an impossible 90° turn within 0.5 s
        let mut traj = vec![[1.0, 1.0, std::f64::consts::FRAC_PI_2]];
        traj.extend((2..=8).map(|i| [1.0, i as f64, std::f64::consts::FRAC_PI_2]));
        let (_, states) = run(&traj, 5.0, LqrSolver::OneStep);
        let max = TrackerConfig::default().max_steering_angle;
        assert!(states.iter().all(|s| s.steering_angle.abs() <= max + 1e-12));
    }
}
