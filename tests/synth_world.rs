//! Integration tests of the synthetic driving world: ground-truth consistency (boxes vs pixels,
//! waypoints vs later poses, commands vs the route, velocities vs motion), determinism of the
//! written datasets, and the benchmark entry point.

use pwm::world::camera::Camera;
use pwm::world::map::Turn;
use pwm::world::render::RenderOptions;
use pwm::world::{write_dataset, Format, Resolution, SceneSim, SynthConfig, CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT};
use std::collections::BTreeMap;
use std::path::Path;

fn small_cfg() -> SynthConfig {
    SynthConfig {
        scenes: 2,
        frames_per_scene: 24,
        hi: Resolution { height: 128, width: 224 },
        lo: Resolution { height: 64, width: 112 },
        ..Default::default()
    }
}

#[test]
fn projected_box_centres_land_on_their_objects() {
    let cfg = small_cfg();
    let (mut checked, mut own, mut differs) = (0usize, 0usize, 0usize);
    for scene in 0..4 {
        let ss = SceneSim::new(&cfg, scene).unwrap();
        let cam = ss.camera_hi;
        for f in [0, 12, 23] {
            let truth = ss.truth(&cfg, f).unwrap();
            let with = ss.render(f, &cam, RenderOptions { objects: true, ids: true }).unwrap();
            let without = ss.render(f, &cam, RenderOptions { objects: false, ids: false }).unwrap();
            let ids = with.ids.unwrap();
            let ego = pwm::world::geom::Pose2::new(truth.ego_pose[0], truth.ego_pose[1], truth.ego_pose[2]);
            for b in &truth.objects {
                let [x, y, z, ..] = b.global;
                let dist = b.ego[0].hypot(b.ego[1]);
                if b.ego[0] < 4.0 || dist > 60.0 {
                    continue;
                }
                let Some((u, v)) = cam.project_world(&ego, [x, y, z]) else { continue };
                if u < 0.0 || v < 0.0 || u >= cam.width as f64 || v >= cam.height as f64 {
                    continue;
                }
                let (px, py) = (u as u32, v as u32);
                let id = ids[(py * cam.width + px) as usize];
                checked += 1;
                assert_ne!(id, 0, "scene {scene} frame {f}: centre of object {} ({:?}) at ({u:.1},{v:.1}) shows ground/sky", b.id, b.class);
                if id == b.id as u32 + 1 {
                    own += 1;
                } else if let Some(o) = truth.objects.iter().find(|o| o.id as u32 + 1 == id) {
                    // Occluded: the occluder must be nearer to the camera.
                    let d_occ = o.ego[0].hypot(o.ego[1]);
                    assert!(d_occ < dist, "scene {scene} frame {f}: object {} at {dist:.1} m drawn over by farther object {} at {d_occ:.1} m", b.id, o.id);
                }
                if with.image.get_pixel(px, py) != without.image.get_pixel(px, py) {
                    differs += 1;
                }
            }
        }
    }
    assert!(checked >= 20, "too few visible objects checked ({checked})");
    // The rest are occluded by nearer objects (other cars, roadside buildings).
    assert!(own as f64 >= 0.6 * checked as f64, "only {own}/{checked} centres show their own object");
    assert!(differs as f64 >= 0.95 * checked as f64, "only {differs}/{checked} centre pixels differ from the empty road");
}

