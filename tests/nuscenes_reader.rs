//! The nuScenes layout end to end: export synthetic scenes, read them back with
//! `data::nuscenes` and compare with the simulator's ground truth and with the official
//! nuscenes-devkit (via `tests/python/nuscenes_devkit_check.py`); corrupt inputs give errors
//! that name the file and the record.

use pwm::data::frame::load_frame;
use pwm::data::nuscenes::{NuScenes, PlanningConfig};
use pwm::world::{write_dataset, Format, Resolution, SceneSim, SynthConfig};
use std::path::{Path, PathBuf};
use std::process::Command;

fn cfg() -> SynthConfig {
    SynthConfig {
        scenes: 2,
        frames_per_scene: 30,
        hi: Resolution { height: 128, width: 224 },
        lo: Resolution { height: 32, width: 56 },
        ..Default::default()
    }
}

fn export() -> (tempfile::TempDir, SynthConfig) {
    let dir = tempfile::tempdir().unwrap();
    let c = cfg();
    write_dataset(dir.path(), &c, Format::NuScenes).unwrap();
    (dir, c)
}

#[test]
fn reader_matches_the_simulator_truth() {
    let (dir, c) = export();
    let db = NuScenes::load(dir.path(), &c.nuscenes.version).unwrap();
    assert_eq!(db.scene.len(), 2);
    assert_eq!(db.sample_data.len(), 60);
    let samples = db.planning_samples(&PlanningConfig::default()).unwrap();
    let per_scene = c.frames_per_scene.div_ceil(6);
    assert_eq!(samples.len(), 2 * per_scene);
    for (scene_idx, chunk) in samples.chunks(per_scene).enumerate() {
        let ss = SceneSim::new(&c, scene_idx).unwrap();
        for (k, s) in chunk.iter().enumerate() {
            let f = 6 * k;
            let t = ss.truth(&c, f).unwrap();
            for i in 0..3 {
                assert!((s.ego_pose[i] - t.ego_pose[i]).abs() < 1e-9, "ego pose {i} of sample {k}");
            }
            assert!(s.frame.is_file() && s.frame.to_string_lossy().contains("samples/CAM_FRONT"));
            assert_eq!(s.history.len(), 11);
            assert_eq!(s.history_valid.iter().filter(|v| **v).count(), f.min(11));
            assert_eq!(s.future.len(), 11);
            assert!(s.history.iter().chain(&s.future).all(|p| p.is_file()));
            for j in 0..6 {
                assert_eq!(s.waypoint_mask[j], k + j + 1 < per_scene, "mask {j} of sample {k}");
                if s.waypoint_mask[j] {
                    let w = t.waypoints[j];
                    assert!((s.waypoints[j][0] - w[0]).abs() < 1e-6 && (s.waypoints[j][1] - w[1]).abs() < 1e-6);
                }
            }
            if s.waypoint_mask[5] {
                assert_eq!(s.command, t.command);
            }
            // The export's CAN bus pose messages carry the simulated motion itself.
            assert_eq!(s.ego_status_source, pwm::data::nuscenes::EgoStatusSource::CanBus);
            let want = [t.velocity[0], t.velocity[1], t.acceleration[0], t.acceleration[1], t.yaw_rate, t.speed];
            assert!(want.iter().zip(&s.ego_status).all(|(w, v)| (w - v).abs() < 1e-9), "{:?} vs {want:?}", &s.ego_status[..6]);
            assert_eq!(s.ego_status[10..13].iter().sum::<f64>(), 1.0);
            // Every annotated box matches the truth in the ego frame.
            for b in &s.boxes {
                let want = t.objects.iter().find(|o| o.category == b.category && (o.ego[0] - b.center[0]).abs() < 1e-6 && (o.ego[1] - b.center[1]).abs() < 1e-6);
                let o = want.unwrap_or_else(|| panic!("box {b:?} of sample {k} not in the truth"));
                assert!((o.ego[3] - b.size[0]).abs() < 1e-9 && (o.ego[4] - b.size[1]).abs() < 1e-9 && (o.ego[5] - b.size[2]).abs() < 1e-9);
                let dyaw = (o.ego[6] - b.yaw).rem_euclid(std::f64::consts::TAU);
                assert!(!(1e-6..=std::f64::consts::TAU - 1e-6).contains(&dyaw));
            }
            let near = t.objects.iter().filter(|o| o.ego[0].hypot(o.ego[1]) <= c.nuscenes.annotation_radius_m - 0.01).count();
            assert!(s.boxes.len() >= near);
            assert_eq!(s.future_boxes.len(), 6);
        }
    }
    // Frames load at PWM's context size.
    let img = load_frame(&samples[0].frame, Resolution { height: 64, width: 112 }).unwrap();
    assert_eq!((img.width(), img.height()), (112, 64));
}

fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")
}

#[test]
fn devkit_agrees_with_the_reader() {
    let (dir, c) = export();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/nuscenes_devkit_check.py");
    let dump = dir.path().join("devkit.json");
    let py = python();
    if !py.exists() {
        eprintln!("SKIPPED devkit_agrees_with_the_reader: no Python venv at {}", py.display());
        return;
    }
    let out = Command::new(&py).arg(&script).arg(dir.path()).arg(&c.nuscenes.version).arg(&dump).output().unwrap();
    if out.status.code() == Some(3) {
        eprintln!("SKIPPED devkit_agrees_with_the_reader: {}", String::from_utf8_lossy(&out.stderr));
        return;
    }
    assert!(out.status.success(), "devkit check failed: {}", String::from_utf8_lossy(&out.stderr));
    let dk: serde_json::Value = serde_json::from_slice(&std::fs::read(&dump).unwrap()).unwrap();
    let db = NuScenes::load(dir.path(), &c.nuscenes.version).unwrap();
    let samples = db.planning_samples(&PlanningConfig::default()).unwrap();
    let dk_samples = dk["samples"].as_array().unwrap();
    assert_eq!(dk_samples.len(), samples.len());
    assert_eq!(dk["n_sample_data"].as_u64().unwrap() as usize, db.sample_data.len());
    let cam = pwm::world::camera::Camera::for_resolution(c.hi);
    let mut boxes_checked = 0;
    let mut can_checked = 0;
    for (d, s) in dk_samples.iter().zip(&samples) {
        assert_eq!(d["token"].as_str().unwrap(), s.token);
        // The ego status's motion values come from the same CAN message as the devkit reads.
        match d["can_motion"].as_array() {
            Some(m) => {
                assert_eq!(s.ego_status_source, pwm::data::nuscenes::EgoStatusSource::CanBus, "{}", s.token);
                for (i, v) in m.iter().enumerate() {
                    assert!((v.as_f64().unwrap() - s.ego_status[i]).abs() < 1e-9, "{}: ego status {i}: devkit CAN {v} vs pwm {}", s.token, s.ego_status[i]);
                }
                can_checked += 1;
            }
            None => assert_eq!(s.ego_status_source, pwm::data::nuscenes::EgoStatusSource::EgoPose, "{}", s.token),
        }
        let tr = d["ego_translation"].as_array().unwrap();
        assert!((tr[0].as_f64().unwrap() - s.ego_pose[0]).abs() < 1e-9);
        assert!((tr[1].as_f64().unwrap() - s.ego_pose[1]).abs() < 1e-9);
        let dyaw = (d["ego_yaw"].as_f64().unwrap() - s.ego_pose[2]).rem_euclid(std::f64::consts::TAU);
        assert!(!(1e-9..=std::f64::consts::TAU - 1e-9).contains(&dyaw));
        assert!(s.frame.ends_with(d["cam_front_file"].as_str().unwrap()));
        let dboxes = d["boxes"].as_array().unwrap();
        assert_eq!(dboxes.len(), s.boxes.len());
        let ego = pwm::world::geom::Pose2::new(s.ego_pose[0], s.ego_pose[1], s.ego_pose[2]);
        for (db_, b) in dboxes.iter().zip(&s.boxes) {
            assert_eq!(db_["instance_token"].as_str().unwrap(), b.instance_token);
            assert_eq!(db_["category_name"].as_str().unwrap(), b.category);
            let e = db_["ego"]["center"].as_array().unwrap();
            for i in 0..3 {
                assert!((e[i].as_f64().unwrap() - b.center[i]).abs() < 1e-6, "ego-frame centre {i}: devkit {e:?} vs {:?}", b.center);
            }
            let wlh = db_["global"]["wlh"].as_array().unwrap();
            assert!((wlh[0].as_f64().unwrap() - b.size[1]).abs() < 1e-9 && (wlh[1].as_f64().unwrap() - b.size[0]).abs() < 1e-9);
            boxes_checked += 1;
        }
        // The devkit's camera projection (our calibration + intrinsics) agrees with ours.
        for p in d["camera_pixels"].as_array().unwrap() {
            let inst = p["instance_token"].as_str().unwrap();
            let b = s.boxes.iter().find(|b| b.instance_token == inst).unwrap();
            let (gx, gy) = ego.to_parent(b.center[0], b.center[1]);
            if let Some((u, v)) = cam.project_world(&ego, [gx, gy, b.center[2]]) {
                let px = p["pixel"].as_array().unwrap();
                assert!((px[0].as_f64().unwrap() - u).abs() < 1e-3 && (px[1].as_f64().unwrap() - v).abs() < 1e-3, "pixel {px:?} vs ({u}, {v})");
            }
        }
    }
    assert!(boxes_checked > 10, "only {boxes_checked} boxes compared");
    // The export writes CAN files for every scene: every keyframe is compared.
    assert_eq!(can_checked, samples.len(), "CAN ego motions compared");
}

