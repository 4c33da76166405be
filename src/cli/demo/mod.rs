//! `pwm demo`: the pipeline on the embedded default (the synthetic world): tokenizer stage 1
//! (Q_h) and stage 2 (Q_l with context), tokenizing the world into shards, PWM pretraining
//! (3:1:1 with the Dynamic Focal Loss), forecasting held-out clips, planning fine-tuning from the
//! pretraining run (with forecasting, and the same run with forecasting off as an ablation), and
//! the planning evaluation against the baselines, at one of two scales (`scale.rs`): `cpu` (the
//! debug configs, on a CPU) or `gpu` (configs/small, on `cuda`, with the CE and from-scratch
//! fine-tunings too and a 510-scene held-out split).
//! It writes `report.md` with every stage's metrics and wall time, the paper's claims, the
//! metric tables, forecast strips and BEV plots, plus TensorBoard logs under each stage's run
//! directory.

pub mod scale;

use crate::config::{Config, DeviceSetting};
use crate::dist::SingleProcess;
use crate::eval::EvalReport;
use crate::planner::evaluate::{clip_scores, ClipScore};
use crate::planner::{evaluate_checkpoint, EvalOptions};
use crate::study::claim::{check, untested, Claim};
use anyhow::{Context, Result};
use scale::{Embedded, Plan, Scale};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

fn config(e: Embedded, sets: &[String]) -> Result<Config> {
    Config::from_toml_str(e.text, Path::new(e.path), sets)
}

/// The stages' wall times, in the order they ran.
#[derive(Default)]
struct Clock(Vec<(String, f64)>);

impl Clock {
    fn time<T>(&mut self, stage: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let t0 = Instant::now();
        let out = f()?;
        self.0.push((stage.to_string(), t0.elapsed().as_secs_f64()));
        Ok(out)
    }
}

fn train(e: Embedded, run_dir: &Path, sets: &[String]) -> Result<BTreeMap<String, f64>> {
    println!("demo: {} -> {}", e.path, run_dir.display());
    let outcome = crate::schedule::train_stage(config(e, sets)?, run_dir, &SingleProcess, "pwm demo").with_context(|| format!("demo: {}", e.path))?;
    Ok(outcome.eval)
}

/// The fine-tuning runs of the demo, each scored on the same held-out clips.
struct Finetunings {
    with: PathBuf,
    without: PathBuf,
    /// Cross-entropy instead of the DFL, and from scratch instead of from pretraining (when the
    /// scale's plan has `all_claims`).
    ce: Option<PathBuf>,
    scratch: Option<PathBuf>,
}

