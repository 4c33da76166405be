//! The traffic simulation of one scene: IDM car following for every vehicle (ego included),
//! lane changes, scripted cut-ins and hard braking, pedestrians at crossings, and the ego's
//! bicycle model. Produces the state of everything at every frame (rendered frames plus the
//! ground-truth tail).

use super::agents::{idm_accel, LaneChange, ObjectClass, PedPhase, Pedestrian, StaticObject, Vehicle, MAX_BRAKE};
use super::config::SynthConfig;
use super::ego::{Ego, EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER};
use super::geom::{rng_for, Pose2};
use super::map::{generate_map, MapParams, RoadMap};
use super::populate::{spawn_pedestrians, spawn_scenery, spawn_statics, spawn_vehicles, Clearance};
use super::caption::Weather;
use super::scenario::{force, occurrence, Scenario, ScenarioOutcome, Setup, MAX_ATTEMPTS, REACTION_DECEL};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Seconds simulated before frame 0 so that traffic settles.
const WARMUP_S: f64 = 2.0;

/// Ego state at one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct EgoState {
    /// Rear-axle pose (global).
    pub pose: Pose2,
    /// Speed (m/s).
    pub speed: f64,
    /// Longitudinal acceleration (m/s²).
    pub accel: f64,
    /// Yaw rate (rad/s).
    pub yaw_rate: f64,
    /// Route arc length.
    pub s: f64,
    /// Lateral offset from the reference line.
    pub d: f64,
    /// Lane (target lane during a lane change).
    pub lane: usize,
}

/// One object's state at one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectState {
    /// Stable id within the scene.
    pub id: usize,
    /// Class.
    pub class: ObjectClass,
    /// Box-centre pose on the ground (global).
    pub pose: Pose2,
    /// Length, width, height (m).
    pub size: [f64; 3],
    /// Global velocity (m/s).
    pub velocity: [f64; 2],
    /// Longitudinal acceleration (m/s²).
    pub accel: f64,
    /// Whether the object can move (vehicles in lanes, pedestrians).
    pub dynamic: bool,
    /// Lane index for lane vehicles.
    pub lane: Option<usize>,
    /// Route arc length and lateral offset (lane vehicles and pedestrians).
    pub sd: Option<(f64, f64)>,
    /// Render colour.
    pub color: [u8; 3],
}

/// Scripted or spontaneous events, kept for captions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// Vehicle `id` ahead of the ego brakes hard from time `t`.
    HardBrake { t: f64, id: usize },
    /// Vehicle `id` cuts in front of the ego from time `t`.
    CutIn { t: f64, id: usize },
    /// Pedestrian `id` steps onto a crossing ahead of the ego (within 80 m) at time `t`.
    PedestrianCrossing { t: f64, id: usize },
}

/// All frames of a simulated scene.
#[derive(Debug, Clone)]
pub struct Simulation {
    /// The map.
    pub map: RoadMap,
    /// One entry per simulated frame (rendered frames first, then the tail).
    pub ego: Vec<EgoState>,
    /// Objects per simulated frame.
    pub objects: Vec<Vec<ObjectState>>,
    /// Unannotated scenery boxes (static).
    pub scenery: Vec<StaticObject>,
    /// Events that happened.
    pub events: Vec<Event>,
    /// Light and weather (render style and captions).
    pub weather: Weather,
    /// The forced event of an anticipation scene (`synth.scenario`), None otherwise.
    pub scenario: Option<ScenarioOutcome>,
}

struct World {
    map: RoadMap,
    ego: Ego,
    vehicles: Vec<Vehicle>,
    peds: Vec<Pedestrian>,
    statics: Vec<StaticObject>,
    t: f64,
    rng: ChaCha8Rng,
    cut_in_at: Option<f64>,
    brake_at: Option<f64>,
    render_end: f64,
    events: Vec<Event>,
    lane_change_rate: f64,
    ego_lane_change_rate: f64,
}

/// Simulates scene `index` of the dataset described by `cfg`. An anticipation scene
/// (`synth.scenario`) is simulated again with fresh streams until its forced event happened in
/// the window and the ego reacted (see `world::scenario`); `scenario.t_event` is None when no
/// attempt managed it.
pub fn simulate(cfg: &SynthConfig, index: usize) -> Simulation {
    let Some(kind) = Scenario::of_scene(cfg, index) else { return simulate_attempt(cfg, index, None) };
    let mut attempt = 0;
    loop {
        let mut sim = simulate_attempt(cfg, index, Some((kind, attempt)));
        attempt += 1;
        let seen = occurrence(cfg, kind, &sim).filter(|&(_, decel)| decel >= REACTION_DECEL);
        if seen.is_some() || attempt == MAX_ATTEMPTS {
            sim.scenario = Some(ScenarioOutcome { kind, t_event: seen.map(|s| s.0), ego_decel: seen.map_or(0.0, |s| s.1), attempts: attempt });
            return sim;
        }
    }
}

