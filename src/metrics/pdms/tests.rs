//! Crafted scenes for the whole PDM pipeline (each runs in milliseconds).
//!
//! The road: straight along +x, three 3.5 m lanes (the ego's centred on y = 0), drivable area
//! exactly the three lanes, route centre line y = 0.

use super::geometry::{box_corners, convex_intersect};
use super::*;

const N: usize = 41;
const DT: f64 = 0.1;

fn rect(x0: f64, x1: f64, y0: f64, y1: f64) -> Vec<[f64; 2]> {
    vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
}

fn straight_road(ego_speed: f64, speed_limit: f64) -> PdmScene {
    let lane = |id: &str, y0: f64, y1: f64| LanePolygon { id: id.into(), polygon: rect(-80.0, 300.0, y0, y1) };
    PdmScene {
        ego: InitialEgoState { velocity_x: ego_speed, ..Default::default() },
        drivable_area: vec![rect(-80.0, 300.0, -5.25, 5.25)],
        lanes: vec![lane("right", -5.25, -1.75), lane("ego", -1.75, 1.75), lane("left", 1.75, 5.25)],
        intersections: vec![],
        route_centerline: vec![[-80.0, 0.0], [0.0, 0.0], [300.0, 0.0]],
        speed_limit_mps: speed_limit,
        objects: vec![],
    }
}

/// An object whose state at time t is `f(t) = (x, y, yaw, vx, vy)`.
fn track(id: &str, class: ObjectClass, length: f64, width: f64, f: impl Fn(f64) -> [f64; 5]) -> TrackedObject {
    let states = (0..N)
        .map(|k| {
            let [x, y, yaw, velocity_x, velocity_y] = f(k as f64 * DT);
            Some(ObjectState { x, y, yaw, length, width, velocity_x, velocity_y })
        })
        .collect();
    TrackedObject { id: id.into(), class, states }
}

fn poses(f: impl Fn(f64) -> [f64; 3]) -> Vec<[f64; 3]> {
    (1..=8).map(|i| f(0.5 * i as f64)).collect()
}

/// The scores without the simulated states, for assertion messages.
fn brief(r: &PdmResult) -> String {
    format!(
        "nc {} dac {} ep {:.3} ttc {} comfort {} score {:.3} progress {:.2} reference {:.2}",
        r.nc, r.dac, r.ep, r.ttc, r.comfort, r.score, r.progress_m, r.reference_progress_m
    )
}

fn score(scene: &PdmScene, traj: &[[f64; 3]]) -> PdmResult {
    pdm_score(scene, traj, &PdmConfig::default()).unwrap()
}

/// Whether the simulated ego box ever overlaps `obj` (independent of the fault rules).
fn ever_touches(result: &PdmResult, obj: &TrackedObject) -> bool {
    let v = VehicleParams::default();
    result.simulated.iter().zip(&obj.states).any(|(s, o)| {
        let o = o.unwrap();
        let (cx, cy) = (s.x + v.rear_axle_to_center * s.heading.cos(), s.y + v.rear_axle_to_center * s.heading.sin());
        convex_intersect(
            &box_corners(cx, cy, s.heading, v.length, v.width),
            &box_corners(o.x, o.y, o.yaw, o.length, o.width),
        )
    })
}

#[test]
fn in_lane_at_constant_speed_scores_one() {
    let scene = straight_road(10.0, 10.0);
    let r = score(&scene, &constant_velocity_trajectory(&scene));
    assert_eq!((r.nc, r.dac, r.ttc, r.comfort), (1.0, 1.0, 1.0, 1.0), "{}", brief(&r));
    assert!((r.progress_m - 40.0).abs() < 0.1, "progress {}", r.progress_m);
    assert!((r.reference_progress_m - r.progress_m).abs() < 0.1, "reference {}", r.reference_progress_m);
    assert!(r.ep > 0.99 && r.score > 0.99, "{}", brief(&r));
    assert_eq!(r.simulated.len(), N);
}

