//! The OpenDV-YouTube layout end to end (export → clips), the plain video-folder reader, and the
//! tokenizer schedule training on OpenDV clips.

mod common;

use pwm::data::opendv::{load_opendv_clips, load_video_folder_clips, pwm_command, OpenDvConfig};
use pwm::world::opendv_export::opendv_command;
use pwm::world::{write_dataset, Format, Resolution, SceneSim, SynthConfig};

fn cfg() -> SynthConfig {
    let mut c = SynthConfig {
        scenes: 3,
        fps: 10,
        frames_per_scene: 30,
        hi: Resolution { height: 64, width: 112 },
        lo: Resolution { height: 32, width: 56 },
        ..Default::default()
    };
    c.opendv.annotation_frames = 10;
    c.opendv.val_every = 3;
    c
}

#[test]
fn export_then_read_clips() {
    let dir = tempfile::tempdir().unwrap();
    let c = cfg();
    write_dataset(dir.path(), &c, Format::OpenDv).unwrap();
    let frame = dir.path().join("full_images/pwm_synthetic/scene-0001/000000029.jpg");
    assert!(frame.is_file(), "{}", frame.display());
    let rc = OpenDvConfig { root: dir.path().to_path_buf(), clip_frames: 5, clip_stride: 5, ..Default::default() };
    let clips = load_opendv_clips(&rc).unwrap();
    // Scenes 0 and 1 are Train (scene 2 is Val): 2 scenes × 3 annotations × 2 clips.
    assert_eq!(clips.len(), 12);
    for (n, clip) in clips.iter().enumerate() {
        assert_eq!(clip.frames.len(), 5);
        assert!(clip.frames.iter().all(|p| p.is_file()));
        assert!(clip.caption.contains("the ego vehicle"));
        // Captions and commands are those of the annotation's first frame.
        let (scene, ann) = (n / 6, (n % 6) / 2);
        let t = SceneSim::new(&c, scene).unwrap().truth(&c, ann * 10).unwrap();
        assert_eq!(clip.caption, t.caption);
        assert_eq!(clip.opendv_cmd, Some(opendv_command(&t)));
        assert_eq!(clip.command, pwm_command(opendv_command(&t)));
    }
    let val = OpenDvConfig { language_file: "OpenDV-YouTube-Language/10hz_YouTube_val.json".into(), ..rc.clone() };
    assert_eq!(load_opendv_clips(&val).unwrap().len(), 6);
    // Discard windows from the metadata shrink the usable range.
    let meta_path = dir.path().join("OpenDV-YouTube.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta_path).unwrap()).unwrap();
    meta[0]["start_discard"] = serde_json::json!(1.0);
    std::fs::write(&meta_path, serde_json::to_vec(&meta).unwrap()).unwrap();
    assert_eq!(load_opendv_clips(&rc).unwrap().len(), 10);
    // A bad command is reported with the file and record.
    let lang = dir.path().join(&rc.language_file);
    let mut anns: serde_json::Value = serde_json::from_slice(&std::fs::read(&lang).unwrap()).unwrap();
    anns[2]["cmd"] = serde_json::json!(99);
    std::fs::write(&lang, serde_json::to_vec(&anns).unwrap()).unwrap();
    let e = format!("{:#}", load_opendv_clips(&rc).unwrap_err());
    assert!(e.contains("10hz_YouTube_train.json") && e.contains("record 2") && e.contains("cmd"), "{e}");
    // The plain reader sees every scene folder as a video.
    let plain = load_video_folder_clips(&dir.path().join("full_images/pwm_synthetic"), 8, 8, 2).unwrap();
    assert_eq!(plain.len(), 3 * 2);
    assert!(plain.iter().all(|c| c.frames.len() == 8 && c.caption.is_empty()));
    assert!(load_video_folder_clips(&dir.path().join("nope"), 8, 8, 1).unwrap_err().to_string().contains("nope"));
}

#[test]
fn tokenizer_schedule_trains_on_opendv_clips() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path(), &cfg(), Format::OpenDv).unwrap();
    let run = dir.path().join("tok");
    let root = dir.path().display().to_string();
    let mut args: Vec<String> = ["train", "--config", common::repo_file("configs/debug/tokenizer_high.toml").to_str().unwrap(), "--run-dir", run.to_str().unwrap()]
        .iter()
        .map(|s| s.to_string())
        .collect();
    for s in ["data.source=opendv".to_string(), format!("data.opendv.root={root}"), "data.opendv.clip_frames=10".into(), "data.opendv.clip_stride=10".into(), "data.window=8".into(), "train.steps=3".into(), "optim.warmup_steps=1".into(), "train.eval_every=3".into(), "logging.progress=false".into()] {
        args.push("--set".into());
        args.push(s);
    }
    let o = common::pwm().args(&args).output().unwrap();
    assert!(o.status.success(), "{}", common::text(&o));
    assert!(std::fs::read_to_string(run.join("eval.jsonl")).unwrap().contains("high_psnr"));
    // A window longer than the clips is refused with the key named.
    let mut bad = args.clone();
    bad.extend(["--set".to_string(), "data.window=40".into()]);
    let o = common::pwm().args(&bad).output().unwrap();
    assert!(!o.status.success() && common::text(&o).contains("data.window"), "{}", common::text(&o));
}

