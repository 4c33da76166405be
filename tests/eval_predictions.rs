//! `pwm eval --dataset DIR --predictions FILE.json` end to end on a tiny synthetic nuScenes
//! export: the ground truth scores L2 = 0 under both protocols, a perturbed prediction does
//! not, and bad input (unknown token, wrong waypoint count, malformed JSON, missing file,
//! missing samples) is an error naming the culprit.

mod common;

use common::{run_pwm, text};
use pwm::data::nuscenes::{NuScenes, PlanningConfig};
use pwm::world::{write_dataset, Format, Resolution, SynthConfig};
use serde_json::{json, Value};
use std::path::Path;

fn export(dir: &Path) -> Vec<(String, Vec<[f64; 2]>)> {
    let cfg = SynthConfig {
        scenes: 2,
        frames_per_scene: 48,
        hi: Resolution { height: 16, width: 28 },
        lo: Resolution { height: 8, width: 14 },
        scenery: false,
        ..Default::default()
    };
    write_dataset(dir, &cfg, Format::NuScenes).unwrap();
    let db = NuScenes::load(dir, &cfg.nuscenes.version).unwrap();
    let samples = db.planning_samples(&PlanningConfig { verify_files: false, ..Default::default() }).unwrap();
    samples.into_iter().map(|s| (s.token, s.waypoints)).collect()
}

fn write_predictions(path: &Path, entries: &[(String, Vec<Vec<f64>>)]) {
    let list: Vec<Value> = entries.iter().map(|(t, w)| json!({"sample_token": t, "waypoints": w})).collect();
    std::fs::write(path, serde_json::to_string(&list).unwrap()).unwrap();
}

fn as_vecs(w: &[[f64; 2]]) -> Vec<Vec<f64>> {
    w.iter().map(|p| p.to_vec()).collect()
}