#[test]
fn swerving_off_road_fails_dac() {
    let scene = straight_road(10.0, 10.0);
    let traj = poses(|t| [10.0 * t, 9.0 * (t / 4.0).powi(2), (9.0 * t / 8.0 / 10.0).atan()]);
    let r = score(&scene, &traj);
    assert_eq!(r.dac, 0.0);
    assert_eq!(r.score, 0.0);
}

#[test]
fn stopped_ego_hit_from_behind_is_not_at_fault() {
    let mut scene = straight_road(0.0, 10.0);
    let car = track("rear", ObjectClass::Vehicle, 4.5, 2.0, |t| [-15.0 + 8.0 * t, 0.0, 0.0, 8.0, 0.0]);
    scene.objects.push(car.clone());
    let r = score(&scene, &[[0.0; 3]; 8]);
    assert!(ever_touches(&r, &car), "the scene must contain a collision");
    assert_eq!(r.nc, 1.0);
    assert_eq!(r.ttc, 1.0, "TTC skips steps where the ego is stopped");
}

#[test]
fn rear_ended_while_moving_is_not_at_fault() {
    let mut scene = straight_road(5.0, 5.0);
    let car = track("fast", ObjectClass::Vehicle, 4.5, 2.0, |t| [-12.0 + 12.0 * t, 0.0, 0.0, 12.0, 0.0]);
    scene.objects.push(car.clone());
    let r = score(&scene, &constant_velocity_trajectory(&scene));
    assert!(ever_touches(&r, &car));
    assert_eq!(r.nc, 1.0, "{}", brief(&r));
}

#[test]
fn intersections_widen_the_ttc_check() {
    // The ego curves right (radius 30 m, 6 m/s, already steering). A van parked across the
    // ahead-left, its centre 23° off the ego heading (not "ahead"), overlaps the ego box
    // projected 0.9 s straight on, but the curving ego passes it by. That overlap counts for
    // TTC only while the ego is in an intersection.
    let (radius, speed) = (30.0, 6.0);
    let wheelbase = VehicleParams::default().wheelbase;
    let mut scene = straight_road(speed, speed);
    scene.drivable_area = vec![rect(-50.0, 50.0, -50.0, 50.0)];
    scene.lanes.clear();
    scene.ego.steering_angle = Some(-(wheelbase / radius).atan());
    scene.ego.yaw_rate = -speed / radius;
    let van = track("van", ObjectClass::Vehicle, 6.0, 2.0, |_| [9.0, 3.8, std::f64::consts::FRAC_PI_2, 0.0, 0.0]);
    scene.objects.push(van.clone());
    let traj = poses(|t| {
        let phi = speed * t / radius;
        [radius * phi.sin(), -radius * (1.0 - phi.cos()), -phi]
    });
    let r = score(&scene, &traj);
    assert!(!ever_touches(&r, &van));
    assert_eq!((r.nc, r.ttc), (1.0, 1.0), "{}", brief(&r));
    scene.intersections.push(rect(-10.0, 30.0, -10.0, 10.0));
    let r = score(&scene, &traj);
    assert_eq!((r.nc, r.ttc), (1.0, 0.0), "{}", brief(&r));
    // the projected overlap is real: with docs/METRICS.md's 30° "ahead" cone the van counts anywhere
    scene.intersections.clear();
    let mut cfg = PdmConfig::default();
    cfg.scoring.ahead_angle_deg = 30.0;
    assert_eq!(pdm_score(&scene, &traj, &cfg).unwrap().ttc, 0.0);
}

#[test]
fn driving_into_a_parked_car_is_at_fault() {
    let mut scene = straight_road(10.0, 10.0);
    let car = track("parked", ObjectClass::Vehicle, 4.5, 2.0, |_| [40.0, 0.0, 0.0, 0.0, 0.0]);
    scene.objects.push(car.clone());
    let r = score(&scene, &constant_velocity_trajectory(&scene));
    assert!(ever_touches(&r, &car));
    assert_eq!((r.nc, r.score), (0.0, 0.0));
    // the reference planner brakes for it without a collision (else its progress would count 0):
    // the box centre stays behind the car's rear (40 − 2.25) minus the ego's front half (2.59)
    assert!(r.reference_progress_m > 5.0 && r.reference_progress_m < 40.0 - 2.25 - 2.588 - 1.461, "{}", brief(&r));
}

