//! Every constant of the NAVSIM v1.1 PDM score (docs/METRICS.md §2), grouped by the stage that uses
//! it. The defaults are the published values; tests and ablations may vary them.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Ego vehicle geometry (nuPlan's Chrysler Pacifica).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleParams {
    /// Box length in metres.
    pub length: f64,
    /// Box width in metres.
    pub width: f64,
    /// Distance rear axle → front axle in metres (the bicycle model's L).
    pub wheelbase: f64,
    /// The box centre lies this far ahead of the rear axle, in metres.
    pub rear_axle_to_center: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self { length: 5.176, width: 2.297, wheelbase: 3.089, rear_axle_to_center: 1.461 }
    }
}

/// Which LQR formulation the tracker solves (see `lqr.rs`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LqrSolver {
    /// nuPlan / NAVSIM: one input held over the horizon, only the horizon's end penalised.
    OneStep,
    /// Finite-horizon Riccati recursion penalising every state of the horizon.
    Riccati,
}

/// Trajectory timing, bicycle model and LQR tracker.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// Spacing of the planner's poses in seconds (the first pose is at this time).
    pub trajectory_interval_s: f64,
    /// Simulation step in seconds (forward Euler); 4 s / 0.1 s gives 41 states.
    pub sim_dt_s: f64,
    /// First-order lag time constant of the acceleration actuator, seconds.
    pub accel_time_constant_s: f64,
    /// First-order lag time constant of the steering actuator, seconds.
    pub steering_time_constant_s: f64,
    /// Steering angle limit |δ| in radians.
    pub max_steering_angle: f64,
    /// LQR weight on the velocity error (longitudinal, input = acceleration).
    pub q_longitudinal: f64,
    /// LQR weight on the acceleration input.
    pub r_longitudinal: f64,
    /// LQR weights on [lateral error, heading error, steering angle].
    pub q_lateral: [f64; 3],
    /// LQR weight on the steering-rate input.
    pub r_lateral: f64,
    /// LQR look-ahead, in simulation steps.
    pub lqr_horizon: usize,
    /// LQR formulation.
    pub solver: LqrSolver,
    /// Weight of the jerk penalty in the reference speed fit.
    pub jerk_penalty: f64,
    /// Weight of the curvature-rate penalty in the reference curvature fit.
    pub curvature_rate_penalty: f64,
    /// Tiny weight on the initial curvature (keeps the fit regular at zero speed).
    pub initial_curvature_penalty: f64,
    /// Below this speed (m/s, both current and target) the stopping P controller takes over.
    pub stopping_velocity: f64,
    /// Gain of the stopping P controller, 1/s.
    pub stopping_gain: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            trajectory_interval_s: 0.5,
            sim_dt_s: 0.1,
            accel_time_constant_s: 0.2,
            steering_time_constant_s: 0.05,
            max_steering_angle: std::f64::consts::FRAC_PI_3,
            q_longitudinal: 10.0,
            r_longitudinal: 1.0,
            q_lateral: [1.0, 10.0, 0.0],
            r_lateral: 1.0,
            lqr_horizon: 10,
            solver: LqrSolver::OneStep,
            jerk_penalty: 1e-4,
            curvature_rate_penalty: 1e-2,
            initial_curvature_penalty: 1e-10,
            stopping_velocity: 0.2,
            stopping_gain: 0.5,
        }
    }
}

/// NC / DAC / TTC / EP rules and the final weighting.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ScoringConfig {
    /// NC: an ego at or below this speed (m/s) is stopped, so a hit is not its fault
    /// (NAVSIM `get_collision_type`: 0.05).
    pub ego_stopped_speed: f64,
    /// NC: an agent at or below this speed (m/s) is a stopped track, so hitting it is at fault
    /// (nuPlan `is_track_stopped`: 0.005). Static objects always are.
    pub object_stopped_speed: f64,
    /// TTC skips steps where the ego is slower than this (m/s; NAVSIM scorer: 0.005).
    pub ttc_stopped_speed: f64,
    /// An object whose centre is more than this angle (degrees) off the ego heading, seen from
    /// the rear axle, is "behind" (rear-end hits are not at fault; TTC's wide check skips it).
    pub behind_angle_deg: f64,
    /// TTC: an object within this angle (degrees) of the ego heading is "ahead". NAVSIM calls
    /// nuPlan's `is_agent_ahead` with its default, 20°; docs/METRICS.md §2 gives the benchmark's description, 30°.
    pub ahead_angle_deg: f64,
    /// TTC look-ahead times in seconds (the ego moves on at its current velocity).
    pub ttc_horizons_s: Vec<f64>,
    /// TTC: move the objects from the current step at constant velocity, instead of taking
    /// their real states at the look-ahead time (NAVSIM; past the scene's end, the last state
    /// is extrapolated at constant velocity).
    pub ttc_constant_velocity_objects: bool,
    /// NC score of an at-fault collision with a static object (agents give 0).
    pub static_collision_score: f64,
    /// EP is 1 when the larger of the agent's and the reference's progress is at most this (m).
    pub progress_distance_threshold_m: f64,
    /// Weight of EP in the weighted average.
    pub weight_ep: f64,
    /// Weight of TTC in the weighted average.
    pub weight_ttc: f64,
    /// Weight of comfort in the weighted average.
    pub weight_comfort: f64,
}

