//! The tokenizer schedule on a weighted mix of real-layout sources: the synthetic world exported
//! as OpenDV-YouTube and as a nuScenes dataroot (CAM_FRONT chain at 12 Hz, read at 10 Hz), a few
//! steps through the binary; both sources are drawn, and a run stopped and resumed draws and
//! trains exactly as an uninterrupted one.

mod common;
use common::*;
use pwm::data::nuscenes::camera_clips::{nuscenes_camera_clips, NuscenesClipConfig};
use pwm::world::{write_dataset, Format, Resolution, SynthConfig};
use std::path::Path;

fn synth(fps: u32) -> SynthConfig {
    let mut c = SynthConfig { scenes: 3, fps, frames_per_scene: 30, hi: Resolution { height: 64, width: 112 }, lo: Resolution { height: 32, width: 56 }, ..Default::default() };
    c.opendv.annotation_frames = 10;
    c.opendv.val_every = 3;
    c
}

/// The debug stage-1 config with two sources appended.
fn mix_config(dir: &Path, opendv: &Path, nuscenes: &Path, second_kind_section: bool) -> std::path::PathBuf {
    let base = std::fs::read_to_string(repo_file("configs/debug/tokenizer_high.toml")).unwrap();
    let nus = if second_kind_section {
        format!("[data.sources.nuscenes]\ndataroot = {:?}\nversion = \"v1.0-mini\"\nsplit = \"all\"\nclip_frames = 12\nclip_stride = 12\n", nuscenes.display().to_string())
    } else {
        String::new()
    };
    let body = format!(
        "{base}\n[[data.sources]]\nkind = \"opendv\"\nweight = 1.0\neval_clips = 1\n[data.sources.opendv]\nroot = {:?}\nclip_frames = 10\nclip_stride = 10\n\n[[data.sources]]\nkind = \"nuscenes\"\nweight = 1.0\neval_clips = 1\n{nus}",
        opendv.display().to_string()
    );
    let p = dir.join(if second_kind_section { "mix.toml" } else { "bad.toml" });
    std::fs::write(&p, body).unwrap();
    p
}

fn train(cfg: &Path, run: &Path, extra: &[&str]) -> std::process::Output {
    let mut args: Vec<String> = vec!["train".into(), "--config".into(), cfg.display().to_string(), "--run-dir".into(), run.display().to_string()];
    let sets = ["data.window=8", "train.steps=6", "train.batch_size=2", "train.log_every=1", "train.eval_every=6", "checkpoint.every=3", "optim.warmup_steps=1", "logging.progress=false"];
    for s in sets.iter().chain(extra) {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    pwm().args(&args).output().unwrap()
}

fn last_eval(run: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run.join("eval.jsonl")).unwrap();
    let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    v["metrics"].clone()
}

#[test]
fn two_source_mix_draws_both_and_resumes_with_the_same_draws() {
    let d = tempfile::tempdir().unwrap();
    let (opendv, nuscenes) = (d.path().join("opendv"), d.path().join("nuscenes"));
    write_dataset(&opendv, &synth(10), Format::OpenDv).unwrap();
    write_dataset(&nuscenes, &synth(12), Format::NuScenes).unwrap();
    // 2.5 s of 12 Hz chain per scene read at 10 Hz: 25 frames, two clips of 12.
    let nc = NuscenesClipConfig { dataroot: nuscenes.clone(), version: "v1.0-mini".into(), split: "all".into(), clip_frames: 12, clip_stride: 12, ..Default::default() };
    let clips = nuscenes_camera_clips(&nc, "test").unwrap();
    assert_eq!(clips.len(), 6);
    assert!(clips.iter().all(|c| c.frames.iter().all(|p| p.is_file())));
    assert!(clips[0].frames.iter().any(|p| p.to_string_lossy().contains("sweeps/CAM_FRONT")), "sweeps are read, not keyframes only");

    let cfg = mix_config(d.path(), &opendv, &nuscenes, true);
    let a = d.path().join("a");
    let o = train(&cfg, &a, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("tokenizer sources: opendv (weight 1, 5 + 1 clips), nuscenes (weight 1, 5 + 1 clips)"), "{}", text(&o));
    let ea = last_eval(&a);
    let draws = |e: &serde_json::Value, s: &str| e[format!("draws/{s}")].as_f64().unwrap_or_else(|| panic!("no draws/{s} in {e}"));
    assert_eq!(draws(&ea, "opendv") + draws(&ea, "nuscenes"), 12.0, "6 steps of 2: {ea}");
    assert!(draws(&ea, "opendv") > 0.0 && draws(&ea, "nuscenes") > 0.0, "both sources drawn: {ea}");
    assert!(ea["opendv/high_psnr"].is_number() && ea["nuscenes/high_psnr"].is_number() && ea["high_psnr"].is_number(), "{ea}");

    // Stopped at step 3 and resumed: the same losses, draws and weights.
    let b = d.path().join("b");
    let o = train(&cfg, &b, &["train.stop_at=3"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = train(&cfg, &b, &[]);
    assert!(o.status.success() && text(&o).contains("resumed from"), "{}", text(&o));
    let la = losses(&a);
    let lb: Vec<(u64, f64)> = losses(&b).into_iter().filter(|(s, _)| la.iter().any(|(t, _)| t == s)).collect();
    assert_eq!(la, lb);
    let eb = last_eval(&b);
    assert_eq!((draws(&ea, "opendv"), draws(&ea, "nuscenes")), (draws(&eb, "opendv"), draws(&eb, "nuscenes")));
    let read = |r: &Path| std::fs::read(r.join("checkpoints/step-00000006/model.safetensors")).unwrap();
    assert!(read(&a) == read(&b), "weights differ after resume");

    // A source without its section is refused with its index and the section to add.
    let bad = mix_config(d.path(), &opendv, &nuscenes, false);
    let o = train(&bad, &d.path().join("c"), &[]);
    assert!(!o.status.success() && text(&o).contains("data.sources[1]") && text(&o).contains("[data.sources.nuscenes]"), "{}", text(&o));
    // The old one-source key beside the list is refused, naming both.
    let o = train(&cfg, &d.path().join("e"), &["data.source=opendv"]);
    assert!(!o.status.success() && text(&o).contains("data.source") && text(&o).contains("[[data.sources]]"), "{}", text(&o));
}
