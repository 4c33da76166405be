//! `pwm demo`: the pipeline on the embedded default (the synthetic world), on a CPU, with the
//! debug configs: tokenizer stage 1 (Q_h) and stage 2 (Q_l with context), tokenizing the world
//! into shards, PWM pretraining (3:1:1 with the Dynamic Focal Loss), forecasting held-out clips,
//! planning fine-tuning from the pretraining run (with forecasting, and the same run with
//! forecasting off as an ablation), and the planning evaluation against the baselines.
//! It writes `report.md` with every stage's metrics, the metric tables, forecast strips and BEV
//! plots, plus TensorBoard logs under each stage's run directory.

use crate::config::Config;
use crate::dist::SingleProcess;
use crate::eval::EvalReport;
use crate::planner::evaluate::{clip_scores, ClipScore};
use crate::planner::{evaluate_checkpoint, EvalOptions};
use crate::study::claim::{check, untested, Claim};
use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

const TOKENIZER_HIGH: &str = include_str!("../../configs/debug/tokenizer_high.toml");
const TOKENIZER_LOW: &str = include_str!("../../configs/debug/tokenizer.toml");
const TOKENIZE: &str = include_str!("../../configs/debug/tokenize.toml");
const PRETRAIN: &str = include_str!("../../configs/debug/pretrain.toml");
const FINETUNE: &str = include_str!("../../configs/debug/finetune_nuscenes.toml");

/// Scenes of the demo's world and fine-tuning steps: sized so that the whole demo stays well
/// inside ten minutes on two CPU cores.
const DEMO_SCENES: usize = 600;
const FINETUNE_STEPS: usize = 1500;

fn config(text: &str, name: &str, sets: &[String]) -> Result<Config> {
    Config::from_toml_str(text, Path::new(name), sets)
}

fn train(text: &str, name: &str, run_dir: &Path, sets: &[String]) -> Result<BTreeMap<String, f64>> {
    println!("demo: {name} -> {}", run_dir.display());
    let outcome = crate::schedule::train(config(text, name, sets)?, run_dir, &SingleProcess)?;
    Ok(outcome.eval)
}