fn simulate_attempt(cfg: &SynthConfig, index: usize, forced: Option<(Scenario, usize)>) -> Simulation {
    // Random streams per purpose; an anticipation scene's attempts draw fresh ones.
    let stream = |purpose: &str| match forced {
        None => rng_for(cfg.seed, index, purpose),
        Some((_, a)) => rng_for(cfg.seed, index, &format!("{purpose}#{a}")),
    };
    let mut rng = stream("map");
    let frames = cfg.simulated_frames();
    let total_t = frames as f64 / cfg.fps as f64 + WARMUP_S;
    let params = MapParams {
        min_length: 40.0 + cfg.ego_speed_max * total_t * 1.2 + 170.0,
        intersection_prob: cfg.intersection_prob,
        crossing_prob: cfg.crossing_prob,
    };
    let yaw0 = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
    let mut map = generate_map(&mut rng, &params, yaw0);
    let clear = Clearance::new(&map);
    let scenery = if cfg.scenery { spawn_scenery(&mut rng, &map, &clear) } else { Vec::new() };

    let mut arng = stream("agents");
    let fwd = map.layout.forward_lanes();
    let ego_lane = arng.gen_range(fwd.clone());
    let ego_s = arng.gen_range(15.0..30.0);
    let speed_limit = arng.gen_range(9.0..14.0);
    let mut next_id = 0;
    let mut vehicles = spawn_vehicles(&mut arng, cfg, &map, ego_s, ego_lane, speed_limit, &mut next_id);
    let mut peds = spawn_pedestrians(&mut arng, cfg, &map, &mut next_id);
    let statics = spawn_statics(&mut arng, cfg, &map, &clear, &mut next_id);
    let render_end = cfg.frames_per_scene as f64 / cfg.fps as f64;
    let mut cut_in_at = arng.gen_bool(cfg.cut_in_prob).then(|| arng.gen_range(0.0..(render_end - 1.0).max(0.1)));
    let mut brake_at = arng.gen_bool(cfg.hard_brake_prob).then(|| arng.gen_range(0.0..(render_end - 0.5).max(0.1)));
    let mut erng = stream("ego");
    let v_init = erng.gen_range(cfg.ego_speed_min..=cfg.ego_speed_max);
    let mut ego_lane_change_rate = cfg.ego_lane_change_rate;
    if let Some((kind, _)) = forced {
        // Only the forced event, and an ego that keeps its lane (it must react, not swerve).
        let setup = Setup { map: &mut map, vehicles: &mut vehicles, peds: &mut peds, next_id: &mut next_id, ego_s, ego_lane, ego_v: v_init, warmup_s: WARMUP_S };
        let script = force(&mut arng, cfg, kind, setup).unwrap_or_default();
        (cut_in_at, brake_at, ego_lane_change_rate) = (script.cut_in_at, script.brake_at, 0.0);
    }
    let ego = Ego::new(&mut erng, &map, ego_s, ego_lane, v_init, (cfg.ego_speed_min, cfg.ego_speed_max), (-WARMUP_S, total_t));

    let mut w = World {
        map,
        ego,
        vehicles,
        peds,
        statics,
        t: -WARMUP_S,
        rng: erng,
        cut_in_at,
        brake_at,
        render_end,
        events: Vec::new(),
        lane_change_rate: cfg.agent_lane_change_rate,
        ego_lane_change_rate,
    };
    let dt = 1.0 / (cfg.fps as f64 * cfg.substeps as f64);
    let warm_steps = (WARMUP_S / dt).round() as usize;
    for _ in 0..warm_steps {
        w.step(dt);
    }
    w.t = 0.0;
    let mut ego_states = Vec::with_capacity(frames);
    let mut objects = Vec::with_capacity(frames);
    for f in 0..frames {
        if f > 0 {
            for _ in 0..cfg.substeps {
                w.step(dt);
            }
            w.t = f as f64 / cfg.fps as f64;
        }
        ego_states.push(w.ego_state());
        objects.push(w.object_states());
    }
    let weather = match stream("weather").gen_range(0..10) {
        0..=4 => Weather::Clear,
        5..=7 => Weather::Overcast,
        _ => Weather::Dusk,
    };
    Simulation { map: w.map, ego: ego_states, objects, scenery, events: w.events, weather, scenario: None }
}

