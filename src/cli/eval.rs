//! `pwm eval`: the metric report (Markdown + JSON) of a planner.
//!
//! Two forms (docs/ENGINE.md, "Command-line and layout contract"):
//! - `pwm eval --checkpoint DIR [--set k=v]...` evaluates a fine-tuned checkpoint (implemented by
//!   [`crate::planner::eval_checkpoint`]);
//! - `pwm eval --dataset DIR --predictions FILE.json [--protocol NAME] [--out DIR]` scores
//!   trajectories produced elsewhere, as benchmark servers do. FILE.json is a JSON list of
//!   `{"sample_token": "...", "waypoints": [[x, y], ...]}` (or `[x, y, heading]` per waypoint,
//!   NAVSIM style) in the ego frame of that sample (x forward, y left, metres, 0.5 s apart); the
//!   dataset is any nuScenes-layout dataroot, the synthetic export included. Every sample of the
//!   dataset needs a prediction unless `--allow-subset` is given.
//!
//! Bad input is an error naming the file and the entry or field, never a panic.

use crate::data::nuscenes::PlanningConfig;
use crate::eval::{find_nuscenes_version, headings_of, nuscenes_cases, score, EvalCase, EvalConfig, EvalReport};
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

/// Arguments of `pwm eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct EvalArgs {
    /// A fine-tuning run or checkpoint directory to evaluate (the checkpoint form).
    #[arg(long, conflicts_with_all = ["dataset", "predictions"])]
    pub checkpoint: Option<PathBuf>,
    /// Override a value of the checkpoint form: `--set key=value` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// A nuScenes-layout dataroot (the predictions form).
    #[arg(long, requires = "predictions")]
    pub dataset: Option<PathBuf>,
    /// JSON list of `{"sample_token", "waypoints"}` to score against `--dataset`.
    #[arg(long, requires = "dataset")]
    pub predictions: Option<PathBuf>,
    /// Protocol of the headline line: `default` (ST-P3/VAD) or `uniad`; the JSON has both.
    #[arg(long, default_value = "default")]
    pub protocol: String,
    /// Report folder (`metrics.json`, `report.md`); default `<predictions stem>-eval/` next to
    /// the predictions file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// nuScenes version folder (default: the only `v1.0-*` folder of the dataroot).
    #[arg(long)]
    pub version: Option<String>,
    /// Future waypoints per sample (nuScenes 6 = 3 s; 8 = NAVSIM's 4 s).
    #[arg(long, default_value_t = 6)]
    pub waypoints: usize,
    /// Score only the samples the predictions file covers instead of requiring all of them.
    #[arg(long)]
    pub allow_subset: bool,
    /// Keep only samples with every future waypoint (VAD's protocol).
    #[arg(long)]
    pub require_full: bool,
}

/// Largest coordinate (metres) or heading (radians) a predicted waypoint may have.
const MAX_WAYPOINT_M: f64 = 1.0e4;

/// One entry of a predictions file.
#[derive(Debug, Deserialize)]
struct PredictionEntry {
    sample_token: String,
    waypoints: Vec<Vec<f64>>,
}

/// Runs `pwm eval`.
pub fn run(args: &EvalArgs) -> Result<()> {
    if let Some(ckpt) = &args.checkpoint {
        return crate::planner::eval_checkpoint(ckpt, &args.set, args.out.as_deref());
    }
    let (Some(dataset), Some(predictions)) = (&args.dataset, &args.predictions) else {
        bail!("pwm eval needs either --checkpoint DIR or both --dataset DIR and --predictions FILE.json");
    };
    if !args.set.is_empty() {
        bail!("--set applies to the --checkpoint form only");
    }
    let out = match &args.out {
        Some(o) => o.clone(),
        None => default_out(predictions),
    };
    let report = eval_predictions(dataset, predictions, args)?;
    let (json, md) = report.write(&out)?;
    println!("{}", report.headline(&args.protocol)?);
    println!();
    print!("{}", report.markdown());
    println!("\nwrote {} and {}", json.display(), md.display());
    Ok(())
}

fn default_out(predictions: &Path) -> PathBuf {
    let stem = predictions.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "predictions".into());
    predictions.parent().unwrap_or(Path::new(".")).join(format!("{stem}-eval"))
}