pub fn run(out: &Path) -> Result<()> {
    let start = std::time::Instant::now();
    crate::observe::init_logging(&crate::config::LoggingConfig { level: "warn".into(), ..Default::default() }, 0);
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let (high, low, shards, pretrain) = (out.join("tokenizer-high"), out.join("tokenizer"), out.join("shards"), out.join("pretrain"));

    let high_eval = train(TOKENIZER_HIGH, "configs/debug/tokenizer_high.toml", &high, &[])?;
    let low_eval = train(TOKENIZER_LOW, "configs/debug/tokenizer.toml", &low, &[format!("schedule.high_from={}", high.display())])?;
    println!("demo: tokenize -> {}", shards.display());
    // The world is tokenised with the tokenizer just trained (at its frame sizes).
    let tok_sets = [
        format!("data.out={}", shards.display()),
        "data.codec.kind=learned".to_string(),
        format!("data.codec.checkpoint={}", low.display()),
        "data.context_resolution=[32, 64]".to_string(),
        "data.dynamic_resolution=[16, 32]".to_string(),
        // More scenes and longer clips than the test config: the planner needs the variety.
        format!("data.synth.scenes={DEMO_SCENES}"),
        "data.synth.frames_per_scene=24".to_string(),
        // The cameras' rate (the test config samples at 2 Hz for pretraining's sake): the
        // fine-tuning strides below are set for 12 Hz.
        "data.synth.fps=12".to_string(),
    ];
    crate::tokenize::run(&config(TOKENIZE, "configs/debug/tokenize.toml", &tok_sets)?)?;
    // 100 steps: the pretraining is only the fine-tuning's starting point here, and the
    // demo stays within its time budget.
    let pre_eval = train(PRETRAIN, "configs/debug/pretrain.toml", &pretrain, &[format!("data.shards={}", shards.display()), "train.steps=100".into()])?;
    println!("demo: forecast");
    super::forecast::run(&pretrain, &["forecast.frames=6".into(), "forecast.clips=3".into()])?;
    let (finetune, no_forecast) = (out.join("finetune"), out.join("finetune-no-forecast"));
    let ft_sets = |extra: &[&str]| -> Vec<String> {
        let mut v = vec![
            format!("data.shards={}", shards.display()),
            format!("checkpoint.init_from={}", pretrain.display()),
            format!("train.steps={FINETUNE_STEPS}"),
            "train.eval_every=200".into(),
            "data.eval_clips=48".into(),
        ];
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let ft_eval = train(FINETUNE, "configs/debug/finetune_nuscenes.toml", &finetune, &ft_sets(&[]))?;
    train(FINETUNE, "configs/debug/finetune_nuscenes.toml", &no_forecast, &ft_sets(&["data.future_frames=0", "run.name=finetune-no-forecast-debug"]))?;
    println!("demo: evaluate");
    let opts = EvalOptions { compare: no_forecast.display().to_string(), ..Default::default() };
    let ev = evaluate_checkpoint(&finetune, &opts, Some(&out.join("eval")))?;
    let claims = paper_claims(&finetune, &no_forecast)?;

    let mut md = String::from("# pwm demo: the synthetic driving world\n\n");
    let _ = writeln!(md, "Ran in {:.0} s on the CPU (`pwm demo`). Each stage's run directory holds its resolved config, `metrics.jsonl`, `eval.jsonl`, TensorBoard logs (`tb/`) and checkpoints.\n", start.elapsed().as_secs_f64());
    let _ = writeln!(md, "{}\n", planning_verdict(&ev.report));
    md.push_str(&claims);
    for (title, dir, eval) in [
        ("Tokenizer stage 1 (Q_h, context frames)", &high, &high_eval),
        ("Tokenizer stage 2 (Q_l, dynamic frames, with context)", &low, &low_eval),
        ("PWM pretraining (held-out clips)", &pretrain, &pre_eval),
        ("Planning fine-tuning (held-out clips, teacher-forced)", &finetune, &ft_eval),
    ] {
        let _ = writeln!(md, "## {title}\n\nRun: `{}`\n\n| metric | value |\n|---|---|", dir.display());
        for (k, v) in eval {
            let _ = writeln!(md, "| {k} | {v:.4} |");
        }
        md.push('\n');
    }
    md.push_str("Pretraining tokens come from the tokenizer trained above (`data.codec.kind = \"learned\"`); `video_copy_baseline_acc` is the accuracy of repeating the previous frame.\n\n## Forecasts (top: ground truth, bottom: forecast, decoded by the tokenizer)\n\n");
    let fc: serde_json::Value = serde_json::from_slice(&std::fs::read(pretrain.join("forecast/forecast.json"))?)?;
    for c in fc.as_array().into_iter().flatten() {
        let png = c["png"].as_str().unwrap_or_default();
        let rel = Path::new(png).strip_prefix(out).map(|p| p.display().to_string()).unwrap_or_else(|_| png.to_string());
        let _ = writeln!(md, "Clip {}: token accuracy {:.3}, {} forward calls for {} frames, {:.0} frames/s\n\n![forecast]({rel})\n", c["clip"], c["token_accuracy"].as_f64().unwrap_or(0.0), c["forward_calls"], c["forecast"].as_array().map(|a| a.len()).unwrap_or(0), c["frames_per_s"].as_f64().unwrap_or(0.0));
    }
    md.push_str("## Planning evaluation (KV-cached inference on held-out clips)\n\n");
    // The evaluation report's own Markdown, one heading level down.
    for line in ev.report.markdown().lines().skip(1) {
        let _ = writeln!(md, "{}", if line.starts_with('#') { format!("#{line}") } else { line.to_string() });
    }
    md.push_str("\n### BEV plots (green: ground truth, red: PWM, grey: constant velocity) and forecast strips\n\n");
    for (bev, strip) in &ev.pictures {
        let rel = |p: &Path| p.strip_prefix(out).map(|p| p.display().to_string()).unwrap_or_else(|_| p.display().to_string());
        let _ = write!(md, "![bev]({}) ", rel(bev));
        if let Some(s) = strip {
            let _ = write!(md, "![forecast]({})", rel(s));
        }
        md.push_str("\n\n");
    }
    let report = out.join(crate::file_names::REPORT_MD);
    std::fs::write(&report, md).with_context(|| format!("cannot write {}", report.display()))?;
    println!("demo: done in {:.0} s; report {}", start.elapsed().as_secs_f64(), report.display());
    Ok(())
}

/// Bootstrap resamples of the claims' intervals.
const RESAMPLES: usize = 2000;

/// The "claims" section of the report: the paper's three claims, each with its verdict in this
/// run. Forecasting is tested on the two fine-tuning runs (paired over the held-out scenes);
/// CE against DFL and pretraining against none would each need another fine-tuning run as long
/// as the two the demo already makes, which would add half again to its time, so the demo says
/// they were not tested and points to `pwm study`, which runs them.
fn paper_claims(with: &Path, without: &Path) -> Result<String> {
    let opts = EvalOptions { pictures: 0, mlp_scenes: 0, ..Default::default() };
    let (ours, cv) = clip_scores(with, &opts)?;
    let (theirs, _) = clip_scores(without, &opts)?;
    let mut md = String::from("## The paper's claims in this run

");
    for line in claim_lines(&ours, &theirs, &cv)? {
        let _ = writeln!(md, "- {line}");
    }
    md.push_str("
Δ = first minus second, mean [95 % paired bootstrap interval over the held-out scenes] (one seed); L2 and collision averaged over 1/2/3 s (ST-P3 protocol). A claim holds when the whole interval of ΔL2 is below 0.\n\n");
    Ok(md)
}

/// The claim lines on per-scene scores of the runs with and without forecasting and of
/// constant velocity on the same scenes.
fn claim_lines(with: &[ClipScore], without: &[ClipScore], cv: &[ClipScore]) -> Result<Vec<String>> {
    let ids = |v: &[ClipScore]| v.iter().map(|c| c.clip).collect::<Vec<_>>();
    if ids(with) != ids(without) || ids(with) != ids(cv) {
        anyhow::bail!("demo: the runs with and without forecasting were scored on different held-out clips ({:?} vs {:?})", ids(with), ids(without));
    }
    let table = |v: &[ClipScore], f: fn(&ClipScore) -> f64| vec![v.iter().map(f).collect::<Vec<f64>>()];
    let pair = |name: &str, a: (&str, &[ClipScore]), b: (&str, &[ClipScore])| -> Claim {
        let (l2a, l2b) = (table(a.1, |c| c.l2_default), table(b.1, |c| c.l2_default));
        let (ca, cb) = (table(a.1, |c| c.collision_default), table(b.1, |c| c.collision_default));
        check(name, a.0, b.0, (&l2a, &l2b), (&ca, &cb), RESAMPLES)
    };
    Ok(vec![
        pair("forecasting helps planning", ("with forecasting", with), ("forecasting off", without)).sentence(),
        untested("DFL beats CE", "the demo fine-tunes with the Dynamic Focal Loss only."),
        untested("pretraining beats none", "the demo fine-tunes from its pretraining run only."),
        pair("(for reference) PWM beats constant velocity", ("with forecasting", with), ("constant velocity", cv)).sentence(),
    ])
}

/// One sentence comparing PWM with constant velocity on L2 (default protocol, average).
fn planning_verdict(report: &EvalReport) -> String {
    let avg = |name: &str| report.methods.iter().find(|m| m.method == name).and_then(|m| m.l2_m.default.avg);
    match (avg("PWM (pwm)"), avg("constant velocity")) {
        (Some(p), Some(c)) if p < c => format!("**Planning: the fine-tuned model beats constant velocity on held-out scenes: L2 (ST-P3 avg) {p:.3} m vs {c:.3} m ({:.0} % lower).**", 100.0 * (c - p) / c),
        (Some(p), Some(c)) => format!("**Planning: the fine-tuned model does NOT beat constant velocity on held-out scenes: L2 (ST-P3 avg) {p:.3} m vs {c:.3} m.**"),
        _ => "**Planning: no L2 to compare.**".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scores(l2: impl Fn(u64) -> f64) -> Vec<ClipScore> {
        (0..30).map(|clip| ClipScore { clip, l2_default: l2(clip), l2_uniad: 0.0, collision_default: 0.0, collision_uniad: 0.0, forecast_psnr_db: None }).collect()
    }

    #[test]
    fn the_report_gives_each_claim_a_verdict_or_says_it_was_not_tested() {
        let base = |k: u64| 0.6 + (k % 5) as f64 * 0.1;
        // Forecasting 0.1 m worse on every scene; constant velocity 0.3 m worse than PWM.
        let (with, without, cv) = (scores(|k| base(k) + 0.1), scores(base), scores(|k| base(k) + 0.4));
        let lines = claim_lines(&with, &without, &cv).unwrap();
        assert_eq!(lines.len(), 4, "{lines:#?}");
        assert!(lines[0].starts_with("**forecasting helps planning: not held**") && lines[0].contains("with forecasting − forecasting off"), "{}", lines[0]);
        assert!(lines[0].contains("0.100 [0.100, 0.100]"), "{}", lines[0]);
        assert!(lines[1].starts_with("**DFL beats CE: not tested in the demo** (see `pwm study`)"), "{}", lines[1]);
        assert!(lines[2].starts_with("**pretraining beats none: not tested in the demo**"), "{}", lines[2]);
        assert!(lines[3].contains("PWM beats constant velocity: held"), "{}", lines[3]);
        // Scores of different clips are not paired.
        let mut other = without.clone();
        other[3].clip = 99;
        let e = claim_lines(&with, &other, &cv).unwrap_err().to_string();
        assert!(e.contains("different held-out clips"), "{e}");
    }
}