#[test]
fn ground_truth_predictions_score_zero_and_bad_input_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("nusc");
    let gt = export(&data);
    assert_eq!(gt.len(), 16, "2 scenes × 8 keyframes (the first two of each have all 6 futures)");
    let d = data.to_str().unwrap();

    // the ground truth itself (masked waypoints at the scene ends are zeros, and ignored)
    let perfect = tmp.path().join("perfect.json");
    write_predictions(&perfect, &gt.iter().map(|(t, w)| (t.clone(), as_vecs(w))).collect::<Vec<_>>());
    let out = tmp.path().join("report");
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", perfect.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("perfect: L2 (default) 1s/2s/3s/avg 0.000/0.000/0.000/0.000 m"), "{}", text(&o));
    let m: Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let method = &m["methods"][0];
    assert_eq!(method["method"], "perfect");
    assert_eq!(method["samples"], 16);
    for protocol in ["default", "uniad"] {
        for h in ["1s", "2s", "3s", "avg"] {
            // zero up to the last bit serde_json's float parser may lose
            let l2 = method["l2_m"][protocol][h].as_f64().unwrap();
            assert!(l2.abs() < 1e-9, "{protocol} {h}: {l2}");
            assert_eq!(method["collision_pct"][protocol][h], 0.0, "{protocol} {h}");
        }
    }
    assert!(method["pdms"].is_null(), "a nuScenes dataroot has no PDM scenes");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| perfect | 16 | 0.000 | 0.000 | 0.000 | 0.000 |"), "{md}");

    // NAVSIM style (x, y, heading), shifted 1 m left, UniAD headline, default report folder
    let shifted = tmp.path().join("shifted.json");
    let entries: Vec<(String, Vec<Vec<f64>>)> = gt.iter().map(|(t, w)| (t.clone(), w.iter().map(|p| vec![p[0], p[1] + 1.0, 0.0]).collect())).collect();
    write_predictions(&shifted, &entries);
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", shifted.to_str().unwrap(), "--protocol", "uniad"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("shifted: L2 (uniad) 1s/2s/3s/avg 1.000/1.000/1.000/1.000 m"), "{}", text(&o));
    assert!(tmp.path().join("shifted-eval/metrics.json").is_file());

    // an unknown token is named
    let mut bad = entries.clone();
    bad[3].0 = "0123456789abcdef0123456789abcdef".into();
    let unknown = tmp.path().join("unknown.json");
    write_predictions(&unknown, &bad);
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", unknown.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(text(&o).contains("sample_token 0123456789abcdef0123456789abcdef is not a sample"), "{}", text(&o));

    // a wrong waypoint count names the entry and the expected count
    let mut short = entries.clone();
    short[2].1.truncate(4);
    let p = tmp.path().join("short.json");
    write_predictions(&p, &short);
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", p.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(text(&o).contains(&format!("entry 2 (sample_token {}): 4 waypoints, expected 6", gt[2].0)), "{}", text(&o));

    // a finite but absurd waypoint (1e300) is an error naming the entry, not a dash in the table
    let mut far = entries.clone();
    far[5].1[1][0] = 1e300;
    let p = tmp.path().join("far.json");
    write_predictions(&p, &far);
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", p.to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("entry 5") && text(&o).contains("waypoint 2"), "{}", text(&o));

    // malformed JSON names the field
    let p = tmp.path().join("malformed.json");
    std::fs::write(&p, r#"[{"sample_token": "x", "waypoints": [[1.0, "two"]]}]"#).unwrap();
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", p.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(text(&o).contains("malformed.json") && text(&o).contains("waypoints"), "{}", text(&o));

    // a missing file and missing samples
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", tmp.path().join("nope.json").to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("nope.json"), "{}", text(&o));
    let p = tmp.path().join("partial.json");
    write_predictions(&p, &entries[..13]);
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", p.to_str().unwrap()]);
    assert!(!o.status.success() && text(&o).contains("3 of the 16 samples"), "{}", text(&o));
    let o = run_pwm(&["eval", "--dataset", d, "--predictions", p.to_str().unwrap(), "--allow-subset"]);
    assert!(o.status.success(), "{}", text(&o));

    // the two forms exclude each other
    let o = run_pwm(&["eval", "--checkpoint", d, "--predictions", p.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(!text(&o).contains("panicked"), "{}", text(&o));
}

#[test]
fn nuscenes_cases_agree_with_the_synthetic_world() {
    use pwm::eval::{find_nuscenes_version, nuscenes_cases, synthetic_case};
    use pwm::world::SceneSim;
    let tmp = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        scenes: 1,
        frames_per_scene: 48,
        hi: Resolution { height: 16, width: 28 },
        lo: Resolution { height: 8, width: 14 },
        scenery: false,
        ..Default::default()
    };
    write_dataset(tmp.path(), &cfg, Format::NuScenes).unwrap();
    let version = find_nuscenes_version(tmp.path()).unwrap();
    assert_eq!(version, cfg.nuscenes.version);
    let cases = nuscenes_cases(tmp.path(), &version, &PlanningConfig::default()).unwrap();
    assert_eq!(cases.len(), 8);
    let sim = SceneSim::new(&cfg, 0).unwrap();
    for (k, c) in cases.iter().enumerate() {
        assert_eq!((c.scene, c.frame), (0, k));
        let s = synthetic_case(&cfg, &sim, 0, 6 * k, 6, false).unwrap();
        assert_eq!(c.token, s.token, "the world names its keyframes as the export does");
        assert_eq!(c.command, s.command);
        for j in 0..6 {
            assert_eq!(c.mask[j], k + j + 1 < 8, "mask {j} of keyframe {k}");
            if c.mask[j] {
                for i in 0..3 {
                    assert!((c.gt[j][i] - s.gt[j][i]).abs() < 1e-6, "keyframe {k} waypoint {j} value {i}: {:?} vs {:?}", c.gt[j], s.gt[j]);
                }
            }
        }
        // the export's CAN bus speed (the reader's ego status) against the simulator's own state
        assert!((c.ego_status[5] - s.ego_status[5]).abs() < 0.3, "speed {} vs {}", c.ego_status[5], s.ego_status[5]);
        if k > 0 {
            assert!((c.ego_status[7] - s.ego_status[7]).abs() < 1e-3, "hist_dx {} vs {}", c.ego_status[7], s.ego_status[7]);
        }
    }
    std::fs::create_dir_all(tmp.path().join("v1.0-trainval")).unwrap();
    std::fs::write(tmp.path().join("v1.0-trainval/sample.json"), "[]").unwrap();
    let err = find_nuscenes_version(tmp.path()).unwrap_err().to_string();
    assert!(err.contains("v1.0-mini, v1.0-trainval"), "{err}");
}
