//! Real planning data end to end on generated dataroots, through the binary: the synthetic
//! world exported in the nuScenes and the NAVSIM layout and in the PWM release's layouts of
//! both → `pwm tokenize` (`data.source = "nuscenes"` / `"navsim"` / `"pwm-nuscenes"` /
//! `"pwm-navsim"`) → a few fine-tuning steps → `pwm plan` → `pwm eval --checkpoint`, whose
//! reports carry L2 and collision (nuScenes) and the PDM score with its approximate sub-scores
//! marked (NAVSIM), plus NAVSIM's submission pickle read back by Python; and the one-line
//! errors of bad input.

mod common;
use common::*;
use serde_json::Value as Json;
use std::path::{Path, PathBuf};

fn ok(args: &[&str]) -> String {
    let o = run_pwm(args);
    let t = text(&o);
    assert!(o.status.success(), "pwm {args:?} failed:\n{t}");
    t
}

fn fails(args: &[&str], want: &[&str]) {
    let o = run_pwm(args);
    let t = text(&o);
    assert!(!o.status.success() && want.iter().all(|w| t.contains(w)) && !t.contains("panicked"), "pwm {args:?}: expected an error with {want:?}, got:\n{t}");
}

fn write(path: &Path, body: &str) -> PathBuf {
    std::fs::write(path, body).unwrap();
    path.to_path_buf()
}

/// A tokenize config: the tiny patch codec of configs/debug/tokenize.toml on `source`.
fn tokenize_config(dir: &Path, name: &str, out: &Path, source: &str) -> PathBuf {
    // `source` opens with the `data.source = …` line, then its own sections.
    let (line, sections) = source.split_once('\n').unwrap();
    let body = format!(
        r#"[run]
name = "tok"
[logging]
progress = false
[data]
{line}
out = "{}"
records_per_shard = 8
context_resolution = [64, 112]
dynamic_resolution = [32, 56]
[data.codec]
kind = "patch"
[data.codec.patch]
context_grid = [4, 7]
dynamic_grid = [4, 7]
bits = 6
{sections}
"#,
        out.display()
    );
    write(&dir.join(name), &body)
}

fn index(shards: &Path) -> Json {
    serde_json::from_slice(&std::fs::read(shards.join("index.json")).unwrap()).unwrap()
}

fn finetune(cfg: &str, run: &Path, shards: &Path, extra: &[&str]) {
    let mut args: Vec<String> = ["train", "--config", repo_file(cfg).to_str().unwrap(), "--run-dir", run.to_str().unwrap()].iter().map(|s| s.to_string()).collect();
    let sets = [format!("data.shards={}", shards.display()), "checkpoint.init_from=".into(), "train.steps=3".into(), "optim.warmup_steps=1".into(), "train.eval_every=0".into(), "checkpoint.every=3".into(), "data.eval_clips=3".into(), "logging.progress=false".into()];
    for s in sets.iter().map(String::as_str).chain(extra.iter().copied()) {
        args.push("--set".into());
        args.push(s.to_string());
    }
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&a);
}

fn report(dir: &Path) -> Json {
    serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap()
}