/// Whether two lateral positions overlap for vehicles of widths `wa`, `wb`.
fn overlaps(da: f64, db: f64, wa: f64, wb: f64) -> bool {
    (da - db).abs() < 0.5 * (wa + wb) + 0.4
}

impl World {
    fn step(&mut self, dt: f64) {
        self.events_and_lane_changes(dt);
        self.update_pedestrians(dt);
        let hw = self.map.layout.half_width();
        let blocked: Vec<f64> = self
            .map
            .crosswalks
            .iter()
            .enumerate()
            .filter(|(ci, _)| self.peds.iter().any(|p| p.crosswalk == *ci && p.blocks_road(hw)))
            .map(|(_, c)| c.s)
            .collect();
        let half_depth = 1.5 + 1.0;
        // Vehicle accelerations (computed from the same snapshot, then applied).
        let mut acc = vec![0.0; self.vehicles.len()];
        for (i, v) in self.vehicles.iter().enumerate() {
            if v.parked {
                continue;
            }
            let (mut gap, mut dv) = (f64::INFINITY, 0.0);
            for (j, o) in self.vehicles.iter().enumerate() {
                if i == j || o.dir != v.dir || o.parked {
                    continue;
                }
                let ahead = v.dir * (o.s - v.s);
                if ahead <= 0.0 || !(overlaps(o.d, v.d, o.size[1], v.size[1]) || overlaps(o.d, v.target_d(), o.size[1], v.size[1])) {
                    continue;
                }
                let g = ahead - 0.5 * (o.size[0] + v.size[0]);
                if g < gap {
                    gap = g;
                    dv = v.v - o.v;
                }
            }
            if v.dir > 0.0 && (overlaps(self.ego.d, v.d, EGO_WIDTH, v.size[1]) || overlaps(self.ego.d, v.target_d(), EGO_WIDTH, v.size[1])) {
                let ego_c = self.ego.s + REAR_AXLE_TO_CENTER;
                let ahead = ego_c - v.s;
                if ahead > 0.0 && ahead - 0.5 * (EGO_LENGTH + v.size[0]) < gap {
                    gap = ahead - 0.5 * (EGO_LENGTH + v.size[0]);
                    dv = v.v - self.ego.v;
                }
            }
            for &cs in &blocked {
                let g = v.dir * (cs - v.dir * half_depth - v.front());
                if g > 0.0 && g < gap {
                    gap = g;
                    dv = v.v;
                }
            }
            let v0 = v.v0.min(curve_speed(&self.map, v.s, v.dir));
            let mut a = idm_accel(v.v, v0, gap, dv);
            if let Some((until, decel)) = v.brake {
                if self.t < until {
                    a = a.min(-decel);
                }
            }
            acc[i] = a;
        }
        // Ego: IDM on its cruise plan against vehicles in its lane or target lane.
        let ego_a = {
            let e = &self.ego;
            let d_t = e.target_d(&self.map, e.s + 5.0);
            let (mut gap, mut dv) = (f64::INFINITY, 0.0);
            for o in &self.vehicles {
                if o.parked || !(overlaps(o.d, e.d, o.size[1], EGO_WIDTH) || overlaps(o.d, d_t, o.size[1], EGO_WIDTH)) {
                    continue;
                }
                let g = o.s - 0.5 * o.size[0] - e.front();
                if g > -0.5 * o.size[0] && g < gap {
                    gap = g.max(0.1);
                    dv = e.v - o.dir * o.v;
                }
            }
            for &cs in &blocked {
                let g = cs - half_depth - e.front();
                if g > 0.0 && g < gap {
                    gap = g;
                    dv = e.v;
                }
            }
            idm_accel(e.v, e.desired_speed(&self.map, self.t), gap, dv).max(-MAX_BRAKE)
        };
        for (v, a) in self.vehicles.iter_mut().zip(acc) {
            if !v.parked {
                v.a = a;
                v.integrate(&self.map, dt);
            }
        }
        let delta = self.ego.steering(&self.map);
        self.ego.integrate(&self.map, ego_a, delta, dt);
        self.t += dt;
    }