pub fn run(out: &Path, scale: Scale, device: Option<DeviceSetting>, sets: &[String]) -> Result<()> {
    let plan = Plan::new(scale, device, sets)?;
    let start = Instant::now();
    let mut clock = Clock::default();
    crate::observe::init_logging(&crate::config::LoggingConfig { level: "warn".into(), ..Default::default() }, 0);
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let (high, low, shards, pretrain) = (out.join("tokenizer-high"), out.join("tokenizer"), out.join("shards"), out.join("pretrain"));

    let high_eval = clock.time("tokenizer stage 1", || train(plan.tokenizer_high, &high, &plan.sets("tokenizer-high", &[])))?;
    let low_eval = clock.time("tokenizer stage 2", || train(plan.tokenizer_low, &low, &plan.sets("tokenizer", &[format!("schedule.high_from={}", high.display())])))?;
    // The world is tokenised with the tokenizer just trained (at its frame sizes).
    let codec = ["data.codec.kind=learned".to_string(), format!("data.codec.checkpoint={}", low.display())];
    let tok_cfg = config(plan.tokenize, &plan.sets("tokenize", &[&[format!("data.out={}", shards.display())][..], &codec].concat()))?;
    clock.time("tokenize", || {
        println!("demo: tokenize -> {}", shards.display());
        crate::tokenize::run(&tok_cfg)
    })?;
    let held_out = match plan.held_out {
        Some(e) => {
            let dir = out.join("shards-held-out");
            // The same codec and frame sizes as the training shards, so the vocabularies match.
            let tc: crate::tokenize::TokenizeConfig = tok_cfg.section("data")?;
            let mut first = vec![format!("data.out={}", dir.display()), format!("data.context_resolution={:?}", tc.context_resolution), format!("data.dynamic_resolution={:?}", tc.dynamic_resolution)];
            first.extend(codec.iter().cloned());
            let cfg = config(e, &plan.sets("held-out", &crate::study::held_out_tokenize_sets(&shards, &first)))?;
            clock.time("tokenize held-out split", || {
                println!("demo: tokenize held-out split -> {}", dir.display());
                crate::tokenize::run(&cfg)
            })?;
            Some(dir)
        }
        None => None,
    };
    let pre_eval = clock.time("pretraining", || train(plan.pretrain, &pretrain, &plan.sets("pretrain", &[format!("data.shards={}", shards.display())])))?;
    clock.time("forecast", || {
        println!("demo: forecast");
        super::forecast::run(&pretrain, &plan.sets("forecast", &[]))
    })?;
    // `name` is the run's name without the scale's suffix.
    let ft_sets = |init: &Path, name: Option<&str>, extra: &[&str]| -> Vec<String> {
        let mut v = vec![format!("data.shards={}", shards.display()), format!("checkpoint.init_from={}", init.display())];
        v.extend(extra.iter().map(|s| s.to_string()));
        v.extend(name.map(|n| format!("run.name={n}-{}", plan.run_suffix)));
        plan.sets("finetune", &v)
    };
    let runs = Finetunings {
        with: out.join("finetune"),
        without: out.join("finetune-no-forecast"),
        ce: plan.all_claims.then(|| out.join("finetune-ce")),
        scratch: plan.all_claims.then(|| out.join("finetune-scratch")),
    };
    let ft_eval = clock.time("fine-tuning", || train(plan.finetune, &runs.with, &ft_sets(&pretrain, None, &[])))?;
    clock.time("fine-tuning, forecasting off", || train(plan.finetune, &runs.without, &ft_sets(&pretrain, Some("finetune-no-forecast"), &["data.future_frames=0"])))?;
    if let Some(dir) = &runs.ce {
        clock.time("fine-tuning, cross-entropy", || train(plan.finetune, dir, &ft_sets(&pretrain, Some("finetune-ce"), &["schedule.dfl=false"])))?;
    }
    if let Some(dir) = &runs.scratch {
        // An empty `checkpoint.init_from`: seeded initial weights instead of the pretraining run.
        clock.time("fine-tuning, from scratch", || train(plan.finetune, dir, &ft_sets(Path::new(""), Some("finetune-scratch"), &[])))?;
    }
    let eval_opts = EvalOptions {
        device: plan.device,
        shards: held_out.as_ref().map(|d| d.display().to_string()).unwrap_or_default(),
        batch_size: plan.eval_batch_size,
        ..Default::default()
    };
    let ev = clock.time("evaluation", || {
        println!("demo: evaluate");
        evaluate_checkpoint(&runs.with, &EvalOptions { compare: runs.without.display().to_string(), ..eval_opts.clone() }, Some(&out.join("eval")))
    })?;
    let claims = clock.time("claims (every run planned again, per scene)", || paper_claims(&runs, &EvalOptions { pictures: 0, mlp_scenes: 0, ..eval_opts.clone() }))?;

    let mut md = String::from("# pwm demo: the synthetic driving world\n\n");
    let command = match scale {
        Scale::Cpu => "pwm demo".to_string(),
        Scale::Gpu => "pwm demo --scale gpu".to_string(),
    };
    let _ = writeln!(md, "Ran in {:.0} s at the `{}` scale on `{}` (`{command}`). Each stage's run directory holds its resolved config, `metrics.jsonl`, `eval.jsonl`, TensorBoard logs (`tb/`) and checkpoints.\n", start.elapsed().as_secs_f64(), scale.name(), plan.device);
    let _ = writeln!(md, "{}\n", planning_verdict(&ev.report));
    if let Some(dir) = &held_out {
        if let Some(world) = crate::study::held_out_world(dir, "the demo's held-out split")? {
            md.push_str(&crate::study::split_summary(dir, &world, &claims.clips));
        }
        md.push_str("Every fine-tuning run is planned on the held-out split above. Its scenes are all held out, so the ego-status MLP (fitted on the training scenes before the held-out clips of the same shards) has nothing to fit and is left out.\n\n");
    }
    md.push_str(&claims.markdown);
    md.push_str("## Wall time of each stage\n\n| stage | s |\n|---|---|\n");
    for (stage, s) in &clock.0 {
        let _ = writeln!(md, "| {stage} | {s:.1} |");
    }
    md.push('\n');
    for (title, dir, eval) in [
        ("Tokenizer stage 1 (Q_h, context frames)", &high, &high_eval),
        ("Tokenizer stage 2 (Q_l, dynamic frames, with context)", &low, &low_eval),
        ("PWM pretraining (held-out clips)", &pretrain, &pre_eval),
        ("Planning fine-tuning (held-out clips, teacher-forced)", &runs.with, &ft_eval),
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

/// The "claims" section of the report and the held-out clips it scored.
struct Claims {
    markdown: String,
    clips: Vec<u64>,
}

/// Per-scene scores of the demo's runs on the same held-out clips.
struct RunScores {
    with: Vec<ClipScore>,
    without: Vec<ClipScore>,
    constant_velocity: Vec<ClipScore>,
    ce: Option<Vec<ClipScore>>,
    scratch: Option<Vec<ClipScore>>,
}

/// The paper's three claims, each with its verdict in this run, paired over the held-out
/// scenes: forecasting on the runs with and without it; DFL against CE and pretraining against
/// none on the CE and from-scratch runs (both scales make them; a plan without them reports
/// those claims as not tested and points to `pwm study`).
fn paper_claims(runs: &Finetunings, opts: &EvalOptions) -> Result<Claims> {
    let with = clip_scores(&runs.with, opts)?;
    let scores = |dir: &Option<PathBuf>| -> Result<Option<Vec<ClipScore>>> { dir.as_ref().map(|d| clip_scores(d, opts).map(|s| s.ours)).transpose() };
    let s = RunScores { without: clip_scores(&runs.without, opts)?.ours, ce: scores(&runs.ce)?, scratch: scores(&runs.scratch)?, with: with.ours, constant_velocity: with.constant_velocity };
    let mut md = String::from("## The paper's claims in this run\n\n");
    for line in claim_lines(&s)? {
        let _ = writeln!(md, "- {line}");
    }
    md.push_str("\nΔ = first minus second, mean [95 % paired bootstrap interval over the held-out scenes] (one seed); L2 and collision averaged over 1/2/3 s (ST-P3 protocol). A claim holds when the whole interval of ΔL2 is below 0.\n\n");
    Ok(Claims { markdown: md, clips: s.with.iter().map(|c| c.clip).collect() })
}

/// The claim lines on per-scene scores: forecasting, DFL against CE, pretraining against none
/// (each "not tested" without its run), and PWM against constant velocity for reference.
fn claim_lines(s: &RunScores) -> Result<Vec<String>> {
    let ids = |v: &[ClipScore]| v.iter().map(|c| c.clip).collect::<Vec<_>>();
    let others = [("forecasting off", Some(&s.without)), ("constant velocity", Some(&s.constant_velocity)), ("cross-entropy", s.ce.as_ref()), ("from scratch", s.scratch.as_ref())];
    for (name, v) in others {
        if let Some(v) = v.filter(|v| ids(v) != ids(&s.with)) {
            anyhow::bail!("demo: the runs with forecasting and {name} were scored on different held-out clips ({:?} vs {:?})", ids(&s.with), ids(v));
        }
    }
    let table = |v: &[ClipScore], f: fn(&ClipScore) -> f64| vec![v.iter().map(f).collect::<Vec<f64>>()];
    let pair = |name: &str, a: (&str, &[ClipScore]), b: (&str, &[ClipScore])| -> Claim {
        let (l2a, l2b) = (table(a.1, |c| c.l2_default), table(b.1, |c| c.l2_default));
        let (ca, cb) = (table(a.1, |c| c.collision_default), table(b.1, |c| c.collision_default));
        check(name, a.0, b.0, (&l2a, &l2b), (&ca, &cb), RESAMPLES)
    };
    Ok(vec![
        pair("forecasting helps planning", ("with forecasting", &s.with), ("forecasting off", &s.without)).sentence(),
        match &s.ce {
            Some(ce) => pair("DFL beats CE", ("DFL", &s.with), ("cross-entropy", ce)).sentence(),
            None => untested("DFL beats CE", "the demo fine-tunes with the Dynamic Focal Loss only."),
        },
        match &s.scratch {
            Some(scratch) => pair("pretraining beats none", ("from pretraining", &s.with), ("from scratch", scratch)).sentence(),
            None => untested("pretraining beats none", "the demo fine-tunes from its pretraining run only."),
        },
        pair("(for reference) PWM beats constant velocity", ("with forecasting", &s.with), ("constant velocity", &s.constant_velocity)).sentence(),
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

    /// Forecasting 0.1 m worse on every scene; constant velocity 0.3 m worse than PWM.
    fn cpu_scores() -> RunScores {
        let base = |k: u64| 0.6 + (k % 5) as f64 * 0.1;
        RunScores { with: scores(|k| base(k) + 0.1), without: scores(base), constant_velocity: scores(|k| base(k) + 0.4), ce: None, scratch: None }
    }

    #[test]
    fn the_report_gives_each_claim_a_verdict_or_says_it_was_not_tested() {
        let s = cpu_scores();
        let lines = claim_lines(&s).unwrap();
        assert_eq!(lines.len(), 4, "{lines:#?}");
        assert!(lines[0].starts_with("**forecasting helps planning: not held**") && lines[0].contains("with forecasting − forecasting off"), "{}", lines[0]);
        assert!(lines[0].contains("0.100 [0.100, 0.100]"), "{}", lines[0]);
        assert!(lines[1].starts_with("**DFL beats CE: not tested in the demo** (see `pwm study`)"), "{}", lines[1]);
        assert!(lines[2].starts_with("**pretraining beats none: not tested in the demo**"), "{}", lines[2]);
        assert!(lines[3].contains("PWM beats constant velocity: held"), "{}", lines[3]);
        // Scores of different clips are not paired.
        let mut other = cpu_scores();
        other.without[3].clip = 99;
        let e = claim_lines(&other).unwrap_err().to_string();
        assert!(e.contains("different held-out clips") && e.contains("forecasting off"), "{e}");
    }

    #[test]
    fn at_gpu_scale_every_claim_gets_a_verdict() {
        // CE 0.2 m worse than the DFL on every scene; from scratch equal on average (±0.3 m).
        let mut s = cpu_scores();
        s.ce = Some(s.with.iter().map(|c| ClipScore { l2_default: c.l2_default + 0.2, ..c.clone() }).collect());
        s.scratch = Some(s.with.iter().map(|c| ClipScore { l2_default: c.l2_default + if c.clip % 2 == 0 { 0.3 } else { -0.3 }, ..c.clone() }).collect());
        let lines = claim_lines(&s).unwrap();
        assert_eq!(lines.len(), 4, "{lines:#?}");
        assert!(lines.iter().all(|l| !l.contains("not tested")), "{lines:#?}");
        assert!(lines[0].starts_with("**forecasting helps planning: not held**"), "{}", lines[0]);
        assert!(lines[1].starts_with("**DFL beats CE: held**") && lines[1].contains("DFL − cross-entropy") && lines[1].contains("-0.200 [-0.200, -0.200]"), "{}", lines[1]);
        assert!(lines[2].starts_with("**pretraining beats none: inconclusive**") && lines[2].contains("from pretraining − from scratch"), "{}", lines[2]);
        assert!(lines[1].contains("30 paired values"), "{}", lines[1]);
        // A side run scored on other clips is refused, naming it.
        s.scratch.as_mut().unwrap()[0].clip = 77;
        let e = claim_lines(&s).unwrap_err().to_string();
        assert!(e.contains("from scratch") && e.contains("different held-out clips"), "{e}");
    }
}
