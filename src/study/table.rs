//! The study's table (Markdown + JSON) and the three claims of the paper checked on it.

use super::grid::{CellSpec, FrameLoss, StudyConfig};
use super::claim::{check, Claim};
use super::stats::{estimate, Estimate};
use crate::planner::attention_share::{AttentionReport, SEGMENTS};
use crate::planner::evaluate::ClipScore;
use crate::world::scenario::{mix_text, Scenario};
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
    /// Where the action queries attend (`study.attention_clips`; absent in older results).
    #[serde(default)]
    pub attention: Option<AttentionReport>,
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
        let cv = [r.constant_velocity.clone()];
        let metrics = METRICS.iter().map(|(name, f)| (name.to_string(), estimate(&cv.iter().map(|s| s.iter().map(f).collect()).collect::<Vec<_>>(), b, 0))).collect();
        out.push(Row { cell: "constant velocity".into(), spec: None, seeds: 1, scenes: r.constant_velocity.len(), metrics });
    }
    out
}

/// Compares two cells on L2 and collision (paired over seeds and scenes).
pub fn compare(cfg: &StudyConfig, results: &[CellResult], claim: &str, better: &CellSpec, worse: &CellSpec) -> Option<Claim> {
    let (a, b) = (better.id(), worse.id());
    let get = |id: &str, m: usize| values(results, id, METRICS[m].1);
    let (l2a, l2b, ca, cb) = (get(&a, 0), get(&b, 0), get(&a, 2), get(&b, 2));
    let c = check(claim, &a, &b, (&l2a, &l2b), (&ca, &cb), cfg.study.bootstrap);
    c.verdict.is_some().then_some(c)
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
    let mut md = String::from("| claim | cells compared | ΔL2 (m) | Δcollision (%) | verdict | on collisions |\n|---|---|---|---|---|---|\n");
    for c in claims {
        let show = |e: &Option<Estimate>| e.map_or("–".into(), |e| e.show(3));
        let verdict = c.verdict.map_or("not measured", |v| v.word());
        let on_collisions = c.collision_verdict.map_or("not measured", |v| v.word());
        let _ = writeln!(md, "| {} | {} − {} | {} | {} | **{verdict}** | {on_collisions} |", c.claim, c.better, c.worse, show(&c.l2_diff), show(&c.collision_diff));
    }
    md.push_str("\nΔ = first cell minus second, paired over the same seeds and scenes; a claim holds when the whole 95 % interval of ΔL2 is below 0, is not held when it is above 0, and is inconclusive when it contains 0; the last column reads Δcollision by the same rule.\n");
    md
}

/// The line that names the held-out split and, for an anticipation split, its scenario mix.
pub fn split_line(dir: &std::path::Path, world: &crate::world::SynthConfig, mix: &[(Scenario, usize)]) -> String {
    let what = if mix.is_empty() { "random traffic".to_string() } else { format!("anticipation scenarios: {}", mix_text(mix)) };
    format!("Held-out split: `{}` (synthetic world seed {}, {} scenes; {what}).\n\n", dir.display(), world.seed, world.scenes)
}

/// L2 (default protocol) of every cell on the scenes of each scenario, with 95 % intervals.
pub fn by_scenario(cfg: &StudyConfig, results: &[CellResult], scenario_of: impl Fn(u64) -> Option<Scenario>) -> String {
    let mut md = String::from("\nL2 (m, ST-P3 avg) by scenario of the held-out split:\n\n| cell |");
    for k in Scenario::ALL {
        let _ = write!(md, " {} |", k.name());
    }
    md.push_str("\n|---|");
    md.push_str(&"---|".repeat(Scenario::ALL.len()));
    md.push('\n');
    for c in cfg.cells() {
        let id = c.id();
        let mut runs: Vec<&CellResult> = results.iter().filter(|r| r.spec.id() == id).collect();
        if runs.is_empty() {
            continue;
        }
        runs.sort_by_key(|r| r.seed);
        let _ = write!(md, "| {id} |");
        for k in Scenario::ALL {
            let table: Vec<Vec<f64>> = runs.iter().map(|r| r.clips.iter().filter(|s| scenario_of(s.clip) == Some(k)).map(|s| s.l2_default).collect()).collect();
            let _ = write!(md, " {} |", estimate(&table, cfg.study.bootstrap, 0).map_or("–".into(), |e| e.show(3)));
        }
        md.push('\n');
    }
    md
}