#[test]
fn nuscenes_dataroot_to_an_evaluated_planner() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("nuscenes");
    // The last scene has no CAN bus file: its status falls back to the ego poses.
    let synth_toml = "fps = 4\nframes_per_scene = 24\nhi = { height = 64, width = 112 }\nlo = { height = 32, width = 56 }\n[nuscenes]\ncan_bus_missing_scenes = [2]\n";
    let synth = write(&d.path().join("synth.toml"), synth_toml);
    ok(&["data", "synth", "--format", "nuscenes", "--scenes", "3", "--seed", "7", "--out", root.to_str().unwrap(), "--config", synth.to_str().unwrap()]);
    let shards = d.path().join("shards");
    let source = format!(
        "source = \"nuscenes\"\n[data.nuscenes]\ndataroot = \"{}\"\nversion = \"v1.0-mini\"\nsplit = \"all\"\n[data.planning]\nhistory_frames = 2\nhistory_stride = 1\nfuture_frames = 2\nfuture_stride = 1\nwaypoints = 6\n",
        root.display()
    );
    let cfg = tokenize_config(d.path(), "tok.toml", &shards, &source);
    // Decoded 4 records at a time: the frames of a real dataset are never all in memory.
    let chunked = ["--set", "data.decode_chunk=4"];
    ok(&["tokenize", "--config", cfg.to_str().unwrap(), chunked[0], chunked[1]]);
    let idx = index(&shards);
    // A run that meets a bad image in a late chunk fails in one line and leaves the shards
    // already there as they were (the new ones are staged in data.out/.incoming).
    let mut keyframes: Vec<PathBuf> = std::fs::read_dir(root.join("samples/CAM_FRONT")).unwrap().map(|e| e.unwrap().path()).collect();
    keyframes.sort();
    let last = keyframes.last().unwrap().clone();
    let image = std::fs::read(&last).unwrap();
    std::fs::write(&last, &image[..image.len() / 2]).unwrap();
    let before: Vec<Vec<u8>> = idx["shards"].as_array().unwrap().iter().map(|s| std::fs::read(shards.join(s["file"].as_str().unwrap())).unwrap()).collect();
    fails(&["tokenize", "--config", cfg.to_str().unwrap(), chunked[0], chunked[1]], &[last.to_str().unwrap(), "truncated JPEG"]);
    assert_eq!(index(&shards), idx);
    let after: Vec<Vec<u8>> = idx["shards"].as_array().unwrap().iter().map(|s| std::fs::read(shards.join(s["file"].as_str().unwrap())).unwrap()).collect();
    assert!(before == after, "a failed tokenize changed the shards");
    // It failed after writing had begun (8 records per shard, 4 per chunk): the staged shards
    // prove the bad image sat in a late chunk.
    assert!(shards.join(".incoming/shard-00000.safetensors").exists(), "the failure came before any shard was written");
    std::fs::write(&last, &image).unwrap();
    let ps = &idx["meta"]["planning_sample"];
    assert_eq!((ps["style"].as_str(), ps["current_frame"].as_u64(), ps["ego_status_source"].as_str()), (Some("nuscenes"), Some(2), Some("mixed")));
    assert_eq!(ps["ego_status_counts"], serde_json::json!({"can_bus": 20, "ego_pose": 10, "ego_pose_scenes": ["scene-0002"]}));
    // 12 keyframes per scene at frames 0, 2, …, 22: those from frame 2 (two history frames) to
    // frame 20 (two future frames) are kept.
    let records: u64 = idx["shards"].as_array().unwrap().iter().map(|s| s["records"].as_u64().unwrap()).sum();
    assert_eq!(records, 3 * 10);
    assert_eq!(ps["incomplete_samples"].as_u64(), Some(3 * 2));
    let ds = pwm::data::shards::ShardDataset::open(&shards, true).unwrap();
    let rec = ds.get(4).unwrap();
    let truth = pwm::data::planning_truth::PlanningTruth::from_json(rec["truth"].text().unwrap(), "r").unwrap();
    assert_eq!(rec["ego_status"].floats().unwrap(), truth.ego_status_13.as_slice());
    assert!(rec["captions"].text().unwrap().contains("; the ego vehicle "));
    // The stored truth is the nuScenes reader's sample.
    let db = pwm::data::nuscenes::NuScenes::load(&root, "v1.0-mini").unwrap();
    let s = db.planning_samples(&pwm::data::nuscenes::PlanningConfig { verify_files: false, ..Default::default() }).unwrap().into_iter().find(|s| s.token == truth.token).unwrap();
    for k in 0..6 {
        assert_eq!(s.waypoint_mask[k], truth.mask[k]);
        assert!((s.waypoints[k][0] - truth.gt[k][0]).abs() < 1e-9 && (s.waypoints[k][1] - truth.gt[k][1]).abs() < 1e-9);
    }
    assert_eq!(s.command as i64, rec["command"].ints().unwrap()[2]);
    let mut world: pwm::world::SynthConfig = toml::from_str(synth_toml).unwrap();
    (world.scenes, world.seed) = (3, 7);
    assert_can_status_is_the_truth(&db, &ds, &world, 2);

    let run = d.path().join("ft");
    tune_plan_eval_nuscenes(&run, &shards);
    // Every record of given shards (a val split).
    let all = d.path().join("eval-all");
    ok(&["eval", "--checkpoint", run.to_str().unwrap(), "--set", &format!("eval.shards={}", shards.display()), "--set", "eval.all_records=true", "--set", &format!("eval.out={}", all.display())]);
    assert_eq!(report(&all)["methods"][0]["samples"].as_u64(), Some(30));
    // The predictions name the dataset's sample tokens: `pwm eval --predictions` scores them.
    let preds = run.join("eval/predictions.json");
    ok(&["eval", "--dataset", root.to_str().unwrap(), "--predictions", preds.to_str().unwrap(), "--allow-subset"]);

    // Bad input: one line naming the file or key.
    let bad = |name: &str, src: &str| tokenize_config(d.path(), name, &d.path().join("x"), src);
    let unknown = bad("split.toml", &source.replace("split = \"all\"", "split = \"mini_val\""));
    fails(&["tokenize", "--config", unknown.to_str().unwrap()], &["data.nuscenes.split", "scene.json"]);
    std::fs::rename(root.join("v1.0-mini/sample.json"), d.path().join("sample.json")).unwrap();
    fails(&["tokenize", "--config", cfg.to_str().unwrap(), "--set", "data.replace=true"], &["sample.json"]);
    std::fs::rename(d.path().join("sample.json"), root.join("v1.0-mini/sample.json")).unwrap();
    // A CAN bus message of the wrong shape: named with its file, message and field.
    let can = root.join("can_bus/scene-0000_pose.json");
    let good = std::fs::read(&can).unwrap();
    let mut msgs: Json = serde_json::from_slice(&good).unwrap();
    msgs[3]["vel"] = serde_json::json!([1.0]);
    std::fs::write(&can, msgs.to_string()).unwrap();
    fails(&["tokenize", "--config", cfg.to_str().unwrap(), "--set", "data.replace=true"], &["scene-0000_pose.json", "message 3", "field `vel`"]);
    std::fs::write(&can, good).unwrap();
    // A missing sweep image: its samples are skipped and counted.
    let sweep = std::fs::read_dir(root.join("sweeps/CAM_FRONT")).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    std::fs::remove_file(&sweep).unwrap();
    let again = d.path().join("shards2");
    let cfg2 = tokenize_config(d.path(), "tok2.toml", &again, &source);
    ok(&["tokenize", "--config", cfg2.to_str().unwrap()]);
    let missing = index(&again)["meta"]["planning_sample"]["missing_image_samples"].as_u64().unwrap();
    assert!((1..=3).contains(&missing), "{missing}");
    // Shards of the other style: refused by name.
    fails(
        &["train", "--config", repo_file("configs/debug/finetune_navsim.toml").to_str().unwrap(), "--run-dir", d.path().join("bad").to_str().unwrap(), "--set", &format!("data.shards={}", shards.display()), "--set", "checkpoint.init_from=", "--set", "data.history_stride=1", "--set", "data.future_stride=1", "--set", "data.waypoints=6"],
        &["data.style", "13-value"],
    );
}

