//! `pwm plan --checkpoint DIR [--set plan.key=value]...`: plans held-out clips with a fine-tuned
//! checkpoint through the KV-cached inference loop and writes, per clip, the waypoints, the
//! answer text and the forecast codes (`plan.json`), a forecast strip (ground truth above the
//! forecast) and a BEV plot of the predicted (red) and ground-truth (green) trajectories with
//! the other objects' boxes (constant velocity in grey).

use crate::config::{command_options, DeviceSetting};
use crate::eval::constant_velocity;
use crate::runtime::resolve_device;
use crate::planner::evaluate::{cases_of, output_dir, plan_clips, world_of, write_pictures};
use crate::planner::LoadedPlanner;
use crate::tokenize::painter::FramePainter;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `--set plan.*` options.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct PlanOptions {
    /// Held-out clips to plan (the first ones of `data.eval_clips`).
    clips: usize,
    device: DeviceSetting,
    /// Output directory (default `<run dir>/plan`).
    out: String,
    /// Token shards to plan on instead of the run's `data.shards`.
    shards: String,
    bev: crate::eval::BevConfig,
    /// Clips planned at once (1 = the batch-1 loop with CUDA graphs).
    batch_size: usize,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self { clips: 2, device: DeviceSetting::Cpu, out: String::new(), shards: String::new(), bev: Default::default(), batch_size: 1 }
    }
}

pub fn run(checkpoint: &Path, sets: &[String]) -> Result<()> {
    let opts: PlanOptions = command_options("plan", "pwm plan", sets)?;
    let shards = (!opts.shards.is_empty()).then(|| Path::new(&opts.shards));
    let p = LoadedPlanner::load(checkpoint, resolve_device(opts.device, 0)?, shards)?;
    let world = world_of(&p)?;
    let dir = output_dir(&p, &opts.out, "plan")?;
    let planned = plan_clips(&p, opts.clips.max(1), opts.batch_size)?;
    let cases = cases_of(&p, world.as_ref(), &planned, p.builder.data.waypoints, false)?;
    let cv: Vec<_> = cases.iter().map(|c| constant_velocity(c, true)).collect();
    let painter = FramePainter::from_meta(&p.dataset.index.meta)?;
    let pictures = write_pictures(&p, &painter, &planned, &cases, &cv, &opts.bev, &dir)?;
    let mut rows = Vec::new();
    for ((c, case), (bev, strip)) in planned.iter().zip(&cases).zip(&pictures) {
        let answer = p.text.decode(&c.output.answer).unwrap_or_default();
        rows.push(serde_json::json!({
            "clip": c.clip, "sample_token": case.token, "current_frame": c.current,
            "waypoints": c.output.waypoints, "ground_truth": case.gt, "answer": answer,
            "forecast": c.output.frames, "forward_calls": c.output.forward_calls,
            "latency_ms": 1e3 * c.seconds, "bev_png": bev, "forecast_png": strip,
        }));
        println!("clip {}: {} waypoints in {:.1} ms ({} forward calls); answer: {answer:?}", c.clip, c.waypoints.len(), 1e3 * c.seconds, c.output.forward_calls);
    }
    let json = dir.join(crate::file_names::PLANS);
    crate::io::durable::write_atomic(&json, &serde_json::to_vec_pretty(&rows)?)?;
    println!("plans, BEV plots and forecast strips in {}", dir.display());
    Ok(())
}