impl Default for ScoringConfig {
    fn default() -> Self {
        Self {
            ego_stopped_speed: 0.05,
            object_stopped_speed: 0.005,
            ttc_stopped_speed: 0.005,
            behind_angle_deg: 150.0,
            ahead_angle_deg: 20.0,
            ttc_horizons_s: vec![0.0, 0.3, 0.6, 0.9],
            ttc_constant_velocity_objects: false,
            static_collision_score: 0.5,
            progress_distance_threshold_m: 5.0,
            weight_ep: 5.0,
            weight_ttc: 5.0,
            weight_comfort: 2.0,
        }
    }
}

/// Comfort bounds (strict) and the Savitzky–Golay smoothing of nuPlan's comfort metrics.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ComfortConfig {
    /// Lower bound on longitudinal acceleration, m/s².
    pub min_lon_accel: f64,
    /// Upper bound on longitudinal acceleration, m/s².
    pub max_lon_accel: f64,
    /// Bound on |lateral acceleration|, m/s².
    pub max_abs_lat_accel: f64,
    /// Bound on |jerk| of the acceleration magnitude, m/s³.
    pub max_abs_jerk: f64,
    /// Bound on |longitudinal jerk|, m/s³.
    pub max_abs_lon_jerk: f64,
    /// Bound on |yaw rate|, rad/s.
    pub max_abs_yaw_rate: f64,
    /// Bound on |yaw acceleration|, rad/s².
    pub max_abs_yaw_accel: f64,
    /// Polynomial order of the Savitzky–Golay fits (except yaw acceleration).
    pub savgol_poly_order: usize,
    /// Window (samples, clipped to the number of states) of the filter on the accelerations
    /// that are checked against the acceleration bounds. NAVSIM passes the whole horizon (41
    /// states by default; any larger value also means "all").
    pub accel_window: usize,
    /// Window of the filter that smooths accelerations before they are differentiated into
    /// jerk (NAVSIM: 8; an even window is evaluated half a sample late, exactly as scipy does).
    pub jerk_accel_window: usize,
    /// Window of the jerk derivative filters. NAVSIM passes the whole horizon (see `accel_window`).
    pub jerk_window: usize,
    /// Window of the yaw-rate and yaw-acceleration derivative filters (NAVSIM: 5, the default of
    /// its `_approximate_derivatives`, because its yaw extractor does not pass one on).
    pub yaw_window: usize,
    /// Polynomial order of the yaw-acceleration filter (NAVSIM: 3).
    pub yaw_accel_poly_order: usize,
    /// Every filtered signal is rounded to this many decimals before the check (NAVSIM: 8).
    pub round_decimals: i32,
    /// Store the centripetal acceleration v·ω as the simulated lateral acceleration. NAVSIM's
    /// bicycle model stores 0 there, which makes the lateral bound vacuous; `false` (default)
    /// does the same.
    pub centripetal_lateral_accel: bool,
}

impl Default for ComfortConfig {
    fn default() -> Self {
        Self {
            min_lon_accel: -4.05,
            max_lon_accel: 2.40,
            max_abs_lat_accel: 4.89,
            max_abs_jerk: 8.37,
            max_abs_lon_jerk: 4.13,
            max_abs_yaw_rate: 0.95,
            max_abs_yaw_accel: 1.93,
            savgol_poly_order: 2,
            accel_window: 41,
            jerk_accel_window: 8,
            jerk_window: 41,
            yaw_window: 5,
            yaw_accel_poly_order: 3,
            round_decimals: 8,
            centripetal_lateral_accel: false,
        }
    }
}