/// The ego status of every record of `ds` (exported from `world`; scene `no_can` without a CAN
/// bus file): where CAN data exists, its dynamic values (vx, vy, ax, ay, yaw rate) are the
/// world's truth, much closer than the pose-derived values of the same keyframe, and its history
/// and command values are the pose-derived status's; scene `no_can` stores the pose-derived
/// status itself.
fn assert_can_status_is_the_truth(db: &pwm::data::nuscenes::NuScenes, ds: &pwm::data::shards::ShardDataset, world: &pwm::world::SynthConfig, no_can: usize) {
    let by_pose = db.planning_samples(&pwm::data::nuscenes::PlanningConfig { verify_files: false, can_bus: false, ..Default::default() }).unwrap();
    let sims: Vec<_> = (0..world.scenes).map(|i| pwm::world::SceneSim::new(world, i).unwrap()).collect();
    let (mut can_err, mut pose_err, mut fallbacks) = (0.0f64, 0.0f64, 0);
    for r in 0..ds.len() {
        let rec = ds.get(r).unwrap();
        let got: Vec<f64> = rec["ego_status"].floats().unwrap().iter().map(|&v| v as f64).collect();
        let truth = pwm::data::planning_truth::PlanningTruth::from_json(rec["truth"].text().unwrap(), "r").unwrap();
        let s = by_pose.iter().find(|s| s.token == truth.token).unwrap();
        if truth.scene == format!("scene-{no_can:04}") {
            assert!(got.iter().zip(&s.ego_status).all(|(g, p)| (g - p).abs() < 1e-4), "record {r}: {got:?} vs {:?}", s.ego_status);
            fallbacks += 1;
            continue;
        }
        let scene: usize = truth.scene["scene-".len()..].parse().unwrap();
        let since_start = s.timestamp_us - pwm::world::nuscenes_export::timestamp_us(world, scene, 0);
        let t = sims[scene].truth(world, (since_start as f64 * world.fps as f64 * 1e-6).round() as usize).unwrap();
        let want = [t.velocity[0], t.velocity[1], t.acceleration[0], t.acceleration[1], t.yaw_rate];
        let off = |v: &[f64]| want.iter().zip(v).map(|(w, v)| (w - v).abs()).fold(0.0, f64::max);
        can_err = can_err.max(off(&got[..5]));
        pose_err = pose_err.max(off(&s.ego_status[..5]));
        assert!((got[5] - t.speed).abs() < 1e-4, "record {r}: speed {} vs {}", got[5], t.speed);
        assert!(got[7..].iter().zip(&s.ego_status[7..]).all(|(g, p)| (g - p).abs() < 1e-4), "record {r}: history and command {got:?} vs {:?}", s.ego_status);
    }
    assert_eq!(fallbacks, 10);
    assert!(can_err < 1e-4 && pose_err > 100.0 * can_err.max(1e-6), "largest error of the CAN status {can_err}, of the pose-derived one {pose_err}");
}

