//! The synthetic world at one frame as a NAVSIM [`PdmScene`]: map polygons, route, speed limit
//! and every object's real future, in the frame the PDM score wants (the ego's rear axle at the
//! current frame is the origin, x forward, y left; `metrics/pdms/scene.rs`). The world's ego
//! pose is its rear axle already, so only a rigid transform is needed.
//!
//! Choices, each because the synthetic world has no direct equivalent of a nuPlan map field:
//! - drivable area = every road, side-road and junction polygon of the map; intersections =
//!   the junction squares;
//! - lanes: pieces of one route lane share an id (`route_l<i>`), as the scene format allows, so
//!   that crossing from one road piece to the next is not mistaken for straddling two lanes;
//!   side-road lanes keep their own ids;
//! - route centre line = the centre of the ego's (target) lane along its route, from 10 m behind
//!   to well beyond what 4 s at the speed limit can reach;
//! - speed limit = `cfg.ego_speed_max`, the highest cruise speed the world lets its ego choose
//!   (the world draws its agents' desired speeds separately and does not store them);
//! - objects: their states at 0.1 s steps from the 10 or 12 Hz frames by linear interpolation,
//!   up to 4.9 s where simulated (NAVSIM's TTC looks 0.9 s past the 4 s horizon) and at least to
//!   4.0 s (else an error: the frame is too close to the end of the simulation);
//! - the initial steering angle is left unknown, as in NAVSIM (its ego status has none);
//! - polygons and objects far from the ego are dropped (they cannot be reached in 4 s) to keep
//!   the point-in-polygon tests cheap.

use crate::metrics::pdms::{InitialEgoState, LanePolygon, ObjectClass, ObjectState, PdmScene, TrackedObject};
use crate::world::agents::ObjectClass as WorldClass;
use crate::world::geom::{wrap_angle, Pose2};
use crate::world::sim::ObjectState as WorldObject;
use crate::world::truth::map_truth;
use crate::world::{SceneSim, SynthConfig};
use anyhow::{bail, Result};
use std::collections::BTreeSet;

/// Simulation step of the PDM score (s).
const DT: f64 = 0.1;
/// States required (0 … 4.0 s) and wanted (0 … 4.9 s).
const MIN_STATES: usize = 41;
const MAX_STATES: usize = 50;
/// Objects whose every state stays farther than this from the ego's start are dropped (m).
const OBJECT_RADIUS_M: f64 = 120.0;
/// Polygons with no vertex within this distance are dropped (m); junction squares have ≤ 4
/// vertices per side, so the margin covers their side length.
const POLYGON_RADIUS_M: f64 = 160.0;

fn pdm_class(c: WorldClass) -> ObjectClass {
    match c {
        WorldClass::Car | WorldClass::Truck => ObjectClass::Vehicle,
        WorldClass::Pedestrian => ObjectClass::Pedestrian,
        WorldClass::TrafficCone | WorldClass::Barrier => ObjectClass::Static,
    }
}

fn near(poly: &[[f64; 2]]) -> bool {
    poly.iter().any(|p| p[0].hypot(p[1]) <= POLYGON_RADIUS_M)
}

/// The state of object `id` at fractional frame `pos` in the frame `ego`, linearly interpolated
/// between the two frames around it (absent unless present in both).
fn object_at(objects: &[Vec<WorldObject>], id: usize, pos: f64, ego: &Pose2) -> Option<ObjectState> {
    let a = pos.floor() as usize;
    let frac = pos - a as f64;
    let find = |f: usize| objects.get(f).and_then(|v| v.binary_search_by_key(&id, |o| o.id).ok().map(|i| &v[i]));
    let oa = find(a)?;
    let ob = if frac < 1e-9 { oa } else { find(a + 1)? };
    let lerp = |x: f64, y: f64| x + frac * (y - x);
    let (x, y) = (lerp(oa.pose.x, ob.pose.x), lerp(oa.pose.y, ob.pose.y));
    let yaw = oa.pose.yaw + frac * wrap_angle(ob.pose.yaw - oa.pose.yaw);
    let (vx, vy) = (lerp(oa.velocity[0], ob.velocity[0]), lerp(oa.velocity[1], ob.velocity[1]));
    let rel = ego.relative(&Pose2::new(x, y, yaw));
    let (c, s) = (ego.yaw.cos(), ego.yaw.sin());
    Some(ObjectState {
        x: rel.x,
        y: rel.y,
        yaw: rel.yaw,
        length: oa.size[0],
        width: oa.size[1],
        velocity_x: c * vx + s * vy,
        velocity_y: -s * vx + c * vy,
    })
}