/// Reads a predictions file: token → waypoints (x, y, heading), checking each entry.
fn read_predictions(path: &Path) -> Result<Vec<(String, Vec<[f64; 3]>)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read the predictions file {}", path.display()))?;
    let mut de = serde_json::Deserializer::from_str(&text);
    let entries: Vec<PredictionEntry> = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        anyhow::anyhow!(
            "predictions file {}: at `{}`: {} (expected a JSON list of {{\"sample_token\": \"...\", \"waypoints\": [[x, y], ...]}})",
            path.display(),
            e.path(),
            e.inner()
        )
    })?;
    let mut seen = HashSet::new();
    let mut out = Vec::with_capacity(entries.len());
    for (i, e) in entries.into_iter().enumerate() {
        let who = format!("predictions file {}: entry {i} (sample_token {})", path.display(), e.sample_token);
        if !seen.insert(e.sample_token.clone()) {
            bail!("{who}: the sample_token appears twice");
        }
        let dims: HashSet<usize> = e.waypoints.iter().map(Vec::len).collect();
        let traj = match (dims.len(), dims.iter().next()) {
            (0, _) => Vec::new(),
            (1, Some(2)) => headings_of(&e.waypoints.iter().map(|w| [w[0], w[1]]).collect::<Vec<_>>()),
            (1, Some(3)) => e.waypoints.iter().map(|w| [w[0], w[1], w[2]]).collect(),
            _ => bail!("{who}: field `waypoints` must hold [x, y] or [x, y, heading] points, all of one kind; got lengths {dims:?}"),
        };
        if let Some(k) = traj.iter().position(|w| !w.iter().all(|v| v.is_finite())) {
            bail!("{who}: waypoint {} is not finite", k + 1);
        }
        // A finite but absurd waypoint (1e300) would overflow the distances to inf and show as
        // a dash in the table; no planner's 0.5 s waypoint is this far from the ego vehicle.
        if let Some(k) = traj.iter().position(|w| w.iter().any(|v| v.abs() > MAX_WAYPOINT_M)) {
            bail!("{who}: waypoint {} = {:?} lies beyond ±{MAX_WAYPOINT_M} (metres, radians) of the ego frame", k + 1, traj[k]);
        }
        out.push((e.sample_token, traj));
    }
    Ok(out)
}

/// Scores a predictions file against a nuScenes-layout dataroot.
pub fn eval_predictions(dataset: &Path, predictions: &Path, args: &EvalArgs) -> Result<EvalReport> {
    args_protocol_ok(&args.protocol)?;
    let preds = read_predictions(predictions)?;
    let version = match &args.version {
        Some(v) => v.clone(),
        None => find_nuscenes_version(dataset)?,
    };
    let planning = PlanningConfig { future_waypoints: args.waypoints, ..Default::default() };
    let cases = nuscenes_cases(dataset, &version, &planning).with_context(|| format!("reading the dataset {}", dataset.display()))?;
    let by_token: HashMap<&str, usize> = cases.iter().enumerate().map(|(i, c)| (c.token.as_str(), i)).collect();
    let mut picked: Vec<EvalCase> = Vec::with_capacity(preds.len());
    let mut trajs = Vec::with_capacity(preds.len());
    for (i, (token, traj)) in preds.iter().enumerate() {
        let Some(&ci) = by_token.get(token.as_str()) else {
            bail!(
                "predictions file {}: entry {i}: sample_token {token} is not a sample of {} ({version}, {} samples)",
                predictions.display(),
                dataset.display(),
                cases.len()
            );
        };
        if traj.len() != args.waypoints {
            bail!(
                "predictions file {}: entry {i} (sample_token {token}): {} waypoints, expected {} (0.5 s apart; --waypoints sets the count)",
                predictions.display(),
                traj.len(),
                args.waypoints
            );
        }
        picked.push(cases[ci].clone());
        trajs.push(traj.clone());
    }
    if picked.len() < cases.len() && !args.allow_subset {
        let have: HashSet<&str> = preds.iter().map(|(t, _)| t.as_str()).collect();
        let missing: Vec<&str> = cases.iter().map(|c| c.token.as_str()).filter(|t| !have.contains(t)).collect();
        bail!(
            "predictions file {}: {} of the {} samples of {} have no prediction (first: {}); pass --allow-subset to score only those given",
            predictions.display(),
            missing.len(),
            cases.len(),
            dataset.display(),
            missing.iter().take(3).cloned().collect::<Vec<_>>().join(", ")
        );
    }
    let cfg = EvalConfig { require_full: args.require_full, ..Default::default() };
    let method = predictions.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "predictions".into());
    let scores = score(&picked, &trajs, &cfg)?.named(method);
    let mut report = EvalReport::default();
    report.extra.insert("dataset_samples".into(), cases.len() as f64);
    report.extra.insert("scored_samples".into(), scores.samples as f64);
    report.notes.push(format!("dataset {} ({version}); predictions {}", dataset.display(), predictions.display()));
    report.notes.push(format!("headline protocol: {}; both protocols are in metrics.json", args.protocol));
    if args.require_full {
        report.notes.push("only samples with every future waypoint are scored (VAD)".into());
    }
    report.methods.push(scores);
    Ok(report)
}

fn args_protocol_ok(p: &str) -> Result<()> {
    match p {
        "default" | "stp3" | "vad" | "uniad" => Ok(()),
        other => bail!("--protocol {other}: unknown protocol (expected default or uniad)"),
    }
}