/// Error text of loading a modified copy of the export.
fn load_err(root: &Path, version: &str) -> String {
    format!("{:#}", NuScenes::load(root, version).unwrap_err())
}

fn edit_table(root: &Path, version: &str, table: &str, edit: impl FnOnce(&mut serde_json::Value)) {
    let p = root.join(version).join(format!("{table}.json"));
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
}

#[test]
fn corrupt_inputs_give_clear_errors() {
    let c = SynthConfig { scenes: 1, frames_per_scene: 12, ..cfg() };
    let v = c.nuscenes.version.clone();
    let fresh = || {
        let d = tempfile::tempdir().unwrap();
        write_dataset(d.path(), &c, Format::NuScenes).unwrap();
        d
    };
    // Missing table.
    let d = fresh();
    std::fs::remove_file(d.path().join(&v).join("ego_pose.json")).unwrap();
    let e = load_err(d.path(), &v);
    eprintln!("missing table: {e}");
    assert!(e.contains("ego_pose.json") && e.contains("missing"), "{e}");
    // Wrong field type: names table, record index, token and field.
    let d = fresh();
    let mut tok = String::new();
    edit_table(d.path(), &v, "sample_data", |t| {
        tok = t[3]["token"].as_str().unwrap().to_string();
        t[3]["timestamp"] = serde_json::json!("yesterday");
    });
    let e = load_err(d.path(), &v);
    eprintln!("bad field: {e}");
    assert!(e.contains("sample_data.json") && e.contains("record 3") && e.contains(&tok) && e.contains("field `timestamp`"), "{e}");
    // Missing field.
    let d = fresh();
    edit_table(d.path(), &v, "ego_pose", |t| {
        t[0].as_object_mut().unwrap().remove("rotation");
    });
    let e = load_err(d.path(), &v);
    eprintln!("missing field: {e}");
    assert!(e.contains("ego_pose.json") && e.contains("record 0") && e.contains("rotation"), "{e}");
    // Dangling reference.
    let d = fresh();
    edit_table(d.path(), &v, "sample_data", |t| t[1]["ego_pose_token"] = serde_json::json!("deadbeef"));
    let db = NuScenes::load(d.path(), &v).unwrap();
    let e = format!("{:#}", db.planning_samples(&PlanningConfig::default()).unwrap_err());
    eprintln!("dangling: {e}");
    assert!(e.contains("ego_pose token `deadbeef`") && e.contains("sample_data"), "{e}");
    // Not JSON at all.
    let d = fresh();
    std::fs::write(d.path().join(&v).join("scene.json"), b"[{\"token\": ").unwrap();
    let e = load_err(d.path(), &v);
    assert!(e.contains("scene.json") && e.contains("not valid JSON"), "{e}");
    // Missing and truncated images.
    let d = fresh();
    let db = NuScenes::load(d.path(), &v).unwrap();
    let samples = db.planning_samples(&PlanningConfig::default()).unwrap();
    let jpg = samples[0].frame.clone();
    let bytes = std::fs::read(&jpg).unwrap();
    std::fs::write(&jpg, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!("{:#}", load_frame(&jpg, c.hi).unwrap_err());
    eprintln!("truncated: {e}");
    assert!(e.contains("truncated") && e.contains(jpg.file_name().unwrap().to_str().unwrap()), "{e}");
    std::fs::remove_file(&samples[1].frame).unwrap();
    let e = format!("{:#}", db.planning_samples(&PlanningConfig::default()).unwrap_err());
    assert!(e.contains("missing") && e.contains(samples[1].frame.file_name().unwrap().to_str().unwrap()), "{e}");
}
