//! The NAVSIM layout end to end: `pwm data synth --format navsim` writes log pickles, sensor
//! blobs and a scene filter; `data::navsim` reads them back and agrees with the simulator's
//! ground truth, with an independent Python reading (`tests/python/navsim_check.py`: plain
//! pickle + numpy), and with itself on logs re-pickled by numpy at protocols 2 and 4; bad
//! input gives one-line errors naming the file.

mod common;

use common::{python, repo_file, run_pwm, text};
use pwm::data::navsim::{NavsimConfig, NavsimDataset};
use pwm::io::pickle::{self, Value};
use pwm::world::{SceneSim, SynthConfig};
use serde_json::Value as Json;
use std::path::{Path, PathBuf};
use std::process::Command;

const SPLIT: &str = "synthetic";
/// 6 s of frames + the 4 s tail at 10 Hz: 20 log frames at 2 Hz, 7 NAVSIM windows per log.
/// Seed 7's two scenes hold left, forward and right commands.
const SYNTH: &str = "fps = 10\nframes_per_scene = 60\nhi = { height = 64, width = 112 }\nlo = { height = 32, width = 56 }\n";

fn export() -> (tempfile::TempDir, SynthConfig) {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("synth.toml");
    std::fs::write(&config, SYNTH).unwrap();
    let out = dir.path().join("navsim");
    let o = run_pwm(&["data", "synth", "--format", "navsim", "--scenes", "2", "--seed", "7", "--out", out.to_str().unwrap(), "--config", config.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let mut cfg: SynthConfig = toml::from_str(SYNTH).unwrap();
    cfg.scenes = 2;
    cfg.seed = 7;
    (dir, cfg)
}

fn root(dir: &tempfile::TempDir) -> PathBuf {
    dir.path().join("navsim")
}

fn filter_file(dir: &tempfile::TempDir) -> PathBuf {
    root(dir).join("scene_filters").join(format!("{SPLIT}.yaml"))
}

fn load(root: &Path, filter: Option<&Path>) -> NavsimDataset {
    let cfg = NavsimConfig { root: root.to_path_buf(), split: SPLIT.into(), scene_filter: filter.map(Path::to_path_buf).unwrap_or_default(), ..Default::default() };
    NavsimDataset::load(&cfg).unwrap()
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

fn same_angle(a: f64, b: f64) -> bool {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d < 1e-9 || d > std::f64::consts::TAU - 1e-9
}

#[test]
fn the_export_reads_back_as_the_simulator_drove() {
    let (dir, cfg) = export();
    let root = root(&dir);
    assert_eq!(std::fs::read_dir(root.join("navsim_logs").join(SPLIT)).unwrap().count(), 2);
    // NAVSIM's default filter: one 14-frame scene per 14 frames of each 20-frame log.
    let all = load(&root, None);
    assert_eq!((all.scenes.len(), all.logs, all.missing_images), (2, 2, 0));
    // The exported filter: windows every frame (7 per log), every second token kept.
    let filtered = load(&root, Some(&filter_file(&dir)));
    assert_eq!(filtered.scenes.len(), 7);
    let step = cfg.frames_per_waypoint();
    for s in &filtered.scenes {
        let scene_index: usize = s.log_name.rsplit('-').next().unwrap().parse().unwrap();
        let start = s.frame_tokens.iter().position(|t| *t == s.token).unwrap();
        assert_eq!(start, 3, "the current frame is the last of 4 history frames");
        let k = (0..20).find(|&k| pwm::world::navsim_export::token(cfg.seed, &format!("frame {scene_index} {k}")) == s.token).unwrap();
        let truth = SceneSim::new(&cfg, scene_index).unwrap().truth(&cfg, k * step).unwrap();
        assert_eq!(s.waypoints.len(), 8);
        for (w, t) in s.waypoints.iter().zip(&truth.waypoints) {
            assert!(close(w[0], t[0], 1e-9) && close(w[1], t[1], 1e-9) && same_angle(w[2], t[2]), "{w:?} vs {t:?}");
        }
        let want = [truth.velocity[0], truth.velocity[1], truth.acceleration[0], truth.acceleration[1]];
        assert_eq!(s.ego_vector[..4], want);
        assert_eq!(s.ego_vector[4..].iter().sum::<f64>(), 1.0);
        assert_eq!(s.ego_vector[4 + s.command], 1.0);
        assert_eq!(s.history_poses[3], [0.0, 0.0, 0.0]);
        assert!(s.history_images.iter().chain(&s.future_images).all(|p| p.as_ref().is_some_and(|p| p.is_file())));
        // The current frame's agents are the truth boxes within the annotation radius.
        let near: Vec<_> = truth.objects.iter().filter(|o| (o.global[0] - truth.ego_pose[0]).hypot(o.global[1] - truth.ego_pose[1]) <= 50.0).collect();
        assert_eq!(s.agents.len(), 9);
        assert_eq!(s.agents[0].len(), near.len());
        for (a, o) in s.agents[0].iter().zip(&near) {
            assert!(close(a.center[0], o.ego[0], 1e-9) && close(a.center[1], o.ego[1], 1e-9) && same_angle(a.yaw, o.ego[6]));
            assert!(close(a.velocity[0], o.velocity_ego[0], 1e-9) && close(a.velocity[1], o.velocity_ego[1], 1e-9));
        }
    }
    // Every kept token is one the filter lists, and the filter keeps half the windows.
    let yaml = std::fs::read_to_string(filter_file(&dir)).unwrap();
    assert!(filtered.scenes.iter().all(|s| yaml.contains(&format!("'{}'", s.token))));
    // Without the token list, all 14 windows of frame_interval 1 come back.
    let no_tokens = yaml.split("tokens:").next().unwrap().to_string() + "tokens: null\n";
    let path = dir.path().join("windows.yaml");
    std::fs::write(&path, no_tokens).unwrap();
    assert_eq!(load(&root, Some(&path)).scenes.len(), 14);
}

fn pwm_scenes(root: &Path, filter: &Path) -> Vec<Json> {
    pwm_scenes_with(root, filter, &[])
}

fn pwm_scenes_with(root: &Path, filter: &Path, extra: &[&str]) -> Vec<Json> {
    let mut args = vec!["data", "scenes", "--format", "navsim", "--root", root.to_str().unwrap(), "--split", SPLIT, "--filter", filter.to_str().unwrap()];
    args.extend(extra);
    let o = run_pwm(&args);
    assert!(o.status.success(), "{}", text(&o));
    String::from_utf8(o.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// The PWM release picks its NAVSIM samples from a metric cache: the cache's tokens narrow the
/// scene filter's, whether the cache is indexed by its metadata CSV or only by its folders.
#[test]
fn a_metric_cache_selects_the_scenes() {
    let (dir, _) = export();
    let (root, filter) = (root(&dir), filter_file(&dir));
    let token = |s: &Json| s["token"].as_str().unwrap().to_string();
    let all: Vec<Json> = pwm_scenes(&root, &filter);
    assert!(all.len() >= 4, "{}", all.len());
    // Every second filtered scene, plus a token the filter does not keep.
    let kept: Vec<&Json> = all.iter().step_by(2).collect();
    let cache = dir.path().join("metric_cache");
    let mut csv = String::from("file_name\n");
    for s in &kept {
        let t = cache.join(s["log_name"].as_str().unwrap()).join("unknown").join(token(s));
        std::fs::create_dir_all(&t).unwrap();
        std::fs::write(t.join("metric_cache.pkl"), b"not read").unwrap();
        csv += &format!("/elsewhere/metric_cache/{}/unknown/{}/metric_cache.pkl\n", s["log_name"].as_str().unwrap(), token(s));
    }
    std::fs::create_dir_all(cache.join("log-x/unknown/not-a-scene")).unwrap();
    std::fs::write(cache.join("log-x/unknown/not-a-scene/metric_cache.pkl"), b"").unwrap();
    let picked = |extra: &[&str]| pwm_scenes_with(&root, &filter, extra).iter().map(token).collect::<Vec<_>>();
    let want: Vec<String> = kept.iter().map(|s| token(s)).collect();
    let arg = ["--metric-cache", cache.to_str().unwrap()];
    assert_eq!(picked(&arg), want, "folders");
    std::fs::create_dir_all(cache.join("metadata")).unwrap();
    std::fs::write(cache.join("metadata/metric_cache_metadata_node_0.csv"), csv).unwrap();
    std::fs::remove_dir_all(cache.join("log-x")).unwrap();
    std::fs::remove_dir_all(cache.join(kept[0]["log_name"].as_str().unwrap())).unwrap();
    assert_eq!(picked(&arg), want, "metadata CSV");
}

/// Scenes without their image paths (which name the dataset root).
fn without_paths(mut scenes: Vec<Json>) -> Vec<Json> {
    for s in &mut scenes {
        let o = s.as_object_mut().unwrap();
        o.remove("history_images");
        o.remove("future_images");
    }
    scenes
}

fn nums(v: &Json) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn assert_rows_agree(ours: &Json, theirs: &Json, what: &str, angle_col: Option<usize>) {
    let (a, b) = (ours.as_array().unwrap(), theirs.as_array().unwrap());
    assert_eq!(a.len(), b.len(), "{what}: row count");
    for (ra, rb) in a.iter().zip(b) {
        for (i, (x, y)) in nums(ra).iter().zip(nums(rb)).enumerate() {
            let ok = if Some(i) == angle_col { same_angle(*x, y) } else { close(*x, y, 1e-9) };
            assert!(ok, "{what}: {ra} vs {rb}");
        }
    }
}

#[test]
fn an_independent_python_reading_agrees() {
    let (dir, _) = export();
    let (root, filter) = (root(&dir), filter_file(&dir));
    let py = python();
    if !py.exists() {
        eprintln!("SKIPPED an_independent_python_reading_agrees: no Python venv at {}", py.display());
        return;
    }
    let ours = pwm_scenes(&root, &filter);
    assert_eq!(ours.len(), 7);
    // Seed 7 drives left, forward and right, so the command comparison means something.
    let commands: std::collections::BTreeSet<u64> = ours.iter().map(|s| s["command"].as_u64().unwrap()).collect();
    assert_eq!(commands.into_iter().collect::<Vec<_>>(), [0, 1, 2]);
    let out = dir.path().join("python.json");
    let script = repo_file("tests/python/navsim_check.py");
    let o = Command::new(&py).arg(&script).arg(&root).arg(SPLIT).arg(&filter).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let theirs: Vec<Json> = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(ours.len(), theirs.len());
    for (a, b) in ours.iter().zip(&theirs) {
        assert_eq!(a["token"], b["token"]);
        assert_eq!(a["log_name"], b["log_name"]);
        assert_eq!(a["command"], b["command"], "command of {}", a["token"]);
        assert_eq!(nums(&a["ego_vector"]), nums(&b["ego_vector"]), "ego vector of {}", a["token"]);
        assert_rows_agree(&a["waypoints"], &b["waypoints"], "waypoints", Some(2));
        assert_rows_agree(&a["history_poses"], &b["history_poses"], "history poses", Some(2));
        for (p, rel) in a["history_images"].as_array().unwrap().iter().zip(b["history_images"].as_array().unwrap()) {
            assert!(p.as_str().unwrap().ends_with(rel.as_str().unwrap()), "{p} vs {rel}");
        }
        let (fa, fb) = (a["agents"].as_array().unwrap(), b["agents"].as_array().unwrap());
        assert_eq!(fa.len(), fb.len());
        for (la, lb) in fa.iter().zip(fb) {
            let (la, lb) = (la.as_array().unwrap(), lb.as_array().unwrap());
            assert_eq!(la.len(), lb.len());
            for (x, y) in la.iter().zip(lb) {
                assert_eq!((&x["track_token"], &x["name"]), (&y["track_token"], &y["name"]));
                assert_rows_agree(&Json::Array(vec![x["center"].clone(), x["size"].clone(), x["velocity"].clone()]), &Json::Array(vec![y["center"].clone(), y["size"].clone(), y["velocity"].clone()]), "agent", None);
                assert!(same_angle(x["yaw"].as_f64().unwrap(), y["yaw"].as_f64().unwrap()));
            }
        }
    }
    // Logs that numpy itself pickled, at protocols 2 and 4, read the same.
    for protocol in ["2", "4"] {
        let dest = dir.path().join(format!("redump{protocol}"));
        let o = Command::new(&py).arg(&script).args(["--redump", protocol]).arg(&root).arg(SPLIT).arg(&dest).output().unwrap();
        assert!(o.status.success(), "{}", text(&o));
        assert_eq!(without_paths(pwm_scenes(&dest, &filter)), without_paths(ours.clone()), "protocol {protocol}");
    }
}

/// `pwm data scenes` on `root` fails with one line containing every needle.
fn assert_scenes_error(root: &Path, filter: Option<&Path>, needles: &[&str]) {
    let mut args = vec!["data", "scenes", "--root", root.to_str().unwrap(), "--split", SPLIT];
    if let Some(f) = filter {
        args.extend(["--filter", f.to_str().unwrap()]);
    }
    let o = run_pwm(&args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "succeeded: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    for n in needles {
        assert!(err.contains(n), "`{n}` missing from: {err}");
    }
}

#[test]
fn bad_input_gives_one_line_errors() {
    let (dir, _) = export();
    let root = root(&dir);
    let logs = root.join("navsim_logs").join(SPLIT);
    let log = std::fs::read_dir(&logs).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    let log_str = log.display().to_string();
    let original = std::fs::read(&log).unwrap();

    assert_scenes_error(&dir.path().join("nowhere"), None, &["nowhere/navsim_logs/synthetic", "does not exist"]);
    let other = dir.path().join("other.yaml");
    std::fs::write(&other, "log_names:\n  - 'no-such-log'\n").unwrap();
    assert_scenes_error(&root, Some(&other), &["no log pickles", "log_names"]);
    std::fs::write(&other, "num_history_frames: 0\n").unwrap();
    assert_scenes_error(&root, Some(&other), &["other.yaml", "num_history_frames"]);

    // Truncated.
    std::fs::write(&log, &original[..original.len() / 2]).unwrap();
    assert_scenes_error(&root, None, &[&log_str, "truncated"]);
    // A global that is not numpy's (a pickled pyquaternion object).
    let mut p = vec![0x80, 2, b'c'];
    p.extend(b"pyquaternion.quaternion\nQuaternion\n");
    p.extend([b')', b'R', b'.']);
    std::fs::write(&log, &p).unwrap();
    assert_scenes_error(&root, None, &[&log_str, "byte 2", "`pyquaternion.quaternion.Quaternion` is not allowed"]);
    // Wrong schema: a dict instead of a list of frames; a frame without its dynamic state.
    pickle::save(&log, &Value::dict([("token", Value::Str("x".into()))])).unwrap();
    assert_scenes_error(&root, None, &[&log_str, "list of frame dicts", "dict"]);
    let Value::List(mut frames) = pickle::from_bytes(&original, "log").unwrap() else { panic!() };
    let Value::Dict(items) = &mut frames[5] else { panic!() };
    items.retain(|(k, _)| k.as_str() != Some("ego_dynamic_state"));
    pickle::save(&log, &Value::List(frames.clone())).unwrap();
    assert_scenes_error(&root, None, &[&log_str, "frame 5 (token", "`ego_dynamic_state` is missing"]);
    let Value::Dict(items) = &mut frames[5] else { panic!() };
    items.push((Value::Str("ego_dynamic_state".into()), Value::Str("fast".into())));
    pickle::save(&log, &Value::List(frames)).unwrap();
    assert_scenes_error(&root, None, &["frame 5", "`ego_dynamic_state`: expected 4 numbers, got a str"]);
    std::fs::write(&log, &original).unwrap();

    // A missing history image drops (and counts) the scenes that need it; it is not fatal.
    let before = load(&root, Some(&filter_file(&dir)));
    let victim = before.scenes[0].history_images[3].clone().unwrap();
    std::fs::remove_file(&victim).unwrap();
    let after = load(&root, Some(&filter_file(&dir)));
    let needing = before.scenes.iter().filter(|s| s.history_images.iter().any(|p| p.as_ref() == Some(&victim))).count();
    assert!(needing >= 1);
    assert_eq!((after.scenes.len(), after.missing_images), (before.scenes.len() - needing, needing));
}