/// Where each cell's action queries attend (percent of their attention per part of the
/// sequence, over queries, heads, layers, the measured clips and the seeds), planned and
/// teacher-forced; empty when no result has the measurement.
pub fn attention_markdown(cfg: &StudyConfig, results: &[CellResult]) -> String {
    let mut rows = String::new();
    for c in cfg.cells() {
        let id = c.id();
        let reports: Vec<&AttentionReport> = results.iter().filter(|r| r.spec.id() == id).filter_map(|r| r.attention.as_ref()).collect();
        if reports.is_empty() {
            continue;
        }
        let clips: usize = reports.iter().map(|r| r.clips).sum();
        for (reading, pick) in [("planned", (|r: &AttentionReport| r.planned.mean.clone()) as fn(&AttentionReport) -> Vec<f64>), ("teacher-forced", |r| r.teacher_forced.mean.clone())] {
            let _ = write!(rows, "| {id} | {reading} | {clips} |");
            for j in 0..SEGMENTS.len() {
                let v = reports.iter().map(|r| pick(r).get(j).copied().unwrap_or(0.0)).sum::<f64>() / reports.len() as f64;
                let _ = write!(rows, " {:.1} |", 100.0 * v);
            }
            rows.push('\n');
        }
    }
    if rows.is_empty() {
        return rows;
    }
    let mut md = String::from("\nWhere the action queries attend (% of their attention, averaged over queries, heads and layers; *planned*: on the planner's own answer and forecasts, *teacher-forced*: on the recorded ones):\n\n| cell | reading | clips |");
    for name in SEGMENTS {
        let _ = write!(md, " {name} |");
    }
    md.push_str("\n|---|---|---|");
    md.push_str(&"---|".repeat(SEGMENTS.len()));
    md.push('\n');
    md + &rows
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{ScenarioMode, SynthConfig};

    #[test]
    fn the_held_out_split_reports_its_scenario_mix_and_l2_per_scenario() {
        let world = SynthConfig { scenario: ScenarioMode::Anticipation, scenes: 9, seed: 5, ..Default::default() };
        let mix = crate::world::scenario::mix(&world, 0..9);
        let line = split_line(std::path::Path::new("shards/anticipation"), &world, &mix);
        assert!(line.contains("`shards/anticipation`") && line.contains("9 scenes") && line.contains("3 lead vehicle brakes, 3 cut-in, 3 crossing pedestrian"), "{line}");
        assert!(split_line(std::path::Path::new("x"), &SynthConfig::default(), &[]).contains("random traffic"));
        // Scene k has L2 = its scenario's number (0, 1, 2): each column shows exactly it.
        let cfg = StudyConfig::default();
        let clip = |k: u64| ClipScore { clip: k, l2_default: (k % 3) as f64, l2_uniad: 0.0, collision_default: 0.0, collision_uniad: 0.0, forecast_psnr_db: None };
        let clips: Vec<ClipScore> = (0..9).map(clip).collect();
        let results = vec![CellResult { spec: cfg.base(), seed: 0, clips: clips.clone(), constant_velocity: clips, attention: None, seconds: 0.0 }];
        let md = by_scenario(&cfg, &results, |c| Scenario::of_scene(&world, c as usize));
        assert!(md.contains("| lead vehicle brakes | cut-in | crossing pedestrian |"), "{md}");
        let row = format!("| {} | 0.000 [0.000, 0.000] | 1.000 [1.000, 1.000] | 2.000 [2.000, 2.000] |", cfg.base().id());
        assert!(md.contains(&row), "{md}");
    }
}
