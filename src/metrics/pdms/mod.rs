//! NAVSIM v1.1 PDM score (docs/METRICS.md §2) on scenes given as plain data.
//!
//! `PDMS = NC · DAC · (5·EP + 5·TTC + 2·C) / 12`, averaged over scenes.
//!
//! Pipeline for one scene ([`pdm_score`]):
//! 1. the planner's 8 poses (0.5 … 4.0 s, rear-axle frame) are interpolated to 41 states at
//!    0.1 s with the current pose prepended ([`tracker::interpolate_trajectory`]);
//! 2. an LQR controller drives a kinematic bicycle model along them ([`tracker::track`]);
//! 3. NC, DAC, TTC and progress are measured on the simulated states against the objects'
//!    real future ([`scores`]), comfort on their smoothed derivatives ([`comfort`]);
//! 4. EP divides the agent's progress by the larger of it and PDM-Closed's ([`mod@reference`]).
//!
//! All constants live in [`PdmConfig`]; the defaults follow NAVSIM v1.1's code where it is more
//! specific than (or differs from) docs/METRICS.md:
//! - TTC "ahead" cone 20° (nuPlan's `is_agent_ahead` default, which NAVSIM uses), not 30°;
//!   TTC takes the objects' real states at the look-ahead time (not a constant-velocity
//!   projection) and skips steps with ego speed < 0.005 m/s;
//! - NC "stopped track" means ≤ 0.005 m/s at the object's first recorded state;
//! - comfort filters: accelerations smoothed over the whole horizon, jerk = derivative (whole
//!   horizon) of accelerations smoothed over 8 samples, yaw rate / acceleration over 5 samples
//!   (orders 2 / 3); lateral acceleration is 0 as in NAVSIM's bicycle model;
//! - tracker: nuPlan's one-step LQR (input held over the 10-step horizon) with least-squares
//!   speed / curvature profiles and a stopping P controller; the finite-horizon Riccati variant
//!   is [`LqrSolver::Riccati`];
//! - IDM exponent 10, gap floored at the minimum gap, lead searched every 2 steps.
//!
//! Each of these is a config switch or value; the module docs of each stage list the rest.

pub mod comfort;
pub mod config;
pub mod geometry;
pub mod linalg;
pub mod lqr;
pub mod profiles;
pub mod reference;
pub mod savgol;
pub mod scene;
pub mod scores;
pub mod tracker;

#[cfg(test)]
mod tests;

use anyhow::{ensure, Context, Result};
use serde::{Deserialize, Serialize};

pub use config::{ComfortConfig, LqrSolver, PdmConfig, ReferenceConfig, ScoringConfig, TrackerConfig, VehicleParams};
pub use scene::{InitialEgoState, LanePolygon, ObjectClass, ObjectState, PdmScene, TrackedObject};
pub use tracker::EgoState;

use geometry::Polyline;
use scores::{EgoAreas, EgoFootprints};

/// Scores of one scene (or, from [`mean_scores`], their means over scenes).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PdmResult {
    /// No at-fault collision: 1, 0.5 (static object hit) or 0.
    pub nc: f64,
    /// Drivable area compliance: 1 or 0.
    pub dac: f64,
    /// Ego progress relative to the reference planner, in [0, 1].
    pub ep: f64,
    /// Time to collision within bound: 1 or 0.
    pub ttc: f64,
    /// Comfort: 1 or 0.
    pub comfort: f64,
    /// The PDM score.
    pub score: f64,
    /// The agent's raw progress along the route centre line, metres (before NC·DAC).
    pub progress_m: f64,
    /// The reference planner's progress × its NC × DAC, metres.
    pub reference_progress_m: f64,
    /// The 41 simulated ego states (empty in aggregates).
    pub simulated: Vec<EgoState>,
}

/// Sub-scores of one trajectory, before EP normalisation.
#[derive(Debug, Clone)]
pub(crate) struct Evaluation {
    pub nc: f64,
    pub dac: f64,
    pub ttc: f64,
    pub comfort: f64,
    /// Raw progress in metres (≥ 0).
    pub progress: f64,
    pub states: Vec<EgoState>,
}

/// Tracks `reference` (poses at every simulation step, from t = 0) and measures NC, DAC, TTC,
/// comfort and raw progress against `objects` (the scene's own objects, or the reference
/// planner's forecast of them).
pub(crate) fn evaluate_reference(
    scene: &PdmScene,
    objects: &[TrackedObject],
    centerline: &Polyline,
    reference: &[[f64; 3]],
    cfg: &PdmConfig,
) -> Result<Evaluation> {
    let t = &cfg.tracker;
    let states = tracker::track(reference, &scene.ego, &cfg.vehicle, t, cfg.comfort.centripetal_lateral_accel)?;
    let ego = EgoFootprints::new(&states, &cfg.vehicle);
    let areas = EgoAreas::new(scene, &ego);
    let ignored = scores::initially_overlapping(objects, &ego);
    let nc = scores::no_at_fault_collision(objects, &ego, &areas, &ignored, cfg);
    let dac = scores::drivable_area_compliance(&areas);
    let ttc = scores::time_to_collision(objects, &ego, &areas, &ignored, cfg);
    let comfortable = comfort::comfort_extremes(&states, t.sim_dt_s, &cfg.comfort)?.is_comfortable(&cfg.comfort);
    let progress = scores::raw_progress(centerline, &ego);
    Ok(Evaluation { nc, dac, ttc, comfort: if comfortable { 1.0 } else { 0.0 }, progress, states })
}