#[test]
fn hitting_a_static_object_scores_half() {
    let mut scene = straight_road(10.0, 10.0);
    scene.objects.push(track("cone", ObjectClass::Static, 0.5, 0.5, |_| [25.0, 0.5, 0.0, 0.0, 0.0]));
    let r = score(&scene, &constant_velocity_trajectory(&scene));
    assert_eq!(r.nc, 0.5);
    assert!(r.score <= 0.5 && r.score > 0.0);
}

#[test]
fn lateral_hits_count_only_when_straddling_lanes() {
    // A car in the left lane, beside the ego (centre 0.5 m ahead of its rear axle), same speed.
    let side_car = |drift: f64| {
        track("side", ObjectClass::Vehicle, 4.5, 2.0, move |t| {
            let y = (3.5 - drift * t).max(0.0);
            [0.5 + 10.0 * t, y, 0.0, 10.0, if y > 0.0 { -drift } else { 0.0 }]
        })
    };
    // (a) the ego changes lanes into it: lateral hit while straddling → at fault
    let mut scene = straight_road(10.0, 10.0);
    let car = side_car(0.0);
    scene.objects.push(car.clone());
    let traj = poses(|t| [10.0 * t, 3.5 * (t / 4.0).min(1.0).powi(2), 0.0]);
    let r = score(&scene, &traj);
    assert!(ever_touches(&r, &car));
    assert_eq!(r.nc, 0.0);
    // (b) the car drifts into the ego, which keeps its lane → not at fault
    let mut scene = straight_road(10.0, 10.0);
    let car = side_car(1.5);
    scene.objects.push(car.clone());
    let r = score(&scene, &constant_velocity_trajectory(&scene));
    assert!(ever_touches(&r, &car));
    assert_eq!(r.nc, 1.0);
}

#[test]
fn harsh_braking_is_uncomfortable_gentle_is_not() {
    let scene = straight_road(15.0, 15.0);
    // 15 m/s → 0 within 1 s (−15 m/s²), then standing
    let harsh = poses(|t| {
        let t = t.min(1.0);
        [15.0 * t - 7.5 * t * t, 0.0, 0.0]
    });
    let r = score(&scene, &harsh);
    assert_eq!(r.comfort, 0.0);
    let gentle = poses(|t| [15.0 * t - 0.5 * t * t, 0.0, 0.0]);
    let r = score(&scene, &gentle);
    assert_eq!(r.comfort, 1.0, "{}", brief(&r));
}

#[test]
fn closing_in_on_a_slower_car_fails_ttc_without_collision() {
    // The ego (10 m/s, already braking at 6 m/s²) is 3 m behind a car doing 6 m/s. Projected at
    // its current speed it closes 3.6 m within 0.9 s (TTC 0); actually it slows to 4 m/s within
    // 1 s and, even with the tracker's lag, keeps > 1 m (NC 1). Both TTC object modes (real
    // future, constant velocity) agree here.
    let front = VehicleParams::default().rear_axle_to_center + 0.5 * VehicleParams::default().length;
    let approach = |gap: f64| {
        let mut scene = straight_road(10.0, 10.0);
        scene.ego.acceleration_x = -6.0;
        let x0 = front + gap + 2.25;
        let car = track("lead", ObjectClass::Vehicle, 4.5, 2.0, move |t| [x0 + 6.0 * t, 0.0, 0.0, 6.0, 0.0]);
        scene.objects.push(car.clone());
        let traj = poses(|t| {
            let tb = t.min(1.0);
            [10.0 * tb - 3.0 * tb * tb + 4.0 * (t - tb), 0.0, 0.0]
        });
        (scene, car, traj)
    };
    let (scene, car, traj) = approach(3.0);
    for cv in [false, true] {
        let mut cfg = PdmConfig::default();
        cfg.scoring.ttc_constant_velocity_objects = cv;
        let r = pdm_score(&scene, &traj, &cfg).unwrap();
        assert!(!ever_touches(&r, &car));
        assert_eq!((r.nc, r.ttc), (1.0, 0.0), "{}", brief(&r));
    }
    // with more room the same approach passes
    let (scene, _, traj) = approach(5.0);
    assert_eq!(score(&scene, &traj).ttc, 1.0);
}

