//! Evaluation cases of real planning shards (nuScenes, NAVSIM): the scoring truth
//! [`PlanningTruth`] that `pwm tokenize` stored in each record, as an [`EvalCase`], and for
//! NAVSIM an approximate PDM scene.
//!
//! The NAVSIM logs hold no map, so the PDM scene's map-dependent parts have stand-ins built from
//! the logged ego path (docs/data/planning.md; the report marks DAC, EP and PDMS approximate):
//! - drivable area = a corridor [`CORRIDOR_HALF_WIDTH_M`] either side of the logged path (the
//!   history poses, now and the 8 future poses), continued straight for
//!   [`EXTENSION_M`] before the first and after the last pose;
//! - route centre line = the same path with the same extensions (EP measures progress along it);
//! - lanes and intersections: none (the "straddles several lanes" rule and TTC's intersection
//!   rule are off);
//! - speed limit = the larger of [`MIN_SPEED_LIMIT_MPS`] and 1.2 × the fastest logged speed;
//! - objects: the annotated agents at 0, 0.5, …, 4 s, linearly interpolated per track to the
//!   0.1 s steps (present only between two annotated times where the track is seen at both).

use super::cases::EvalCase;
use crate::data::planning_truth::{PlanningTruth, TruthBox};
use crate::metrics::pdms::{InitialEgoState, ObjectClass, ObjectState, PdmScene, TrackedObject};
use crate::metrics::planning::Box2;
use crate::world::geom::wrap_angle;
use anyhow::{Context, Result};
use std::collections::BTreeMap;

/// Half-width of the drivable corridor around the logged path (m): a lane and a half either side.
pub const CORRIDOR_HALF_WIDTH_M: f64 = 5.0;
/// Straight continuation of the path before its start and after its end (m).
pub const EXTENSION_M: f64 = 40.0;
/// Lowest speed limit assumed (m/s; 30 mph, a common nuPlan urban limit).
pub const MIN_SPEED_LIMIT_MPS: f64 = 13.4;
/// The sub-scores whose inputs are stand-ins.
pub const APPROXIMATE_PDMS: [&str; 3] = ["dac", "ep", "score"];

const DT: f64 = 0.1;
const STATES: usize = 41;

fn box2(b: &TruthBox) -> Box2 {
    Box2 { x: b.x, y: b.y, length: b.length, width: b.width, yaw: b.yaw, class: b.class.clone() }
}

/// The case of record `index` with truth `t`; `with_pdm` adds the approximate PDM scene.
pub fn truth_case(t: &PlanningTruth, index: usize, with_pdm: bool) -> Result<EvalCase> {
    let pdm = if with_pdm { Some(approximate_pdm_scene(t).with_context(|| format!("PDM scene of sample {}", t.token))?) } else { None };
    Ok(EvalCase {
        token: t.token.clone(),
        scene: index,
        frame: 0,
        gt: t.gt.clone(),
        mask: t.mask.clone(),
        objects: t.boxes[1..].iter().map(|v| v.iter().map(box2).collect()).collect(),
        current_objects: t.boxes[0].iter().map(box2).collect(),
        ego_status: t.ego_status_13.clone(),
        command: t.command,
        pdm,
    })
}

fn pdm_class(name: &str) -> ObjectClass {
    let n = name.to_ascii_lowercase();
    if n.contains("bicycle") || n.contains("motorcycle") {
        ObjectClass::Bicycle
    } else if n.starts_with("vehicle") {
        ObjectClass::Vehicle
    } else if n.contains("pedestrian") || n.starts_with("human") {
        ObjectClass::Pedestrian
    } else {
        ObjectClass::Static
    }
}

/// The logged path (history, now, valid future) continued straight at both ends.
fn extended_path(t: &PlanningTruth) -> Vec<[f64; 2]> {
    let mut pts: Vec<[f64; 3]> = t.history_poses.clone();
    pts.push([0.0; 3]);
    pts.extend(t.gt.iter().zip(&t.mask).filter(|(_, &m)| m).map(|(g, _)| *g));
    let ahead = |p: [f64; 3], d: f64| [p[0] + d * p[2].cos(), p[1] + d * p[2].sin()];
    let mut out = vec![ahead(pts[0], -EXTENSION_M)];
    out.extend(pts.iter().map(|p| [p[0], p[1]]));
    out.push(ahead(*pts.last().expect("the current pose"), EXTENSION_M));
    out
}

/// A quadrilateral `half` either side of the segment a → b (a square around a when a = b).
fn segment_quad(a: [f64; 2], b: [f64; 2], half: f64) -> Vec<[f64; 2]> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = dx.hypot(dy);
    let (ux, uy) = if len < 1e-6 { (1.0, 0.0) } else { (dx / len, dy / len) };
    let (nx, ny) = (-uy * half, ux * half);
    // Each piece also reaches `half` beyond its ends, so bends leave no gap between pieces.
    let (a, b) = ([a[0] - ux * half, a[1] - uy * half], [b[0] + ux * half, b[1] + uy * half]);
    vec![[a[0] + nx, a[1] + ny], [a[0] - nx, a[1] - ny], [b[0] - nx, b[1] - ny], [b[0] + nx, b[1] + ny]]
}