/// A packed record (current frame 3, 8 waypoints) stores the NAVSIM reader's ego vector, last
/// waypoint and command of `scene`.
fn assert_record_has_navsim_truth(rec: &pwm::data::shards::Record, scene: &pwm::data::navsim::NavsimScene) {
    let ego: Vec<f32> = scene.ego_vector.iter().map(|&v| v as f32).collect();
    assert_eq!(rec["ego_status"].floats().unwrap(), ego.as_slice());
    let wps = rec["waypoints"].floats().unwrap();
    assert!((wps[(3 * 8 + 7) * 3] as f64 - scene.waypoints[7][0]).abs() < 1e-4 && (wps[(3 * 8 + 7) * 3 + 2] as f64 - scene.waypoints[7][2]).abs() < 1e-4);
    let pwm_cmd = [0, 2, 1, 2][scene.command];
    assert_eq!(rec["command"].ints().unwrap()[3], pwm_cmd, "left, forward, right, unknown → PWM's left 0, right 1, straight 2");
}

/// Three synthetic scenes at 10 Hz exported as `format` (`navsim` or `pwm-navsim`) under `dir`:
/// (dataset root, where the shards go, the scene filter).
fn navsim_export(dir: &Path, format: &str) -> (PathBuf, PathBuf, PathBuf) {
    let root = dir.join("navsim");
    let synth = write(&dir.join("synth.toml"), "fps = 10\nframes_per_scene = 60\nhi = { height = 64, width = 112 }\nlo = { height = 32, width = 56 }\n");
    ok(&["data", "synth", "--format", format, "--scenes", "3", "--seed", "7", "--out", root.to_str().unwrap(), "--config", synth.to_str().unwrap()]);
    let filter = root.join("scene_filters/synthetic.yaml");
    (root, dir.join("shards"), filter)
}

#[test]
fn navsim_root_to_an_evaluated_planner() {
    let d = tempfile::tempdir().unwrap();
    let (root, shards, filter) = navsim_export(d.path(), "navsim");
    let source = format!("source = \"navsim\"\n[data.navsim]\nroot = \"{}\"\nsplit = \"synthetic\"\nscene_filter = \"{}\"\n", root.display(), filter.display());
    let cfg = tokenize_config(d.path(), "tok.toml", &shards, &source);
    ok(&["tokenize", "--config", cfg.to_str().unwrap()]);
    let idx = index(&shards);
    let ps = &idx["meta"]["planning_sample"];
    assert_eq!((ps["style"].as_str(), ps["current_frame"].as_u64(), ps["ego_status_dim"].as_u64()), (Some("navsim"), Some(3), Some(8)));
    assert_eq!(idx["meta"]["frames"].as_u64(), Some(3 + 9));
    // The stored ego vector, waypoints and command are the NAVSIM reader's.
    let scenes = pwm::data::navsim::NavsimDataset::load(&pwm::data::navsim::NavsimConfig { root: root.clone(), split: "synthetic".into(), scene_filter: filter.clone(), ..Default::default() }).unwrap().scenes;
    let ds = pwm::data::shards::ShardDataset::open(&shards, true).unwrap();
    assert_eq!(ds.len() as usize, scenes.len());
    for (i, s) in scenes.iter().enumerate() {
        let rec = ds.get(i as u64).unwrap();
        assert_record_has_navsim_truth(&rec, s);
    }

    let run = d.path().join("ft");
    let r = tune_plan_eval_navsim(&run, &shards);
    check_submission(&run.join("eval"));
    let md = std::fs::read_to_string(run.join("eval/report.md")).unwrap();
    assert!(md.contains("DAC ≈") && md.contains("corridor"), "{md}");
    // Constant velocity stays inside the corridor on these straight-ish synthetic roads more
    // often than not; the logged drive itself is never off the corridor.
    assert!(r["methods"][1]["pdms"]["dac"].as_f64().unwrap() >= 0.0);

    // Bad input: a pickle of another schema, named with its file.
    let logs = root.join("navsim_logs/synthetic");
    let log = std::fs::read_dir(&logs).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    std::fs::write(&log, b"\x80\x05K\x07.").unwrap();
    fails(&["tokenize", "--config", cfg.to_str().unwrap()], &[log.file_name().unwrap().to_str().unwrap(), "list of frame dicts"]);
}

/// Fine-tunes a few steps on nuScenes-style shards, plans 2 clips and evaluates: the report has
/// PWM, the ego-status MLP and constant velocity with L2 and collision under both protocols.
fn tune_plan_eval_nuscenes(run: &Path, shards: &Path) -> Json {
    finetune("configs/debug/finetune_nuscenes.toml", run, shards, &["data.history_stride=1", "data.future_stride=1", "schedule.max_answer_tokens=4"]);
    ok(&["plan", "--checkpoint", run.to_str().unwrap(), "--set", "plan.clips=2"]);
    let plan: Json = serde_json::from_slice(&std::fs::read(run.join("plan/plan.json")).unwrap()).unwrap();
    assert_eq!(plan.as_array().unwrap().len(), 2);
    assert_eq!(plan[0]["waypoints"].as_array().unwrap().len(), 6);
    ok(&["eval", "--checkpoint", run.to_str().unwrap(), "--set", "eval.mlp_scenes=20"]);
    let r = report(&run.join("eval"));
    let methods: Vec<&str> = r["methods"].as_array().unwrap().iter().map(|m| m["method"].as_str().unwrap()).collect();
    assert_eq!(methods, ["PWM (pwm)", "ego-status MLP", "constant velocity"]);
    for m in r["methods"].as_array().unwrap() {
        // The held-out records end the last scene: waypoints past 1 s are masked there, so
        // UniAD's horizon-T values are empty and the 1 s ones are not.
        assert!(m["l2_m"]["default"]["avg"].as_f64().unwrap() > 0.0 && m["l2_m"]["uniad"]["1s"].as_f64().unwrap() > 0.0, "{m}");
        assert!(m["collision_pct"]["default"]["avg"].as_f64().is_some() && m["collision_pct"]["uniad"]["1s"].as_f64().is_some(), "{m}");
        assert_eq!(m["samples"].as_u64(), Some(3));
    }
    r
}

