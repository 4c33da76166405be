//! Anticipation scenarios (`synth.scenario = "anticipation"`): every scene gets one forced event
//! whose start the camera sees and to which the ego must react within its planning horizon: the
//! lead vehicle brakes hard, a vehicle of the next lane cuts in slower than the ego, or a
//! pedestrian steps onto a crossing ahead. Scenes whose ego future depends on what lies ahead,
//! so that a planner that forecasts the scene has something to gain over one that extrapolates
//! the ego's own motion.
//!
//! The kind rotates with the scene index (an even mix, reported next to the results). The event
//! starts inside `synth.event_window_s` (scene seconds); the window is set to the planner's
//! current frame so the onset falls in the history frames and the reaction in the waypoints. A
//! scene is simulated again with fresh random streams (up to [`MAX_ATTEMPTS`] times) until its
//! forced event happened in the window and the ego braked within [`REACTION_S`] of it: the
//! traffic around the event (free lanes, the ego's own speed plan) is not fully predictable
//! before simulating.

use super::agents::{ObjectClass, PedPhase, Pedestrian, Vehicle};
use super::config::SynthConfig;
use super::map::{Crosswalk, RoadMap};
use super::sim::{Event, Simulation};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Simulations tried per scene before giving up.
pub const MAX_ATTEMPTS: usize = 24;
/// The ego must brake within this many seconds of the event (the nuScenes planning horizon).
pub const REACTION_S: f64 = 3.0;
/// Braking (m/s²) that counts as a reaction: clearly more than cruise-speed adjustments.
pub const REACTION_DECEL: f64 = 1.0;

/// The forced event of an anticipation scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scenario {
    LeadBrake,
    CutIn,
    CrossingPedestrian,
}

impl Scenario {
    pub const ALL: [Scenario; 3] = [Scenario::LeadBrake, Scenario::CutIn, Scenario::CrossingPedestrian];

    /// The scenario of scene `index` (None unless `synth.scenario = "anticipation"`).
    pub fn of_scene(cfg: &SynthConfig, index: usize) -> Option<Self> {
        (cfg.scenario == super::config::ScenarioMode::Anticipation).then(|| Self::ALL[index % Self::ALL.len()])
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::LeadBrake => "lead vehicle brakes",
            Self::CutIn => "cut-in",
            Self::CrossingPedestrian => "crossing pedestrian",
        }
    }
}

/// What happened to a scene's forced event.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScenarioOutcome {
    pub kind: Scenario,
    /// When the event started (None: no attempt produced it in the window).
    pub t_event: Option<f64>,
    /// Strongest ego braking (m/s², positive) within [`REACTION_S`] of the event.
    pub ego_decel: f64,
    /// Simulations it took.
    pub attempts: usize,
}

/// The scene's traffic before the simulation starts, for [`force`] to edit.
pub(super) struct Setup<'a> {
    pub map: &'a mut RoadMap,
    pub vehicles: &'a mut Vec<Vehicle>,
    pub peds: &'a mut Vec<Pedestrian>,
    pub next_id: &'a mut usize,
    pub ego_s: f64,
    pub ego_lane: usize,
    pub ego_v: f64,
    /// Seconds simulated before frame 0.
    pub warmup_s: f64,
}

/// The scripted times [`force`] sets: a cut-in and a hard brake (the simulation's triggers).
#[derive(Debug, Default)]
pub(super) struct Script {
    pub cut_in_at: Option<f64>,
    pub brake_at: Option<f64>,
}

/// A car of `lane` at `s` driving at `v`.
fn car(id: usize, map: &RoadMap, lane: usize, s: f64, v: f64) -> Vehicle {
    Vehicle {
        id,
        class: ObjectClass::Car,
        size: [4.6, 1.85, 1.55],
        color: [200, 30, 35],
        s,
        d: map.layout.center(lane),
        dir: map.layout.direction(lane),
        v,
        a: 0.0,
        v0: v,
        odo: 0.0,
        lane,
        lc: None,
        brake: None,
        parked: false,
    }
}

