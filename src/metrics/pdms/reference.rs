//! The PDM-Closed reference planner, whose progress normalises EP (NAVSIM's `PDMGenerator`,
//! `BatchIDMPolicy` and proposal selection, re-done on the plain scene).
//!
//! Proposals: every lateral offset of the route centre line × every fraction of the speed
//! limit, unrolled by IDM along the (offset) path at 0.1 s from the ego's projection onto it.
//! - IDM (NAVSIM form): `s* = s₀ + v·T + v·(v − v_lead)/(2√(a_max·b_max))`,
//!   `gap = max(x_lead − x − l_rear, s₀)`, `a = a_max·(1 − (v/v_target)^δ − (s*/gap)²)` clipped to
//!   [−b_max, a_max]; forward Euler `x += dt·v`, `v += dt·a`; start at the ego's longitudinal speed.
//! - Leading object: among the objects whose box meets the driving corridor (the path from the
//!   ego's start progress to `max target speed × horizon` further, ego width wide, square caps)
//!   and whose centre projects ahead of the ego's progress, the nearest by box-to-box distance
//!   from the ego; `x_lead = x + distance`, its speed projected on the ego heading (0 for static
//!   objects). None ahead: `x_lead` = path length and `l_rear` = half the ego length. Searched
//!   every `leading_agent_update_rate` steps and held in between. (NAVSIM's generator holds a
//!   zero-initialised lead on its first step, which brakes every proposal for 0.1 s; this
//!   searches on the first step instead.)
//! - Corridor membership is tested in path coordinates (box corners projected on the path,
//!   clipped to |d| ≤ width/2): exact on straight paths, close on curves.
//! - The planner sees the objects at t = 0 extrapolated at constant velocity (its forecast),
//!   without those overlapping the ego at t = 0. NAVSIM samples that forecast every 0.2 s and
//!   drops objects beyond 50 m; neither is reproduced.
//! - Each proposal's 41 poses (the first at the ego's projection on the path) are the tracker's
//!   reference, simulated and scored like the agent; the best of NC·DAC·(5·EP + 5·TTC + 2·C)/12
//!   (EP normalised among proposals, scored against the forecast) wins, ties going to the
//!   smallest |offset|. NAVSIM's emergency brake is not reproduced.
//! - The winner is re-scored against the real future; its raw progress × NC × DAC is the
//!   reference progress.

use std::collections::HashSet;

use anyhow::{Context, Result};

use super::config::PdmConfig;
use super::geometry::{box_corners, convex_distance, s_range_in_strip, vertex_centre, Polyline, P2};
use super::scene::{PdmScene, TrackedObject};
use super::scores::{initially_overlapping, EgoFootprints};
use super::tracker::EgoState;
use super::{evaluate_reference, normalized_progress, weighted_score};

/// The IDM leading object: (progress of the lead, its speed along the ego heading, rear length).
type Lead = (f64, f64, f64);

struct Corridor<'a> {
    path: &'a Polyline,
    s_start: f64,
    s_end: f64,
    half_width: f64,
}

impl Corridor<'_> {
    fn contains(&self, corners: &[P2; 4]) -> bool {
        let sd = corners.map(|c| {
            let (s, d) = self.path.project(c, false);
            [s, d]
        });
        s_range_in_strip(&sd, self.half_width)
            .is_some_and(|(lo, hi)| hi >= self.s_start - self.half_width && lo <= self.s_end + self.half_width)
    }
}

fn leading_object(objects: &[TrackedObject], k: usize, corridor: &Corridor, s_ego: f64, cfg: &PdmConfig) -> Lead {
    let v = &cfg.vehicle;
    let [x, y, h] = corridor.path.pose_at(s_ego);
    let (sh, ch) = h.sin_cos();
    let ego_box = box_corners(x + v.rear_axle_to_center * ch, y + v.rear_axle_to_center * sh, h, v.length, v.width);
    let mut best: Option<(f64, f64)> = None; // (distance, projected speed)
    for obj in objects {
        let Some(st) = obj.states.get(k).copied().flatten() else { continue };
        let corners = box_corners(st.x, st.y, st.yaw, st.length, st.width);
        if !corridor.contains(&corners) || corridor.path.project(vertex_centre(&corners), false).0 <= s_ego {
            continue;
        }
        let distance = convex_distance(&ego_box, &corners);
        if best.is_none_or(|(d, _)| distance < d) {
            let speed = if obj.class.is_agent() { obj.first_speed() } else { 0.0 };
            best = Some((distance, speed * (st.yaw - h).cos()));
        }
    }
    match best {
        Some((distance, speed)) => (s_ego + distance, speed, 0.0),
        None => (corridor.path.length(), 0.0, 0.5 * v.length),
    }
}