/// The PDM-Closed reference planner (IDM proposals along the route centre line).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReferenceConfig {
    /// Target speeds as fractions of the speed limit.
    pub speed_fractions: Vec<f64>,
    /// Lateral offsets of the centre line in metres (left positive).
    pub lateral_offsets_m: Vec<f64>,
    /// IDM minimum gap to the leading object, metres.
    pub idm_min_gap_m: f64,
    /// IDM time headway, seconds.
    pub idm_headway_s: f64,
    /// IDM maximum acceleration, m/s².
    pub idm_accel_max: f64,
    /// IDM comfortable (and maximum) deceleration, m/s².
    pub idm_decel_max: f64,
    /// IDM free-road exponent δ (NAVSIM's `BatchIDMPolicy` hard-codes 10).
    pub idm_exponent: f64,
    /// The leading object is searched every this many steps and held in between (NAVSIM: 2).
    pub leading_agent_update_rate: usize,
    /// Plan and choose among proposals seeing only the objects at t = 0 extrapolated at
    /// constant velocity (what PDM-Closed sees in NAVSIM); the chosen proposal is then scored
    /// against the real future like the agent. `false` plans on the real future.
    pub plan_on_constant_velocity_forecast: bool,
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        Self {
            speed_fractions: vec![0.2, 0.4, 0.6, 0.8, 1.0],
            lateral_offsets_m: vec![-1.0, 0.0, 1.0],
            idm_min_gap_m: 1.0,
            idm_headway_s: 1.5,
            idm_accel_max: 1.5,
            idm_decel_max: 3.0,
            idm_exponent: 10.0,
            leading_agent_update_rate: 2,
            plan_on_constant_velocity_forecast: true,
        }
    }
}

/// All settings of the PDM score.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct PdmConfig {
    /// Ego geometry.
    pub vehicle: VehicleParams,
    /// Timing, bicycle model and LQR.
    pub tracker: TrackerConfig,
    /// Sub-score rules and weights.
    pub scoring: ScoringConfig,
    /// Comfort bounds and filters.
    pub comfort: ComfortConfig,
    /// Reference planner for EP.
    pub reference: ReferenceConfig,
}

impl PdmConfig {
    /// Number of simulated steps after t = 0 for a trajectory of `num_poses` poses.
    pub fn num_steps(&self, num_poses: usize) -> usize {
        let t = &self.tracker;
        (num_poses as f64 * t.trajectory_interval_s / t.sim_dt_s).round() as usize
    }

    /// Rejects settings that would make the computation meaningless.
    pub fn validate(&self) -> Result<()> {
        let v = &self.vehicle;
        let t = &self.tracker;
        let c = &self.comfort;
        let r = &self.reference;
        let positive = [
            ("vehicle.length", v.length),
            ("vehicle.width", v.width),
            ("vehicle.wheelbase", v.wheelbase),
            ("tracker.trajectory_interval_s", t.trajectory_interval_s),
            ("tracker.sim_dt_s", t.sim_dt_s),
            ("tracker.max_steering_angle", t.max_steering_angle),
            ("tracker.r_longitudinal", t.r_longitudinal),
            ("tracker.r_lateral", t.r_lateral),
            ("tracker.jerk_penalty", t.jerk_penalty),
            ("tracker.curvature_rate_penalty", t.curvature_rate_penalty),
            ("tracker.initial_curvature_penalty", t.initial_curvature_penalty),
            ("tracker.stopping_velocity", t.stopping_velocity),
            ("tracker.stopping_gain", t.stopping_gain),
            ("reference.idm_accel_max", r.idm_accel_max),
            ("reference.idm_decel_max", r.idm_decel_max),
            ("reference.idm_exponent", r.idm_exponent),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                bail!("PdmConfig {name} must be finite and > 0, got {value}");
            }
        }
        if t.accel_time_constant_s < 0.0 || t.steering_time_constant_s < 0.0 {
            bail!("PdmConfig tracker time constants must be ≥ 0");
        }
        if t.lqr_horizon == 0 || self.reference.leading_agent_update_rate == 0 {
            bail!("PdmConfig tracker.lqr_horizon and reference.leading_agent_update_rate must be ≥ 1");
        }
        let windows = [c.accel_window, c.jerk_accel_window, c.jerk_window, c.yaw_window];
        if windows.iter().any(|&w| w <= c.savgol_poly_order)
            || c.yaw_window <= c.yaw_accel_poly_order
            || c.yaw_accel_poly_order < 2
        {
            bail!(
                "PdmConfig comfort: Savitzky–Golay windows {windows:?} must exceed the polynomial \
                 orders ({} / yaw acceleration {}), which must be ≥ 2 for the yaw acceleration",
                c.savgol_poly_order,
                c.yaw_accel_poly_order
            );
        }
        if r.speed_fractions.is_empty() || r.lateral_offsets_m.is_empty() {
            bail!("PdmConfig reference needs at least one speed fraction and one lateral offset");
        }
        if self.scoring.ttc_horizons_s.iter().any(|h| !h.is_finite() || *h < 0.0) {
            bail!("PdmConfig scoring.ttc_horizons_s must be finite and ≥ 0");
        }
        Ok(())
    }
}