/// Edits the scene so that `kind` can happen at a time drawn in the window; None when this
/// scene cannot carry it (a cut-in needs a second forward lane; a crossing must not fall in a
/// junction).
pub(super) fn force<R: Rng>(rng: &mut R, cfg: &SynthConfig, kind: Scenario, st: Setup) -> Option<Script> {
    let [w0, w1] = cfg.event_window_s;
    let t = rng.gen_range(w0..=w1);
    // Where the ego will roughly be when the event starts.
    let s_then = st.ego_s + st.ego_v * (t + st.warmup_s);
    let clear = |vs: &mut Vec<Vehicle>, lanes: &[usize], lo: f64, hi: f64| vs.retain(|v| !(lanes.contains(&v.lane) && v.s > lo && v.s < hi));
    match kind {
        Scenario::LeadBrake => {
            // A lead car 20–30 m ahead at the ego's speed, nothing between.
            let s = s_then + rng.gen_range(20.0..30.0);
            clear(st.vehicles, &[st.ego_lane], st.ego_s - 5.0, s + 30.0);
            st.vehicles.push(car(*st.next_id, st.map, st.ego_lane, s - st.ego_v * (t + st.warmup_s), st.ego_v));
            *st.next_id += 1;
            Some(Script { brake_at: Some(t), cut_in_at: None })
        }
        Scenario::CutIn => {
            let fwd = st.map.layout.forward_lanes();
            let lane = [st.ego_lane.wrapping_sub(1), st.ego_lane + 1].into_iter().find(|l| fwd.contains(l))?;
            // A slower car of the next lane 10–18 m ahead of the ego when it cuts in.
            let v = st.ego_v * rng.gen_range(0.55..0.75);
            let s = s_then + rng.gen_range(10.0..18.0);
            let s0 = s - v * (t + st.warmup_s);
            clear(st.vehicles, &[lane, st.ego_lane], st.ego_s - 5.0, s_then + 60.0);
            st.vehicles.push(car(*st.next_id, st.map, lane, s0, v));
            *st.next_id += 1;
            Some(Script { cut_in_at: Some(t), brake_at: None })
        }
        Scenario::CrossingPedestrian => {
            // A crossing far enough ahead that the pedestrian may step out (every vehicle can
            // stop at 3 m/s²), close enough that the ego must brake for it.
            let s_cw = s_then + st.ego_v * st.ego_v / 6.0 + rng.gen_range(7.0..14.0);
            if st.map.junctions.iter().any(|j| s_cw > j.s_in - 15.0 && s_cw < j.s_out + 15.0) || s_cw > st.map.length() - 20.0 {
                return None;
            }
            let all: Vec<usize> = (0..st.map.layout.n_lanes).collect();
            clear(st.vehicles, &all, st.ego_s - 5.0, s_cw + 80.0);
            st.peds.retain(|p| (st.map.crosswalks[p.crosswalk].s - s_cw).abs() > 30.0);
            st.map.crosswalks.push(Crosswalk { s: s_cw, half_depth: 1.5 });
            let side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            let d_start = side * (st.map.layout.half_width() + st.map.sidewalk * 0.5);
            st.peds.push(Pedestrian {
                id: *st.next_id,
                crosswalk: st.map.crosswalks.len() - 1,
                s: s_cw,
                d: d_start,
                d_start,
                speed: rng.gen_range(1.0..1.4),
                wait_until: t,
                phase: PedPhase::Waiting,
                size: [0.6, 0.6, 1.75],
                color: [180, 40, 40],
            });
            *st.next_id += 1;
            Some(Script::default())
        }
    }
}

/// When the forced event of `kind` started in `sim` (the first one in the window), and the
/// strongest ego braking within [`REACTION_S`] after it.
pub fn occurrence(cfg: &SynthConfig, kind: Scenario, sim: &Simulation) -> Option<(f64, f64)> {
    let [w0, w1] = cfg.event_window_s;
    // The trigger fires on the first simulation sub-step at or after the drawn time.
    let slack = 1.0 / (cfg.fps as f64 * cfg.substeps as f64) + 1e-9;
    let t = sim
        .events
        .iter()
        .filter_map(|e| match (*e, kind) {
            (Event::HardBrake { t, .. }, Scenario::LeadBrake) | (Event::CutIn { t, .. }, Scenario::CutIn) | (Event::PedestrianCrossing { t, .. }, Scenario::CrossingPedestrian) => Some(t),
            _ => None,
        })
        .find(|&t| t >= w0 && t <= w1 + slack)?;
    Some((t, ego_decel_after(cfg, sim, t)))
}