/// One IDM proposal along `path`: `num_steps + 1` poses at the simulation step.
fn idm_proposal(
    scene: &PdmScene,
    objects: &[TrackedObject],
    path: &Polyline,
    target_speed: f64,
    max_target_speed: f64,
    cfg: &PdmConfig,
    num_steps: usize,
) -> Vec<[f64; 3]> {
    let r = &cfg.reference;
    let dt = cfg.tracker.sim_dt_s;
    let mut s = path.project([0.0, 0.0], false).0;
    let mut v = scene.ego.velocity_x;
    let corridor = Corridor {
        path,
        s_start: s,
        s_end: s + max_target_speed.abs() * num_steps as f64 * dt,
        half_width: 0.5 * cfg.vehicle.width,
    };
    let mut poses = vec![path.pose_at(s)];
    let mut lead: Lead = (path.length(), 0.0, 0.5 * cfg.vehicle.length);
    for k in 1..=num_steps {
        if k == 1 || k % r.leading_agent_update_rate == 0 {
            lead = leading_object(objects, k, &corridor, s, cfg);
        }
        let (x_lead, v_lead, l_rear) = lead;
        let s_star = r.idm_min_gap_m
            + v * r.idm_headway_s
            + v * (v - v_lead) / (2.0 * (r.idm_accel_max * r.idm_decel_max).sqrt());
        let gap = (x_lead - s - l_rear).max(r.idm_min_gap_m);
        let accel = (r.idm_accel_max * (1.0 - (v / target_speed).powf(r.idm_exponent) - (s_star / gap).powi(2)))
            .clamp(-r.idm_decel_max, r.idm_accel_max);
        s += dt * v;
        v += dt * accel;
        poses.push(path.pose_at(s));
    }
    poses
}

/// The reference progress for EP: PDM-Closed's chosen proposal, scored against the real
/// future, as raw progress × NC × DAC (metres).
pub fn reference_progress(scene: &PdmScene, centerline: &Polyline, num_poses: usize, cfg: &PdmConfig) -> Result<f64> {
    let r = &cfg.reference;
    let num_steps = cfg.num_steps(num_poses);
    let num_states = num_steps + 1;
    let dt = cfg.tracker.sim_dt_s;
    let seen: Vec<TrackedObject>;
    let planning_objects: &[TrackedObject] = if r.plan_on_constant_velocity_forecast {
        let forecast = scene.constant_velocity_forecast(num_states, dt);
        let ego0 = EgoFootprints::new(&[EgoState::default()], &cfg.vehicle);
        let overlapping: HashSet<usize> = initially_overlapping(&forecast, &ego0);
        seen = forecast.into_iter().enumerate().filter(|(i, _)| !overlapping.contains(i)).map(|(_, o)| o).collect();
        &seen
    } else {
        &scene.objects
    };
    let mut offsets = r.lateral_offsets_m.clone();
    offsets.sort_by(|a, b| a.abs().total_cmp(&b.abs())); // stable: ties keep the listed order
    let max_target = r.speed_fractions.iter().fold(0.0f64, |m, f| m.max(f * scene.speed_limit_mps));

    let mut proposals = Vec::new();
    for &offset in &offsets {
        let path = centerline.offset(offset).with_context(|| format!("centre line offset by {offset} m"))?;
        for &fraction in &r.speed_fractions {
            let target = (fraction * scene.speed_limit_mps).max(1e-3);
            let poses = idm_proposal(scene, planning_objects, &path, target, max_target, cfg, num_steps);
            let eval = evaluate_reference(scene, planning_objects, centerline, &poses, cfg)
                .with_context(|| format!("reference proposal offset {offset} m, speed {target} m/s"))?;
            proposals.push((poses, eval));
        }
    }
    let raw: Vec<f64> = proposals.iter().map(|(_, e)| e.progress * e.nc * e.dac).collect();
    let max_raw = raw.iter().copied().fold(0.0, f64::max);
    let mut best = 0;
    let mut best_score = f64::NEG_INFINITY;
    for (i, (_, e)) in proposals.iter().enumerate() {
        let ep = normalized_progress(raw[i], max_raw, e.nc * e.dac, &cfg.scoring);
        let score = weighted_score(e.nc, e.dac, ep, e.ttc, e.comfort, &cfg.scoring);
        if score > best_score {
            best = i;
            best_score = score;
        }
    }
    let (poses, eval) = &proposals[best];
    let eval = if r.plan_on_constant_velocity_forecast {
        evaluate_reference(scene, &scene.objects, centerline, poses, cfg).context("reference re-scoring")?
    } else {
        eval.clone()
    };
    Ok(eval.progress * eval.nc * eval.dac)
}