/// The approximate PDM scene of a NAVSIM sample (see the module docs).
pub fn approximate_pdm_scene(t: &PlanningTruth) -> Result<PdmScene> {
    let path = extended_path(t);
    let drivable_area = path.windows(2).map(|w| segment_quad(w[0], w[1], CORRIDOR_HALF_WIDTH_M)).collect();
    let fastest = t.gt.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) / 0.5).fold(t.speed, f64::max);
    // Tracks by id: their box at each annotated time (0.5 s apart, index 0 = now).
    let mut tracks: BTreeMap<&str, Vec<Option<&TruthBox>>> = BTreeMap::new();
    for (k, frame) in t.boxes.iter().enumerate() {
        for b in frame {
            tracks.entry(b.id.as_str()).or_insert_with(|| vec![None; t.boxes.len()])[k] = Some(b);
        }
    }
    let per = (0.5 / DT).round() as usize;
    let objects = tracks
        .into_iter()
        .map(|(id, seen)| {
            let class = pdm_class(&seen.iter().flatten().next().expect("a track is seen once").class);
            let states = (0..STATES)
                .map(|k| {
                    let (i, frac) = (k / per, (k % per) as f64 / per as f64);
                    let a = seen.get(i).copied().flatten()?;
                    let b = if frac == 0.0 { a } else { seen.get(i + 1).copied().flatten()? };
                    let lerp = |x: f64, y: f64| x + frac * (y - x);
                    Some(ObjectState {
                        x: lerp(a.x, b.x),
                        y: lerp(a.y, b.y),
                        yaw: a.yaw + frac * wrap_angle(b.yaw - a.yaw),
                        length: a.length.max(0.1),
                        width: a.width.max(0.1),
                        velocity_x: lerp(a.vx, b.vx),
                        velocity_y: lerp(a.vy, b.vy),
                    })
                })
                .collect();
            TrackedObject { id: id.to_string(), class, states }
        })
        .collect();
    let e = &t.ego_status_13;
    let scene = PdmScene {
        ego: InitialEgoState {
            velocity_x: e[0] as f64,
            velocity_y: e[1] as f64,
            acceleration_x: e[2] as f64,
            acceleration_y: e[3] as f64,
            yaw_rate: e[4] as f64,
            steering_angle: None,
        },
        drivable_area,
        lanes: vec![],
        intersections: vec![],
        route_centerline: path,
        speed_limit_mps: MIN_SPEED_LIMIT_MPS.max(1.2 * fastest),
        objects,
    };
    scene.validate(STATES)?;
    Ok(scene)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::pdms::{pdm_score, PdmConfig};

    fn truth(with_car_ahead: bool) -> PlanningTruth {
        let gt: Vec<[f64; 3]> = (1..=8).map(|k| [4.0 * k as f64 * 0.5, 0.0, 0.0]).collect();
        let car = || TruthBox { id: "car".into(), class: "vehicle".into(), x: 8.0, y: 0.0, length: 4.5, width: 2.0, yaw: 0.0, vx: 0.0, vy: 0.0 };
        let boxes = (0..=8).map(|_| if with_car_ahead { vec![car()] } else { vec![] }).collect();
        let mut ego = vec![0.0f32; 13];
        (ego[0], ego[5], ego[12]) = (4.0, 4.0, 1.0);
        PlanningTruth { token: "t".into(), scene: "log".into(), gt, mask: vec![true; 8], boxes, ego_status_13: ego, command: 2, speed: 4.0, history_poses: vec![[-4.0, 0.0, 0.0], [-2.0, 0.0, 0.0]] }
    }

    #[test]
    fn the_logged_drive_scores_well_and_leaving_the_corridor_fails_dac() {
        let cfg = PdmConfig::default();
        let t = truth(false);
        let scene = approximate_pdm_scene(&t).unwrap();
        let gt = pdm_score(&scene, &t.gt, &cfg).unwrap();
        assert_eq!((gt.nc, gt.dac), (1.0, 1.0));
        assert!(gt.ep > 0.5, "{gt:?}");
        let swerve: Vec<[f64; 3]> = t.gt.iter().enumerate().map(|(k, w)| [w[0], w[1] + 1.5 * k as f64, 0.0]).collect();
        assert_eq!(pdm_score(&scene, &swerve, &cfg).unwrap().dac, 0.0);
        // Driving into a stopped car ahead is a collision.
        let t = truth(true);
        let hit = pdm_score(&approximate_pdm_scene(&t).unwrap(), &t.gt, &cfg).unwrap();
        assert!(hit.nc < 1.0, "{hit:?}");
        let case = truth_case(&t, 3, false).unwrap();
        assert_eq!((case.objects.len(), case.current_objects.len(), case.scene), (8, 1, 3));
        crate::eval::cases::check_case(&case).unwrap();
    }
}