/// The strongest ego braking (positive m/s²) in the frames within [`REACTION_S`] after `t`.
pub fn ego_decel_after(cfg: &SynthConfig, sim: &Simulation, t: f64) -> f64 {
    let fps = cfg.fps as f64;
    sim.ego
        .iter()
        .enumerate()
        .filter(|(f, _)| (*f as f64 / fps) >= t && (*f as f64 / fps) <= t + REACTION_S)
        .map(|(_, e)| -e.accel)
        .fold(0.0, f64::max)
}

/// Scenes of each scenario among `scenes` (empty unless the world is an anticipation world).
pub fn mix(cfg: &SynthConfig, scenes: impl IntoIterator<Item = usize>) -> Vec<(Scenario, usize)> {
    let mut counts = std::collections::BTreeMap::new();
    for i in scenes {
        if let Some(k) = Scenario::of_scene(cfg, i) {
            *counts.entry(k).or_insert(0) += 1;
        }
    }
    counts.into_iter().collect()
}

/// "n lead vehicle brakes, m cut-in, …" (empty for no anticipation scenes).
pub fn mix_text(mix: &[(Scenario, usize)]) -> String {
    mix.iter().map(|(k, n)| format!("{n} {}", k.name())).collect::<Vec<_>>().join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::config::ScenarioMode;
    use crate::world::sim::simulate;

    #[test]
    fn every_anticipation_scene_has_its_event_in_the_window_and_the_ego_brakes_after_it() {
        let cfg = SynthConfig { scenario: ScenarioMode::Anticipation, frames_per_scene: 24, event_window_s: [0.25, 0.75], scenery: false, ..Default::default() };
        cfg.validate().unwrap();
        let scenes = 0..12;
        for i in scenes.clone() {
            let sim = simulate(&cfg, i);
            let out = sim.scenario.unwrap_or_else(|| panic!("scene {i}: no scenario recorded"));
            assert_eq!(Some(out.kind), Scenario::of_scene(&cfg, i));
            let t = out.t_event.unwrap_or_else(|| panic!("scene {i} ({:?}): the event did not happen in {} attempts", out.kind, out.attempts));
            assert!((0.25..=0.76).contains(&t), "scene {i}: event at {t} s");
            // The event is in the simulation's own record, of the right kind, at that time.
            let seen = sim.events.iter().any(|e| match (*e, out.kind) {
                (Event::HardBrake { t: te, .. }, Scenario::LeadBrake) | (Event::CutIn { t: te, .. }, Scenario::CutIn) | (Event::PedestrianCrossing { t: te, .. }, Scenario::CrossingPedestrian) => te == t,
                _ => false,
            });
            assert!(seen, "scene {i}: {:?} at {t} not among {:?}", out.kind, sim.events);
            // The ego's recorded acceleration shows the reaction within the planning horizon,
            // and its speed 3 s later is lower than at the event.
            let decel = ego_decel_after(&cfg, &sim, t);
            assert!(decel >= REACTION_DECEL && (decel - out.ego_decel).abs() < 1e-12, "scene {i} ({:?}): braking {decel} m/s²", out.kind);
            let f = |s: f64| ((s * cfg.fps as f64).round() as usize).min(sim.ego.len() - 1);
            assert!(sim.ego[f(t + REACTION_S)].speed < sim.ego[f(t)].speed, "scene {i} ({:?}): the ego did not slow down", out.kind);
        }
        let m = mix(&cfg, scenes);
        assert_eq!(m, vec![(Scenario::LeadBrake, 4), (Scenario::CutIn, 4), (Scenario::CrossingPedestrian, 4)]);
        assert_eq!(mix_text(&m), "4 lead vehicle brakes, 4 cut-in, 4 crossing pedestrian");
        // A random world has no forced scenario and no mix.
        let random = SynthConfig { frames_per_scene: 24, ..Default::default() };
        assert!(simulate(&random, 0).scenario.is_none() && mix(&random, 0..5).is_empty());
        let bad = SynthConfig { event_window_s: [1.0, 0.5], ..cfg };
        assert!(bad.validate().unwrap_err().to_string().contains("synth.event_window_s"));
    }
}
