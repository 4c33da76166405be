//! Where step records go: `metrics.jsonl` and TensorBoard (the run's log of training values),
//! and the MFU peak table.

use super::tensorboard::EventWriter;
use crate::file_names::{EVAL_LOG, METRICS_LOG, TENSORBOARD_DIR};
use anyhow::{Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;

/// Dense bf16 peak TFLOP/s per GPU, matched by substring of the device name (docs/ENGINE.md).
/// The one place this fact lives.
const PEAK_TFLOPS_BF16: &[(&str, f64)] = &[("H200", 989.0), ("H100", 989.0), ("A800", 312.0), ("A100", 312.0)];

/// Peak bf16 TFLOP/s of the named device, if it is in the table.
pub fn peak_tflops(device_name: &str) -> Option<f64> {
    PEAK_TFLOPS_BF16.iter().find(|(k, _)| device_name.contains(k)).map(|(_, v)| *v)
}

/// One logged step (global values, already reduced over ranks).
#[derive(Debug, Clone, Serialize, Default)]
pub struct StepRecord {
    pub step: u64,
    pub loss: f64,
    /// Loss per task (`video`, `caption`, `text`, `traj`, …).
    pub losses: BTreeMap<String, f64>,
    pub grad_norm: f64,
    pub lr: f64,
    pub tokens_per_s: f64,
    pub samples_per_s: f64,
    pub step_time_s: f64,
    pub data_wait_s: f64,
    pub peak_mem_gib: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mfu: Option<f64>,
    pub tokens_seen: u64,
    pub samples_seen: u64,
    pub skipped_steps: u64,
    /// Extra schedule metrics (accuracy, PSNR, …).
    pub extra: BTreeMap<String, f64>,
}

/// Rewrites a JSON-lines file (atomically) without the records whose `step` is after `step`
/// and without lines that do not parse; leaves it alone when there is nothing to drop.
/// Keeps the records of `path` up to `step` (and drops a torn last line); returns how many went.
fn keep_records_through(path: &Path, step: u64) -> Result<usize> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(0) };
    let keep = |line: &&str| serde_json::from_str::<serde_json::Value>(line).ok().and_then(|v| v["step"].as_u64()).is_some_and(|s| s <= step);
    let kept: Vec<&str> = text.lines().filter(keep).collect();
    let dropped = text.lines().count() - kept.len();
    if dropped == 0 && (text.is_empty() || text.ends_with('\n')) {
        return Ok(0);
    }
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    crate::io::durable::write_atomic(path, out.as_bytes())?;
    Ok(dropped.max(1))
}

/// Where step records go: `metrics.jsonl` always, TensorBoard when enabled.
pub struct MetricsSink {
    jsonl: File,
    eval_jsonl: File,
    tb: Option<EventWriter>,
}

impl MetricsSink {
    /// Opens the sinks of a run that starts (fresh or resumed) after step `start_step` (0 for a
    /// fresh start). Records of later steps, written by an earlier process that went further
    /// before it died or was rewound, are dropped first (as is a line torn by a crash or a full
    /// disk), so replayed steps are not logged twice. That includes a fresh start over a run
    /// that was killed before its first checkpoint: it trains those steps again. TensorBoard gets
    /// a purge marker to the same effect whenever there can be something to purge.
    pub fn open(run_dir: &Path, tensorboard: bool, start_step: u64) -> Result<Self> {
        let mut dropped = 0;
        for name in [METRICS_LOG, EVAL_LOG] {
            dropped += keep_records_through(&run_dir.join(name), start_step)?;
        }
        let path = run_dir.join(METRICS_LOG);
        let jsonl = OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        let epath = run_dir.join(EVAL_LOG);
        let eval_jsonl = OpenOptions::new().create(true).append(true).open(&epath).with_context(|| format!("cannot open {}", epath.display()))?;
        let tb = match tensorboard {
            true => {
                let mut w = EventWriter::create(&run_dir.join(TENSORBOARD_DIR))?;
                if start_step > 0 || dropped > 0 {
                    w.purge_from(start_step + 1)?;
                }
                Some(w)
            }
            false => None,
        };
        Ok(Self { jsonl, eval_jsonl, tb })
    }

    pub fn record(&mut self, r: &StepRecord) -> Result<()> {
        let mut line = serde_json::to_string(r)?;
        line.push('\n');
        self.jsonl.write_all(line.as_bytes()).context("cannot append to metrics.jsonl")?;
        if let Some(tb) = &mut self.tb {
            tb.scalar("train/loss", r.step, r.loss)?;
            for (k, v) in &r.losses {
                tb.scalar(&format!("train/loss_{k}"), r.step, *v)?;
            }
            tb.scalar("train/grad_norm", r.step, r.grad_norm)?;
            tb.scalar("train/lr", r.step, r.lr)?;
            tb.scalar("perf/tokens_per_s", r.step, r.tokens_per_s)?;
            tb.scalar("perf/samples_per_s", r.step, r.samples_per_s)?;
            tb.scalar("perf/step_time_s", r.step, r.step_time_s)?;
            tb.scalar("perf/data_wait_s", r.step, r.data_wait_s)?;
            tb.scalar("perf/peak_mem_gib", r.step, r.peak_mem_gib)?;
            if let Some(m) = r.mfu {
                tb.scalar("perf/mfu", r.step, m)?;
            }
            for (k, v) in &r.extra {
                tb.scalar(&format!("eval/{k}"), r.step, *v)?;
            }
            tb.flush()?;
        }
        Ok(())
    }

    /// An evaluation's metrics, one JSON line in `eval.jsonl`.
    pub fn record_eval(&mut self, step: u64, metrics: &BTreeMap<String, f64>) -> Result<()> {
        let mut line = serde_json::to_string(&serde_json::json!({ "step": step, "metrics": metrics }))?;
        line.push('\n');
        self.eval_jsonl.write_all(line.as_bytes()).context("cannot append to eval.jsonl")
    }

    /// Scalar outside the step record (evaluation results).
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<()> {
        if let Some(tb) = &mut self.tb {
            tb.scalar(tag, step, value)?;
            tb.flush()?;
        }
        Ok(())
    }

    /// An RGB image to TensorBoard (no-op without it).
    pub fn image(&mut self, tag: &str, step: u64, img: &image::RgbImage) -> Result<()> {
        if let Some(tb) = &mut self.tb {
            tb.image_rgb(tag, step, img.width(), img.height(), img.as_raw())?;
            tb.flush()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn peak_table_matches_by_name() {
        assert_eq!(super::peak_tflops("NVIDIA H100 80GB HBM3"), Some(989.0));
        assert_eq!(super::peak_tflops("NVIDIA A800-SXM4-80GB"), Some(312.0));
        assert_eq!(super::peak_tflops("cpu"), None);
    }

    #[test]
    fn records_after_the_start_step_are_dropped_on_every_start() {
        let d = tempfile::tempdir().unwrap();
        let log = d.path().join(super::METRICS_LOG);
        let lines = |n: u64| (1..=n).map(|s| format!("{{\"step\":{s}}}\n")).collect::<String>();
        // Resumed from step 2: step 3 was logged by the process that died, and is replayed.
        std::fs::write(&log, lines(3)).unwrap();
        drop(super::MetricsSink::open(d.path(), false, 2).unwrap());
        assert_eq!(std::fs::read_to_string(&log).unwrap(), lines(2));
        // A fresh start over a run killed before its first checkpoint trains every step again.
        drop(super::MetricsSink::open(d.path(), false, 0).unwrap());
        assert_eq!(std::fs::read_to_string(&log).unwrap(), "");
    }
}