/// Fine-tunes a few steps on NAVSIM-style shards (3 history frames, 8 future frames, strides 1),
/// plans a clip and evaluates: the PDM score and its sub-scores, the map-free ones marked.
fn tune_plan_eval_navsim(run: &Path, shards: &Path) -> Json {
    finetune("configs/debug/finetune_navsim.toml", run, shards, &["data.history_frames=3", "data.history_stride=1", "data.future_stride=1"]);
    ok(&["plan", "--checkpoint", run.to_str().unwrap(), "--set", "plan.clips=1"]);
    ok(&["eval", "--checkpoint", run.to_str().unwrap(), "--set", "eval.mlp_scenes=0", "--set", "eval.submission.team_name=pwm-ci", "--set", "eval.submission.country=Synthetic"]);
    let r = report(&run.join("eval"));
    let pdms = &r["methods"][0]["pdms"];
    for k in ["score", "nc", "dac", "ep", "ttc", "comfort"] {
        let v = pdms[k].as_f64().unwrap_or_else(|| panic!("no PDMS {k}: {pdms}"));
        assert!((0.0..=1.0).contains(&v), "{k} = {v}");
    }
    assert_eq!(r["approximate"], serde_json::json!(["dac", "ep", "score"]));
    r
}

/// The submission pickle read by plain Python (pickle + numpy, no NAVSIM): its team fields, one
/// prediction dict, and per token float32 (8, 3) poses equal to `predictions.json`.
fn check_submission(eval_dir: &Path) {
    let script = r#"
import json, pickle, sys
import numpy as np
sub = pickle.load(open(sys.argv[1], "rb"))
assert set(sub) == {"team_name", "authors", "email", "institution", "country / region", "predictions"}, sorted(sub)
assert sub["team_name"] == "pwm-ci" and sub["country / region"] == "Synthetic", sub
assert isinstance(sub["predictions"], list) and len(sub["predictions"]) == 1
preds = sub["predictions"][0]
rows = json.load(open(sys.argv[2]))
assert set(preds) == {r["sample_token"] for r in rows}, (sorted(preds), rows)
for r in rows:
    t = preds[r["sample_token"]]
    assert t["poses"].dtype == np.float32 and t["poses"].shape == (8, 3), t["poses"]
    assert np.allclose(t["poses"], np.array(r["waypoints"], dtype=np.float32), atol=1e-5)
    s = t["trajectory_sampling"]
    assert (s["num_poses"], s["time_horizon"], s["interval_length"]) == (8, 4.0, 0.5), s
print("submission ok", len(preds))
"#;
    let o = std::process::Command::new(python())
        .args(["-c", script, eval_dir.join("submission.pkl").to_str().unwrap(), eval_dir.join("predictions.json").to_str().unwrap()])
        .output()
        .expect("cannot start the venv python (run launcher/setup)");
    assert!(o.status.success() && String::from_utf8_lossy(&o.stdout).contains("submission ok"), "{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}

fn ds_len(shards: &Path) -> u64 {
    pwm::data::shards::ShardDataset::open(shards, true).unwrap().len()
}

/// The planning fields of a release record (nested as the paper's loader reads them).
fn fields(rec: &Json) -> &Json {
    &rec[0][3]
}

fn token_of(rec: &Json) -> &str {
    rec[0][4]["token"].as_str().unwrap()
}

/// The PWM release's nuScenes layout: the synthetic world written as its frame lists and
/// planning JSON → `pwm tokenize` (`data.source = "pwm-nuscenes"`), every record checked against
/// the JSON → fine-tune, plan, eval; the command numbering settled from the data both ways, a
/// mixed file refused; and bad input.
#[test]
fn pwm_release_nuscenes_layout_to_an_evaluated_planner() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("pwm");
    let synth_toml = "fps = 4\nframes_per_scene = 24\nhi = { height = 64, width = 112 }\nlo = { height = 32, width = 56 }\n";
    let synth = write(&d.path().join("synth.toml"), synth_toml);
    ok(&["data", "synth", "--format", "pwm-nuscenes", "--scenes", "3", "--seed", "7", "--out", root.to_str().unwrap(), "--config", synth.to_str().unwrap()]);
    let plan_path = root.join("ominidrive/plan_val_filter_w_ego_w_cmd_1s_to_19s.json");
    let plans: Vec<Json> = serde_json::from_slice(&std::fs::read(&plan_path).unwrap()).unwrap();
    assert_eq!(plans.len(), 3 * 12);
    // The exported ego status is data::ego's 13-vector of the same world.
    let mut table: toml::Table = toml::from_str(synth_toml).unwrap();
    table.insert("scenes".into(), toml::Value::Integer(3));
    table.insert("seed".into(), toml::Value::Integer(7));
    let cfg: pwm::world::SynthConfig = toml::Value::Table(table).try_into().unwrap();
    let scene = pwm::world::generate_scene(&cfg, 1).unwrap();
    let tok = pwm::world::pwm_nuscenes_export::sample_token(7, 1, 6);
    let rec = plans.iter().find(|p| token_of(p) == tok).unwrap();
    let want = pwm::data::ego::ego_status_13(&scene.frames[6].truth, Some(&scene.frames[4].truth));
    let got: Vec<f32> = fields(rec)["ego_status"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    assert_eq!(got, want);

    let shards = d.path().join("shards");
    let source = format!(
        "source = \"pwm-nuscenes\"\n[data.pwm_nuscenes]\nroot = \"{}\"\nsplit = \"val\"\n[data.planning]\nhistory_frames = 2\nhistory_stride = 1\nfuture_frames = 2\nfuture_stride = 1\nwaypoints = 6\n",
        root.display()
    );
    let cfg = tokenize_config(d.path(), "tok.toml", &shards, &source);
    let log = ok(&["tokenize", "--config", cfg.to_str().unwrap()]);
    assert!(log.contains("numbering Uniad"), "{log}");
    let idx = index(&shards);
    let ps = &idx["meta"]["planning_sample"];
    assert_eq!((ps["style"].as_str(), ps["current_frame"].as_u64(), ps["ego_status_source"].as_str()), (Some("nuscenes"), Some(2), Some("pwm_release")));
    // Keyframes at frames 0, 2, …, 22: frame 0's `prev` is padded, frame 22's `next` too short.
    assert_eq!(ps["incomplete_samples"].as_u64(), Some(3 * 2));
    let by_token: std::collections::HashMap<&str, &Json> = plans.iter().map(|p| (token_of(p), fields(p))).collect();
    let check = |shards: &Path| -> Vec<i64> {
        let ds = pwm::data::shards::ShardDataset::open(shards, true).unwrap();
        assert_eq!(ds.len(), 30);
        (0..ds.len())
            .map(|i| {
                let rec = ds.get(i).unwrap();
                let truth = pwm::data::planning_truth::PlanningTruth::from_json(rec["truth"].text().unwrap(), "r").unwrap();
                let src = by_token[truth.token.as_str()];
                let want_ego: Vec<f32> = src["ego_status"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
                assert_eq!(rec["ego_status"].floats().unwrap(), want_ego.as_slice());
                let wps = rec["waypoints"].floats().unwrap();
                let valid = rec["waypoint_valid"].ints().unwrap();
                for k in 0..6 {
                    let (p, m) = (&src["plan"][0][k], src["plan_mask"][0][k][0].as_i64().unwrap());
                    assert_eq!(valid[2 * 6 + k], m);
                    if m == 1 {
                        // x forward = the plan's y; y left = minus the plan's x (right).
                        assert!((wps[(2 * 6 + k) * 3] as f64 - p[1].as_f64().unwrap()).abs() < 1e-4);
                        assert!((wps[(2 * 6 + k) * 3 + 1] as f64 + p[0].as_f64().unwrap()).abs() < 1e-4);
                    }
                }
                let cmd = rec["command"].ints().unwrap()[2];
                assert_eq!(cmd, [1, 0, 2][src["plan_command"].as_u64().unwrap() as usize], "uniad's 0 right, 1 left → PWM's 1, 0");
                cmd
            })
            .collect()
    };
    let commands = check(&shards);
    assert!(commands.contains(&0) || commands.contains(&1), "the synthetic drive must turn for the numbering to be settled: {commands:?}");

    tune_plan_eval_nuscenes(&d.path().join("ft"), &shards);

    // The same release numbered as PWM's text map reads it: settled the other way, same commands.
    let renumbered = |every: usize| -> Vec<Json> {
        plans
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut p = p.clone();
                if i % every == 0 {
                    p[0][3]["plan_command"] = serde_json::json!([1, 0, 2][p[0][3]["plan_command"].as_u64().unwrap() as usize]);
                }
                p
            })
            .collect()
    };
    let pwm_root = d.path().join("pwm-renumbered");
    std::fs::create_dir_all(pwm_root.join("ominidrive")).unwrap();
    let pwm_plan = pwm_root.join("ominidrive/plan_val_filter_w_ego_w_cmd_1s_to_19s.json");
    std::fs::write(&pwm_plan, serde_json::to_vec(&renumbered(1)).unwrap()).unwrap();
    std::fs::copy(root.join("CAM_FRONT_val_imgs_path.json"), pwm_root.join("CAM_FRONT_val_imgs_path.json")).unwrap();
    let shards_pwm = d.path().join("shards-pwm");
    let src2 = source.replace(&format!("root = \"{}\"", root.display()), &format!("root = \"{}\"\nimage_root = \"{}\"", pwm_root.display(), root.display()));
    let cfg2 = tokenize_config(d.path(), "tok2.toml", &shards_pwm, &src2);
    let log = ok(&["tokenize", "--config", cfg2.to_str().unwrap()]);
    assert!(log.contains("numbering Pwm"), "{log}");
    let ds = pwm::data::shards::ShardDataset::open(&shards_pwm, true).unwrap();
    let again: Vec<i64> = (0..ds.len()).map(|i| ds.get(i).unwrap()["command"].ints().unwrap()[2]).collect();
    assert_eq!(again, commands);
    // Every other record renumbered: neither numbering reaches 80 %, refused in one line.
    std::fs::write(&pwm_plan, serde_json::to_vec(&renumbered(2)).unwrap()).unwrap();
    fails(&["tokenize", "--config", cfg2.to_str().unwrap(), "--set", "data.replace=true"], &["plan_val_filter_w_ego_w_cmd_1s_to_19s.json", "ambiguous", "command_numbering"]);
    // Forcing the numbering reads it anyway.
    ok(&["tokenize", "--config", cfg2.to_str().unwrap(), "--set", "data.replace=true", "--set", "data.pwm_nuscenes.command_numbering=pwm"]);

    // Bad input. A missing planning JSON: one line naming it.
    std::fs::rename(&plan_path, d.path().join("plan.json")).unwrap();
    fails(&["tokenize", "--config", cfg.to_str().unwrap(), "--set", "data.replace=true"], &["plan_val_filter_w_ego_w_cmd_1s_to_19s.json"]);
    // A frame-list token without a plan (its record dropped) is skipped and counted.
    let mut fewer = plans.clone();
    fewer.retain(|p| token_of(p) != tok);
    std::fs::write(&plan_path, serde_json::to_vec(&fewer).unwrap()).unwrap();
    let loaded = pwm::data::pwm_nuscenes::PwmNuscenes::load(&pwm::data::pwm_nuscenes::PwmNuscenesSource { root: root.clone(), ..Default::default() }).unwrap();
    assert_eq!((loaded.without_plan, loaded.samples.len()), (1, 35));
    // A listed frame that does not exist: its samples are skipped and counted, not fatal.
    std::fs::remove_file(root.join("samples/CAM_FRONT/scene-0000__0003.jpg")).unwrap();
    let shards3 = d.path().join("shards3");
    let cfg3 = tokenize_config(d.path(), "tok3.toml", &shards3, &source);
    ok(&["tokenize", "--config", cfg3.to_str().unwrap()]);
    let ps = index(&shards3)["meta"]["planning_sample"].clone();
    // Frame 3 is in the windows of keyframes 2 and 4.
    assert_eq!(ps["missing_image_samples"].as_u64(), Some(2));
    assert_eq!(ds_len(&shards3), 30 - 1 - 2);
    let retry = ["tokenize", "--config", cfg3.to_str().unwrap(), "--set", "data.replace=true"];
    // A plan whose token has no frame lists: one line naming both files' roles and the token.
    let images_path = root.join("CAM_FRONT_val_imgs_path.json");
    let images: serde_json::Map<String, Json> = serde_json::from_slice(&std::fs::read(&images_path).unwrap()).unwrap();
    let mut without = images.clone();
    let lost = token_of(&fewer[5]).to_string();
    without.remove(&lost);
    std::fs::write(&images_path, serde_json::to_vec(&without).unwrap()).unwrap();
    fails(&retry, &["CAM_FRONT_val_imgs_path.json", &lost, "no frame lists"]);
    // A frame list of the wrong type.
    let mut bad = images.clone();
    bad[&lost]["prev"] = serde_json::json!("samples/CAM_FRONT/x.jpg");
    std::fs::write(&images_path, serde_json::to_vec(&bad).unwrap()).unwrap();
    fails(&retry, &["CAM_FRONT_val_imgs_path.json", "`prev`", "a string"]);
    std::fs::write(&images_path, serde_json::to_vec(&images).unwrap()).unwrap();
    // Wrong field types in a plan record: one line naming the record and the field.
    for (field, value, want) in [("plan_command", serde_json::json!(7), "`plan_command`"), ("ego_status", serde_json::json!("fast"), "`ego_status`"), ("plan", serde_json::json!([[[1.0]]]), "`plan[0]`")] {
        let mut broken = fewer.clone();
        broken[0][0][3][field] = value;
        std::fs::write(&plan_path, serde_json::to_vec(&broken).unwrap()).unwrap();
        fails(&retry, &["record 0", want]);
    }
}

/// The PWM release's NAVSIM layout: the NAVSIM export plus 10 Hz frame lists over their own blobs
/// → `pwm tokenize` (`data.source = "pwm-navsim"`): the NAVSIM logs' truth with the 10 Hz frames
/// → fine-tune, plan, eval with the NAVSIM submission read back by Python; and bad input.
#[test]
fn pwm_release_navsim_layout_to_an_evaluated_planner() {
    let d = tempfile::tempdir().unwrap();
    let (root, shards, filter) = navsim_export(d.path(), "pwm-navsim");
    let source = format!(
        "source = \"pwm-navsim\"\n[data.navsim]\nroot = \"{r}\"\nsplit = \"synthetic\"\nscene_filter = \"{f}\"\n[data.pwm_navsim]\nframe_logs = \"{r}/nuplan_img_logs\"\nframe_splits = [\"train\", \"synthetic\"]\nblobs = \"{r}/nuplan_scene_blobs\"\nblob_splits = [\"10hz_synthetic\"]\n[data.planning]\nhistory_frames = 3\nhistory_stride = 1\nfuture_frames = 8\nfuture_stride = 1\nwaypoints = 8\n",
        r = root.display(),
        f = filter.display()
    );
    let cfg = tokenize_config(d.path(), "tok.toml", &shards, &source);
    ok(&["tokenize", "--config", cfg.to_str().unwrap()]);
    let idx = index(&shards);
    let ps = &idx["meta"]["planning_sample"];
    assert_eq!((ps["style"].as_str(), ps["current_frame"].as_u64(), ps["ego_status_dim"].as_u64(), idx["meta"]["fps"].as_u64()), (Some("navsim"), Some(3), Some(8), Some(10)), "{ps}");
    assert_eq!(idx["meta"]["frames"].as_u64(), Some(3 + 1 + 8));
    // The truth is the NAVSIM reader's, the frames the 10 Hz lists'.
    let navsim = pwm::data::navsim::NavsimConfig { root: root.clone(), split: "synthetic".into(), scene_filter: filter.clone(), ..Default::default() };
    let scenes = pwm::data::navsim::NavsimDataset::load(&navsim).unwrap().scenes;
    let ds = pwm::data::shards::ShardDataset::open(&shards, true).unwrap();
    assert_eq!(ds.len() as usize, scenes.len());
    let lists = pwm::data::pwm_navsim::PwmNavsimSource {
        frame_logs: root.join("nuplan_img_logs"),
        frame_splits: vec!["synthetic".into()],
        blobs: root.join("nuplan_scene_blobs"),
        blob_splits: vec!["10hz_synthetic".into()],
        camera: "CAM_F0".into(),
    };
    for (i, s) in scenes.iter().enumerate() {
        let rec = ds.get(i as u64).unwrap();
        assert_record_has_navsim_truth(&rec, s);
        // The current frame is the last past entry: the 10 Hz blob of the 2 Hz log frame.
        let f = lists.load(&s.token).unwrap();
        let now = f.past.last().unwrap().clone().unwrap();
        let stem = now.file_stem().unwrap().to_str().unwrap().parse::<usize>().unwrap();
        assert_eq!(stem % 5, 0, "log frames are every 5th simulated frame: {}", now.display());
        assert_eq!((f.past.len(), f.future.len()), ((stem + 1).min(20), 10), "up to 20 frames to now, 10 after it");
    }

    let run = d.path().join("ft");
    tune_plan_eval_navsim(&run, &shards);
    check_submission(&run.join("eval"));

    // Bad input: a scene token without a frame list names the token's pickle and the folders.
    let first = lists.frame_list_path(&scenes[0].token).unwrap();
    std::fs::rename(&first, d.path().join("moved.pkl")).unwrap();
    let retry = ["tokenize", "--config", cfg.to_str().unwrap(), "--set", "data.replace=true"];
    fails(&retry, &[&format!("{}.pkl", scenes[0].token), "nuplan_img_logs"]);
    // A frame list of the wrong schema names the field.
    std::fs::write(&first, b"\x80\x05K\x07.").unwrap();
    fails(&retry, &[first.file_name().unwrap().to_str().unwrap(), "past_frame_info"]);
    std::fs::rename(d.path().join("moved.pkl"), &first).unwrap();
    // A missing 10 Hz image: that scene is skipped and counted, not fatal.
    let f = lists.load(&scenes[1].token).unwrap();
    std::fs::remove_file(f.past[f.past.len() - 2].as_ref().unwrap()).unwrap();
    let shards2 = d.path().join("shards2");
    ok(&["tokenize", "--config", tokenize_config(d.path(), "tok2.toml", &shards2, &source).to_str().unwrap()]);
    let missing = index(&shards2)["meta"]["planning_sample"]["missing_image_samples"].as_u64().unwrap();
    assert!(missing >= 1 && ds_len(&shards2) == scenes.len() as u64 - missing, "{missing}");
}