    /// Scripted cut-in / hard brake, spontaneous lane changes of agents and of the ego.
    fn events_and_lane_changes(&mut self, dt: f64) {
        let ego_front = self.ego.front();
        let ego_lane = self.ego.lane;
        let fwd = self.map.layout.forward_lanes();
        if let Some(tc) = self.cut_in_at {
            if self.t >= tc && self.t < self.render_end && self.ego.lc.is_none() {
                let cand = self
                    .vehicles
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| {
                        let g = v.s - 0.5 * v.size[0] - ego_front;
                        v.dir > 0.0 && !v.parked && v.lc.is_none() && v.lane.abs_diff(ego_lane) == 1 && (4.0..25.0).contains(&g)
                            && self.map.junction_at(v.s).is_none()
                    })
                    .min_by(|a, b| a.1.s.total_cmp(&b.1.s))
                    .map(|(i, _)| i);
                if let Some(i) = cand {
                    let v = &mut self.vehicles[i];
                    let dist = (v.v * self.rng.gen_range(1.5..2.5)).max(8.0);
                    v.lc = Some(LaneChange { odo0: v.odo, dist, d0: v.d, d1: self.map.layout.center(ego_lane) });
                    v.lane = ego_lane;
                    self.events.push(Event::CutIn { t: self.t, id: v.id });
                    self.cut_in_at = None;
                }
            }
        }
        if let Some(tb) = self.brake_at {
            if self.t >= tb && self.t < self.render_end {
                let ego_d = self.ego.d;
                let lead = self
                    .vehicles
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| {
                        let g = v.s - 0.5 * v.size[0] - ego_front;
                        v.dir > 0.0 && !v.parked && overlaps(v.d, ego_d, v.size[1], EGO_WIDTH) && (0.0..50.0).contains(&g) && v.v > 3.0
                    })
                    .min_by(|a, b| a.1.s.total_cmp(&b.1.s))
                    .map(|(i, _)| i);
                if let Some(i) = lead {
                    let until = self.t + self.rng.gen_range(1.5..3.0);
                    let decel = self.rng.gen_range(5.0..8.0);
                    self.vehicles[i].brake = Some((until, decel));
                    self.events.push(Event::HardBrake { t: self.t, id: self.vehicles[i].id });
                    self.brake_at = None;
                }
            }
        }
        // Spontaneous agent lane changes into a free adjacent lane of the same direction.
        for i in 0..self.vehicles.len() {
            let v = &self.vehicles[i];
            if v.parked || v.lc.is_some() || v.brake.is_some() || !self.rng.gen_bool((self.lane_change_rate * dt).min(1.0)) {
                continue;
            }
            let target = if self.rng.gen_bool(0.5) { v.lane.wrapping_sub(1) } else { v.lane + 1 };
            if target >= self.map.layout.n_lanes || self.map.layout.direction(target) != v.dir || self.map.junction_at(v.s).is_some() {
                continue;
            }
            let d_t = self.map.layout.center(target);
            let ego_c = self.ego.s + REAR_AXLE_TO_CENTER;
            let free = self.vehicles.iter().all(|o| o.id == v.id || !overlaps(o.d, d_t, o.size[1], v.size[1]) || (o.s - v.s).abs() > 20.0)
                && (!overlaps(self.ego.d, d_t, EGO_WIDTH, v.size[1]) || (ego_c - v.s).abs() > 25.0);
            if free {
                let dist = (v.v * self.rng.gen_range(3.0..5.0)).max(12.0);
                let v = &mut self.vehicles[i];
                v.lc = Some(LaneChange { odo0: v.odo, dist, d0: v.d, d1: d_t });
                v.lane = target;
            }
        }
        // Ego lane change, away from junctions and only into a free lane.
        let e = &self.ego;
        if e.lc.is_none() && fwd.len() >= 2 && self.rng.gen_bool((self.ego_lane_change_rate * dt).min(1.0)) {
            let s = e.s;
            let near_j = self.map.junctions.iter().any(|j| s > j.s_in - 50.0 && s < j.s_out + 5.0);
            let target = if self.rng.gen_bool(0.5) { e.lane.wrapping_sub(1) } else { e.lane + 1 };
            if !near_j && fwd.contains(&target) {
                let d_t = self.map.layout.center(target);
                let free = self.vehicles.iter().all(|o| {
                    !(overlaps(o.d, d_t, o.size[1], EGO_WIDTH) || overlaps(o.target_d(), d_t, o.size[1], EGO_WIDTH))
                        || o.s - 0.5 * o.size[0] > e.front() + 12.0 + 0.5 * e.v
                        || o.s + 0.5 * o.size[0] < e.rear() - 10.0
                });
                if free {
                    let dist = (e.v * self.rng.gen_range(3.0..4.5)).max(15.0);
                    let d0 = e.target_d(&self.map, s);
                    self.ego.lc = Some(LaneChange { odo0: s, dist, d0, d1: d_t });
                    self.ego.lane = target;
                }
            }
        }
    }

    fn update_pedestrians(&mut self, dt: f64) {
        for pi in 0..self.peds.len() {
            let p = &self.peds[pi];
            match p.phase {
                PedPhase::Waiting if self.t >= p.wait_until => {
                    let c = self.map.crosswalks[p.crosswalk];
                    // Step out only if every approaching vehicle can stop comfortably (3 m/s²).
                    let safe_for = |front: f64, dir: f64, v: f64, rear: f64| {
                        let dist = dir * (c.s - dir * 2.5 - front);
                        let passed = dir * (c.s + dir * 2.5 - rear) < 0.0;
                        passed || dist > v * v / 6.0 + 5.0
                    };
                    let ego_ok = safe_for(self.ego.front(), 1.0, self.ego.v, self.ego.rear());
                    let all_ok = ego_ok
                        && self.vehicles.iter().all(|v| v.parked || safe_for(v.front(), v.dir, v.v, v.s - v.dir * v.size[0] / 2.0));
                    if all_ok {
                        self.peds[pi].phase = PedPhase::Crossing;
                        let ahead = c.s - self.ego.front();
                        if (0.0..80.0).contains(&ahead) {
                            self.events.push(Event::PedestrianCrossing { t: self.t, id: self.peds[pi].id });
                        }
                    }
                }
                PedPhase::Crossing => {
                    let p = &mut self.peds[pi];
                    p.d += p.lateral_velocity() * dt;
                    if p.d * p.d_start.signum() <= -p.d_start.abs() {
                        p.d = -p.d_start;
                        p.phase = PedPhase::Done;
                    }
                }
                _ => {}
            }
        }
    }

    fn ego_state(&self) -> EgoState {
        let e = &self.ego;
        EgoState { pose: e.pose, speed: e.v, accel: e.a, yaw_rate: e.yaw_rate, s: e.s, d: e.d, lane: e.lane }
    }

    fn object_states(&self) -> Vec<ObjectState> {
        let mut out = Vec::with_capacity(self.vehicles.len() + self.peds.len() + self.statics.len());
        let len = self.map.length();
        for v in &self.vehicles {
            // Vehicles that drove off the generated road are gone.
            if v.s < -30.0 || v.s > len + 30.0 {
                continue;
            }
            let (pose, vel) = v.world(&self.map);
            out.push(ObjectState {
                id: v.id,
                class: v.class,
                pose,
                size: v.size,
                velocity: vel,
                accel: v.a,
                dynamic: true,
                lane: Some(v.lane),
                sd: Some((v.s, v.d)),
                color: v.color,
            });
        }
        for p in &self.peds {
            let (pose, vel) = p.world(&self.map);
            out.push(ObjectState {
                id: p.id,
                class: ObjectClass::Pedestrian,
                pose,
                size: p.size,
                velocity: vel,
                accel: 0.0,
                dynamic: true,
                lane: None,
                sd: Some((p.s, p.d)),
                color: p.color,
            });
        }
        for st in &self.statics {
            out.push(ObjectState {
                id: st.id,
                class: st.class,
                pose: st.pose,
                size: st.size,
                velocity: [0.0, 0.0],
                accel: 0.0,
                dynamic: false,
                lane: None,
                sd: None,
                color: st.color,
            });
        }
        out.sort_by_key(|o| o.id);
        out
    }
}

/// Speed limit from the curvature of the lane ahead (looking 40 m ahead in the travel direction).
fn curve_speed(map: &RoadMap, s: f64, dir: f64) -> f64 {
    let mut v = f64::INFINITY;
    let mut ahead = 0.0;
    while ahead <= 40.0 {
        let k = map.curvature_at(s + dir * ahead).abs();
        if k > 1e-6 {
            let vc = (super::agents::LATERAL_ACC_COMFORT / k).sqrt();
            v = v.min((vc * vc + 2.0 * 1.5 * ahead).sqrt());
        }
        ahead += 4.0;
    }
    v
}