#[test]
fn waypoints_are_later_poses_in_the_current_frame() {
    let cfg = small_cfg();
    let ss = SceneSim::new(&cfg, 1).unwrap();
    let n = cfg.simulated_frames();
    let truths: Vec<_> = (0..n).map(|f| ss.truth(&cfg, f).unwrap()).collect();
    let step = cfg.frames_per_waypoint();
    for f in 0..cfg.frames_per_scene {
        let [x0, y0, yaw0] = truths[f].ego_pose;
        for k in 0..cfg.future_waypoints {
            let later = f + (k + 1) * step;
            assert_eq!(truths[f].waypoint_valid[k], later < n);
            if later >= n {
                continue;
            }
            let [x1, y1, yaw1] = truths[later].ego_pose;
            let (dx, dy) = (x1 - x0, y1 - y0);
            let fwd = dx * yaw0.cos() + dy * yaw0.sin();
            let left = -dx * yaw0.sin() + dy * yaw0.cos();
            let w = truths[f].waypoints[k];
            assert!((w[0] - fwd).abs() < 1e-9 && (w[1] - left).abs() < 1e-9, "frame {f} waypoint {k}");
            let dyaw = (yaw1 - yaw0 + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
            assert!((w[2] - dyaw).abs() < 1e-9);
        }
        // The ego moves forward along its route, not sideways or backwards.
        if truths[f].waypoint_valid[0] {
            assert!(truths[f].waypoints[0][0] >= -1e-6);
        }
    }
}

#[test]
fn commands_match_the_route() {
    let cfg = SynthConfig {
        frames_per_scene: 160,
        intersection_prob: 0.6,
        hi: Resolution { height: 16, width: 16 },
        lo: Resolution { height: 8, width: 8 },
        ..Default::default()
    };
    let horizon = 6 * cfg.frames_per_waypoint();
    let (mut turns, mut straights) = (0, 0);
    for scene in 0..20 {
        let ss = SceneSim::new(&cfg, scene).unwrap();
        let (map, ego) = (&ss.sim.map, &ss.sim.ego);
        for f in 0..cfg.frames_per_scene {
            let (s0, s1) = (ego[f].s, ego[f + horizon].s);
            let cmd = ss.truth(&cfg, f).unwrap().command;
            // At most a quarter of a 90° turn is behind the ego and it has left the junction
            // within 3 s: the lateral offset is then at least 0.6 R > 8 m.
            let turn_ahead = |j: &&pwm::world::map::Junction| {
                j.turn != Turn::Straight && s0 <= j.s_in + 0.25 * (j.s_out - j.s_in) && j.s_out + 2.0 <= s1
            };
            if let Some(j) = map.junctions.iter().find(turn_ahead) {
                let want = if j.turn == Turn::Left { CMD_LEFT } else { CMD_RIGHT };
                assert_eq!(cmd, want, "scene {scene} frame {f}: turn {:?} ahead", j.turn);
                turns += 1;
            }
            let all_straight = map.pieces.iter().filter(|p| p.s0 < s1 && p.s0 + p.strip.length > s0).all(|p| p.strip.curvature == 0.0);
            let same_lane = (f..=f + horizon).all(|g| ego[g].lane == ego[f].lane && (ego[g].d - ego[f].d).abs() < 0.5);
            if all_straight && same_lane {
                assert_eq!(cmd, CMD_STRAIGHT, "scene {scene} frame {f}: straight road, same lane");
                straights += 1;
            }
        }
    }
    assert!(turns > 0 && straights > 0, "scenes had {turns} turn and {straights} straight frames");
}

#[test]
fn objects_move_consistently_with_their_velocity() {
    let cfg = small_cfg();
    let ss = SceneSim::new(&cfg, 0).unwrap();
    let dt = 1.0 / cfg.fps as f64;
    for f in 0..cfg.frames_per_scene - 1 {
        let (a, b) = (ss.truth(&cfg, f).unwrap(), ss.truth(&cfg, f + 1).unwrap());
        let next: BTreeMap<usize, _> = b.objects.iter().map(|o| (o.id, o)).collect();
        for o in &a.objects {
            let Some(n) = next.get(&o.id) else { continue };
            let (dx, dy) = (n.global[0] - o.global[0], n.global[1] - o.global[1]);
            let (px, py) = (0.5 * (o.velocity[0] + n.velocity[0]) * dt, 0.5 * (o.velocity[1] + n.velocity[1]) * dt);
            assert!((dx - px).hypot(dy - py) < 0.05 + 0.02 * dx.hypot(dy), "object {} frame {f}: moved ({dx:.3},{dy:.3}) vs velocity ({px:.3},{py:.3})", o.id);
            assert_eq!(o.global[3..6], n.global[3..6], "box sizes are constant");
        }
    }
}

#[test]
fn truth_has_captions_map_and_all_classes() {
    let cfg = small_cfg();
    let mut classes = std::collections::BTreeSet::new();
    for scene in 0..4 {
        let s = pwm::world::generate_scene(&cfg, scene).unwrap();
        assert_eq!(s.frames.len(), cfg.frames_per_scene);
        assert_eq!((s.frames[0].hi.height(), s.frames[0].hi.width()), (128, 224));
        assert_eq!((s.frames[0].lo.height(), s.frames[0].lo.width()), (64, 112));
        assert!(!s.map.lanes.is_empty() && !s.map.drivable.is_empty() && s.map.route.len() > 10);
        assert!(s.map.lanes.iter().all(|l| l.polygon.len() >= 4 && l.centerline.len() >= 2));
        for f in &s.frames {
            assert!(f.truth.caption.starts_with("A ") && f.truth.caption.ends_with('.'), "{}", f.truth.caption);
            assert!(f.truth.caption.contains("the ego vehicle"));
            classes.extend(f.truth.objects.iter().map(|o| o.category.clone()));
        }
    }
    for c in ["vehicle.car", "human.pedestrian.adult", "movable_object.trafficcone", "movable_object.barrier"] {
        assert!(classes.contains(c), "no {c} in 4 scenes: {classes:?}");
    }
}

fn collect_files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.strip_prefix(root).unwrap().display().to_string(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_gives_identical_files_and_other_seeds_differ() {
    let cfg = SynthConfig { frames_per_scene: 8, ..small_cfg() };
    let dirs: Vec<_> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    write_dataset(dirs[0].path(), &cfg, Format::Native).unwrap();
    write_dataset(dirs[1].path(), &cfg, Format::Native).unwrap();
    write_dataset(dirs[2].path(), &SynthConfig { seed: 1, ..cfg.clone() }, Format::Native).unwrap();
    let (a, b, c) = (collect_files(dirs[0].path()), collect_files(dirs[1].path()), collect_files(dirs[2].path()));
    assert_eq!(a.len(), 2 * (2 * 8 + 1) + 1);
    assert!(a == b, "same seed produced different files");
    let differing = a.iter().filter(|(k, v)| c.get(*k) != Some(*v)).count();
    assert!(differing >= a.len() - 2, "only {differing} of {} files differ for another seed", a.len());
    // The other layouts are deterministic too.
    for fmt in [Format::NuScenes, Format::OpenDv] {
        let (x, y) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        write_dataset(x.path(), &cfg, fmt).unwrap();
        write_dataset(y.path(), &cfg, fmt).unwrap();
        assert!(collect_files(x.path()) == collect_files(y.path()), "{fmt:?} export is not deterministic");
    }
}

#[test]
fn bench_reports_a_rate() {
    let cfg = SynthConfig { frames_per_scene: 4, hi: Resolution { height: 32, width: 56 }, lo: Resolution { height: 16, width: 28 }, ..Default::default() };
    let fps = pwm::world::bench_frames_per_second(&cfg, 2).unwrap();
    assert!(fps.is_finite() && fps > 0.0);
    let _ = Camera::for_resolution(cfg.hi);
}

#[test]
fn bad_requests_are_errors_not_panics() {
    let cfg = small_cfg();
    let ss = SceneSim::new(&cfg, 0).unwrap();
    let e = ss.truth(&cfg, ss.len()).unwrap_err().to_string();
    assert!(e.contains("out of range"), "{e}");
    assert!(ss.render(ss.len() + 5, &ss.camera_lo, RenderOptions::default()).is_err());
    let bad = SynthConfig { fps: 7, ..cfg };
    assert!(format!("{:#}", pwm::world::generate_scene(&bad, 0).err().unwrap()).contains("synth.fps"));
}