/// NAVSIM's EP normalisation: `raw / max_raw` when `max_raw` exceeds the threshold, else 1 —
/// except 0 for a trajectory whose NC·DAC is 0 (NAVSIM zeroes those; their PDMS is 0 anyway).
pub(crate) fn normalized_progress(raw: f64, max_raw: f64, multiplicative: f64, cfg: &ScoringConfig) -> f64 {
    if max_raw > cfg.progress_distance_threshold_m {
        (raw / max_raw).clamp(0.0, 1.0)
    } else if multiplicative == 0.0 {
        0.0
    } else {
        1.0
    }
}

/// `NC · DAC · (w_ep·EP + w_ttc·TTC + w_c·C) / (w_ep + w_ttc + w_c)`.
pub(crate) fn weighted_score(nc: f64, dac: f64, ep: f64, ttc: f64, comfort: f64, cfg: &ScoringConfig) -> f64 {
    let total = cfg.weight_ep + cfg.weight_ttc + cfg.weight_comfort;
    nc * dac * (cfg.weight_ep * ep + cfg.weight_ttc * ttc + cfg.weight_comfort * comfort) / total
}

/// The PDM score of the planner trajectory `traj` (poses (x, y, heading) in the scene frame at
/// `trajectory_interval_s`, 2·…, normally 8 poses at 0.5 s) on `scene`.
pub fn pdm_score(scene: &PdmScene, traj: &[[f64; 3]], cfg: &PdmConfig) -> Result<PdmResult> {
    cfg.validate()?;
    ensure!(!traj.is_empty(), "pdm_score: the trajectory has no poses");
    let num_states = cfg.num_steps(traj.len()) + 1;
    scene.validate(num_states)?;
    let centerline = Polyline::new(&scene.route_centerline).context("PdmScene.route_centerline")?;
    let t = &cfg.tracker;
    let reference = tracker::interpolate_trajectory(traj, t.trajectory_interval_s, t.sim_dt_s)?;
    let agent = evaluate_reference(scene, &scene.objects, &centerline, &reference, cfg).context("agent trajectory")?;
    let reference_progress_m = reference::reference_progress(scene, &centerline, traj.len(), cfg)
        .context("PDM-Closed reference planner")?;
    let multiplicative = agent.nc * agent.dac;
    let raw = agent.progress * multiplicative;
    let ep = normalized_progress(raw, raw.max(reference_progress_m), multiplicative, &cfg.scoring);
    Ok(PdmResult {
        nc: agent.nc,
        dac: agent.dac,
        ep,
        ttc: agent.ttc,
        comfort: agent.comfort,
        score: weighted_score(agent.nc, agent.dac, ep, agent.ttc, agent.comfort, &cfg.scoring),
        progress_m: agent.progress,
        reference_progress_m,
        simulated: agent.states,
    })
}

/// Means over scenes of every score (the PDMS is the mean of the per-scene PDMS, not the PDMS
/// of the mean sub-scores); `simulated` is left empty.
pub fn mean_scores(results: &[PdmResult]) -> Result<PdmResult> {
    ensure!(!results.is_empty(), "mean_scores: no results to average");
    let n = results.len() as f64;
    let mean = |f: fn(&PdmResult) -> f64| results.iter().map(f).sum::<f64>() / n;
    Ok(PdmResult {
        nc: mean(|r| r.nc),
        dac: mean(|r| r.dac),
        ep: mean(|r| r.ep),
        ttc: mean(|r| r.ttc),
        comfort: mean(|r| r.comfort),
        score: mean(|r| r.score),
        progress_m: mean(|r| r.progress_m),
        reference_progress_m: mean(|r| r.reference_progress_m),
        simulated: Vec::new(),
    })
}

/// NAVSIM's constant-velocity baseline: straight ahead at the current speed |v|, 8 poses at
/// 0.5 s (heading 0).
pub fn constant_velocity_trajectory(scene: &PdmScene) -> [[f64; 3]; 8] {
    let speed = scene.ego.velocity_x.hypot(scene.ego.velocity_y);
    std::array::from_fn(|i| [speed * 0.5 * (i + 1) as f64, 0.0, 0.0])
}