/// The PDM scene of `frame` of the simulated scene `sim` (see the module docs).
pub fn synthetic_pdm_scene(cfg: &SynthConfig, sim: &SceneSim, frame: usize) -> Result<PdmScene> {
    let s = &sim.sim;
    let fps = cfg.fps as f64;
    let available = s.ego.len();
    // frames needed for 4.0 s of future (t = 4.0 may fall between two frames at 12 Hz)
    let last_needed = frame + ((MIN_STATES - 1) as f64 * DT * fps - 1e-9).ceil() as usize;
    if last_needed >= available {
        bail!(
            "scene {} frame {frame}: the PDM score needs 4 s of simulated future (frame {last_needed}), but the \
             simulation has {available} frames (raise tail_seconds or pick an earlier frame)",
            sim.index
        );
    }
    let e = &s.ego[frame];
    let ego = e.pose;
    let to_ego = |p: [f64; 2]| {
        let (x, y) = ego.to_local(p[0], p[1]);
        [x, y]
    };
    let map = map_truth(&s.map);
    let drivable: Vec<Vec<[f64; 2]>> =
        map.drivable.iter().map(|a| a.polygon.iter().map(|&p| to_ego(p)).collect::<Vec<_>>()).filter(|p| near(p)).collect();
    let intersections: Vec<Vec<[f64; 2]>> = map
        .drivable
        .iter()
        .filter(|a| a.id.starts_with("junction_"))
        .map(|a| a.polygon.iter().map(|&p| to_ego(p)).collect::<Vec<_>>())
        .filter(|p| near(p))
        .collect();
    let lanes: Vec<LanePolygon> = map
        .lanes
        .iter()
        .map(|l| {
            let id = if l.id.starts_with('r') { format!("route_l{}", l.lane_index) } else { l.id.clone() };
            LanePolygon { id, polygon: l.polygon.iter().map(|&p| to_ego(p)).collect() }
        })
        .filter(|l| near(&l.polygon))
        .collect();

    let speed_limit = cfg.ego_speed_max;
    let lane_d = s.map.layout.center(e.lane);
    let ahead = 30.0 + 1.5 * speed_limit * 4.0;
    let n_pts = (10.0 + ahead).ceil() as usize;
    let route_centerline: Vec<[f64; 2]> = (0..=n_pts)
        .map(|i| {
            let (x, y) = s.map.point_at(e.s - 10.0 + i as f64, lane_d);
            to_ego([x, y])
        })
        .collect();

    let n_states = (0..MAX_STATES).take_while(|&k| frame as f64 + k as f64 * DT * fps <= (available - 1) as f64 + 1e-9).count();
    let ids: BTreeSet<usize> = (frame..=(frame + ((n_states - 1) as f64 * DT * fps).ceil() as usize).min(available - 1))
        .flat_map(|f| s.objects[f].iter().map(|o| o.id))
        .collect();
    let mut objects = Vec::new();
    for id in ids {
        let states: Vec<Option<ObjectState>> =
            (0..n_states).map(|k| object_at(&s.objects, id, frame as f64 + k as f64 * DT * fps, &ego)).collect();
        let reachable = states.iter().flatten().any(|st| st.x.hypot(st.y) <= OBJECT_RADIUS_M);
        if !reachable {
            continue;
        }
        let class = s.objects[frame..].iter().flat_map(|v| v.iter()).find(|o| o.id == id).map(|o| pdm_class(o.class));
        let Some(class) = class else { continue };
        objects.push(TrackedObject { id: format!("obj{id}"), class, states });
    }
    let scene = PdmScene {
        ego: InitialEgoState {
            velocity_x: e.speed,
            velocity_y: 0.0,
            acceleration_x: e.accel,
            acceleration_y: e.speed * e.yaw_rate,
            yaw_rate: e.yaw_rate,
            steering_angle: None,
        },
        drivable_area: drivable,
        lanes,
        intersections,
        route_centerline,
        speed_limit_mps: speed_limit,
        objects,
    };
    scene.validate(MIN_STATES)?;
    Ok(scene)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::cases::{headings_of, synthetic_case};
    use crate::eval::cases::EvalCase;
    use crate::eval::score::{score, EvalConfig};
    use crate::metrics::pdms::{pdm_score, PdmConfig};

    #[test]
    fn ground_truth_scores_high_and_swerving_off_road_fails_dac() {
        let cfg = SynthConfig { scenes: 6, frames_per_scene: 24, ..Default::default() };
        let pdm_cfg = PdmConfig::default();
        let mut cases = Vec::new();
        for scene in 0..6 {
            let sim = SceneSim::new(&cfg, scene).unwrap();
            let case = synthetic_case(&cfg, &sim, scene, 12, 8, true).unwrap();
            let pdm = case.pdm.as_ref().unwrap();
            pdm.validate(MAX_STATES).unwrap();
            // the frame is the ego's rear axle: the ego's lane centre passes under it, and the
            // objects at t = 0 are the case's current boxes
            let near_lane = pdm.route_centerline.iter().map(|p| p[0].hypot(p[1])).fold(f64::MAX, f64::min);
            assert!(near_lane < 1.0, "scene {scene}: route centre line {near_lane} m from the ego");
            let first = pdm.objects.iter().find_map(|o| o.states[0]).unwrap();
            assert!(case.current_objects.iter().any(|b| (b.x - first.x).abs() < 1e-9 && (b.y - first.y).abs() < 1e-9));
            let gt = pdm_score(pdm, &case.gt, &pdm_cfg).unwrap();
            assert_eq!((gt.nc, gt.dac), (1.0, 1.0), "scene {scene}: the recorded drive neither collides nor leaves the road");
            // 30 m to the right within 4 s, headings along the new path
            let swerve: Vec<[f64; 2]> =
                case.gt.iter().enumerate().map(|(k, w)| [w[0], w[1] - 30.0 * (0.5 * (k + 1) as f64 / 4.0).powi(2)]).collect();
            let r = pdm_score(pdm, &headings_of(&swerve), &pdm_cfg).unwrap();
            assert_eq!((r.dac, r.score), (0.0, 0.0), "scene {scene}");
            cases.push(case);
        }
        let gt: Vec<Vec<[f64; 3]>> = cases.iter().map(|c| c.gt.clone()).collect();
        let s = score(&cases, &gt, &EvalConfig::default()).unwrap();
        let p = s.pdms.unwrap();
        assert_eq!(p.scenes, 6);
        assert!(p.score > 0.8 && p.dac == 1.0, "ground truth PDMS {p:?}");
        assert_eq!(s.l2_m.default.avg, Some(0.0));
        // six waypoints are not a NAVSIM trajectory: no PDMS
        let six: Vec<EvalCase> = cases.iter().map(|c| EvalCase { gt: c.gt[..6].to_vec(), mask: c.mask[..6].to_vec(), objects: c.objects[..6].to_vec(), ..c.clone() }).collect();
        let preds: Vec<Vec<[f64; 3]>> = six.iter().map(|c| c.gt.clone()).collect();
        assert!(score(&six, &preds, &EvalConfig::default()).unwrap().pdms.is_none());
    }
}