#[test]
fn standing_still_while_the_reference_drives_gets_no_progress() {
    let scene = straight_road(0.0, 10.0);
    let r = score(&scene, &[[0.0; 3]; 8]);
    assert!(r.reference_progress_m > 5.0, "{}", brief(&r));
    assert!(r.ep < 1e-6, "{}", brief(&r));
    // both below 5 m: EP = 1
    let scene = straight_road(0.0, 1.0);
    let r = score(&scene, &[[0.0; 3]; 8]);
    assert!(r.reference_progress_m <= 5.0, "{}", brief(&r));
    assert_eq!(r.ep, 1.0);
}

#[test]
fn means_and_serde() {
    let scene = straight_road(10.0, 10.0);
    let good = score(&scene, &constant_velocity_trajectory(&scene));
    let bad = score(&scene, &poses(|t| [10.0 * t, 9.0 * (t / 4.0).powi(2), 0.0]));
    let m = mean_scores(&[good.clone(), bad.clone()]).unwrap();
    assert!((m.score - 0.5 * (good.score + bad.score)).abs() < 1e-12);
    assert!((m.dac - 0.5).abs() < 1e-12 && m.simulated.is_empty());
    assert!(mean_scores(&[]).is_err());

    let json = serde_json::to_string(&scene).unwrap();
    let back: PdmScene = serde_json::from_str(&json).unwrap();
    assert_eq!(back, scene);
    let cfg: PdmConfig = serde_json::from_str(r#"{"scoring": {"weight_ep": 4.0}}"#).unwrap();
    assert_eq!(cfg.scoring.weight_ep, 4.0);
    assert_eq!(cfg.tracker, TrackerConfig::default());
    assert!(serde_json::from_str::<PdmConfig>(r#"{"scoring": {"wieght_ep": 4.0}}"#).is_err());
    let defaults = PdmConfig::default();
    let mut back: PdmConfig = serde_json::from_str(&serde_json::to_string(&defaults).unwrap()).unwrap();
    // serde_json's default float parser may be off by one ulp (π/3 here)
    assert!((back.tracker.max_steering_angle - defaults.tracker.max_steering_angle).abs() < 1e-15);
    back.tracker.max_steering_angle = defaults.tracker.max_steering_angle;
    assert_eq!(back, defaults);
    let mut bad = PdmConfig::default();
    bad.tracker.jerk_penalty = 0.0;
    assert!(pdm_score(&scene, &constant_velocity_trajectory(&scene), &bad).is_err());
}

#[test]
fn bad_input_is_an_error() {
    let mut scene = straight_road(10.0, 10.0);
    scene.objects.push(TrackedObject { id: "short".into(), class: ObjectClass::Vehicle, states: vec![None; 10] });
    let err = pdm_score(&scene, &constant_velocity_trajectory(&scene), &PdmConfig::default()).unwrap_err();
    assert!(format!("{err:#}").contains("short"));
    let scene = straight_road(10.0, 10.0);
    assert!(pdm_score(&scene, &[[f64::NAN, 0.0, 0.0]; 8], &PdmConfig::default()).is_err());
    let mut bad_road = straight_road(10.0, 10.0);
    bad_road.route_centerline = vec![[0.0, 0.0]];
    assert!(pdm_score(&bad_road, &constant_velocity_trajectory(&bad_road), &PdmConfig::default()).is_err());
}

