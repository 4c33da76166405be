//! The study's table (Markdown + JSON) and the three claims of the paper checked on it.

use super::grid::{CellSpec, FrameLoss, StudyConfig};
use super::stats::{difference, estimate, Estimate};
use crate::planner::evaluate::ClipScore;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

/// What one (cell, seed) run measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CellResult {
    pub spec: CellSpec,
    pub seed: u64,
    pub clips: Vec<ClipScore>,
    /// Constant velocity on the same clips (the same for every cell).
    pub constant_velocity: Vec<ClipScore>,
    pub seconds: f64,
}

/// The metrics of the table, with a clip's value of each.
pub const METRICS: [(&str, fn(&ClipScore) -> f64); 5] = [
    ("l2_default_m", |c| c.l2_default),
    ("l2_uniad_m", |c| c.l2_uniad),
    ("collision_default_pct", |c| c.collision_default),
    ("collision_uniad_pct", |c| c.collision_uniad),
    ("forecast_psnr_db", |c| c.forecast_psnr_db.unwrap_or(f64::NAN)),
];

/// One row: a cell and each metric's estimate.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    pub cell: String,
    pub spec: Option<CellSpec>,
    pub seeds: usize,
    pub scenes: usize,
    pub metrics: Vec<(String, Option<Estimate>)>,
}

/// A claim of the paper and whether this study supports it (L2, default protocol).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Claim {
    pub claim: String,
    pub better: String,
    pub worse: String,
    /// L2 and collision of `better` minus `worse` (negative = the claim's direction).
    pub l2_diff: Option<Estimate>,
    pub collision_diff: Option<Estimate>,
    /// `held`, `reversed` or `not resolved` (the L2 interval contains 0).
    pub verdict: String,
}

/// Seeds × scenes table of `metric` for `cell`'s runs.
fn values(results: &[CellResult], cell: &str, metric: fn(&ClipScore) -> f64) -> Vec<Vec<f64>> {
    let mut runs: Vec<&CellResult> = results.iter().filter(|r| r.spec.id() == cell).collect();
    runs.sort_by_key(|r| r.seed);
    runs.iter().map(|r| r.clips.iter().map(metric).collect()).collect()
}

/// The rows of every cell that has results, and constant velocity last.
pub fn rows(cfg: &StudyConfig, results: &[CellResult]) -> Vec<Row> {
    let b = cfg.study.bootstrap;
    let mut out: Vec<Row> = cfg
        .cells()
        .into_iter()
        .filter(|c| results.iter().any(|r| r.spec.id() == c.id()))
        .map(|c| {
            let id = c.id();
            let first = values(results, &id, METRICS[0].1);
            let metrics = METRICS.iter().map(|(name, f)| (name.to_string(), estimate(&values(results, &id, *f), b, 0))).collect();
            Row { cell: id, spec: Some(c), seeds: first.len(), scenes: first.first().map_or(0, Vec::len), metrics }
        })
        .collect();
    if let Some(r) = results.first() {
        let cv = vec![r.constant_velocity.clone()];
        let metrics = METRICS.iter().map(|(name, f)| (name.to_string(), estimate(&cv.iter().map(|s| s.iter().map(f).collect()).collect::<Vec<_>>(), b, 0))).collect();
        out.push(Row { cell: "constant velocity".into(), spec: None, seeds: 1, scenes: r.constant_velocity.len(), metrics });
    }
    out
}

/// Compares two cells on L2 and collision (paired over seeds and scenes).
pub fn compare(cfg: &StudyConfig, results: &[CellResult], claim: &str, better: &CellSpec, worse: &CellSpec) -> Option<Claim> {
    let (a, b) = (better.id(), worse.id());
    let get = |id: &str, m: usize| values(results, id, METRICS[m].1);
    let l2 = difference(&get(&a, 0), &get(&b, 0), cfg.study.bootstrap, 1);
    let col = difference(&get(&a, 2), &get(&b, 2), cfg.study.bootstrap, 1);
    let l2 = l2?;
    let verdict = if l2.hi < 0.0 { "held" } else if l2.lo > 0.0 { "reversed" } else { "not resolved" };
    Some(Claim { claim: claim.into(), better: a, worse: b, l2_diff: Some(l2), collision_diff: col, verdict: verdict.into() })
}

/// The paper's three claims, each where the grid has both cells: forecasting (the base horizon,
/// or the longest, against 0), DFL against CE, pretraining (the longest level against `none`).
pub fn claims(cfg: &StudyConfig, results: &[CellResult]) -> Vec<Claim> {
    let base = cfg.base();
    let g = &cfg.grid;
    let mut out = Vec::new();
    let fore = if base.horizon > 0 { base.horizon } else { g.horizon.iter().copied().max().unwrap_or(0) };
    let with = CellSpec { horizon: fore, ..base.clone() };
    out.extend(compare(cfg, results, "forecasting helps", &with, &CellSpec { horizon: 0, ..base.clone() }));
    out.extend(compare(cfg, results, "DFL beats CE", &CellSpec { frame_loss: FrameLoss::Dfl, ..base.clone() }, &CellSpec { frame_loss: FrameLoss::Ce, ..base.clone() }));
    let longest = g.pretrain.iter().filter(|l| l.as_str() != "none").max_by_key(|l| cfg.study.pretrain_steps.get(*l).copied().unwrap_or(0));
    if let Some(l) = longest {
        out.extend(compare(cfg, results, "pretraining helps", &CellSpec { pretrain: l.clone(), ..base.clone() }, &CellSpec { pretrain: "none".into(), ..base }));
    }
    out
}

/// The Markdown of the table and the claims.
pub fn markdown(rows: &[Row], claims: &[Claim]) -> String {
    let mut md = String::from("| cell | seeds × scenes | ");
    md.push_str(&METRICS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(" | "));
    md.push_str(" |\n|---|---|");
    md.push_str(&"---|".repeat(METRICS.len()));
    md.push('\n');
    for r in rows {
        let _ = write!(md, "| {} | {} × {} |", r.cell, r.seeds, r.scenes);
        for (_, e) in &r.metrics {
            let _ = write!(md, " {} |", e.map_or("–".into(), |e| e.show(3)));
        }
        md.push('\n');
    }
    md.push_str("\nMean [95 % bootstrap interval over seeds and scenes]. L2 in m, collision in %, both averaged over 1/2/3 s; `default` = ST-P3/VAD, `uniad` = UniAD protocol (docs/METRICS.md).\n\n");
    md.push_str(&claims_markdown(claims));
    md
}

/// One line per claim.
pub fn claims_markdown(claims: &[Claim]) -> String {
    let mut md = String::from("| claim | cells compared | ΔL2 (m) | Δcollision (%) | verdict |\n|---|---|---|---|---|\n");
    for c in claims {
        let show = |e: &Option<Estimate>| e.map_or("–".into(), |e| e.show(3));
        let _ = writeln!(md, "| {} | {} − {} | {} | {} | **{}** |", c.claim, c.better, c.worse, show(&c.l2_diff), show(&c.collision_diff), c.verdict);
    }
    md.push_str("\nΔ = first cell minus second, paired over the same seeds and scenes; a claim holds when the whole 95 % interval of ΔL2 is below 0.\n");
    md
}
