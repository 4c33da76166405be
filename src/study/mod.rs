//! `pwm study CONFIG.toml`: a grid of fine-tuning runs (the paper's ablations) on one set of
//! token shards, every cell evaluated on the same held-out scenes, summarised as a table with
//! 95 % bootstrap intervals over scenes and seeds, the paper's three claims checked, and PNG
//! plots of L2 against the forecast horizon and against the DFL's β.
//!
//! Layout of the output directory:
//! - `pretrain/<level>-seed<k>/`: a pretraining run per level and seed (`<level>.done` once it
//!   finished);
//! - `cells/<cell>/seed<k>/run/`: the fine-tuning run, `cells/<cell>/seed<k>/result.json` its
//!   per-scene scores;
//! - `table.md`, `table.json`, `l2_vs_horizon.png`, `l2_vs_beta.png`.
//!
//! Resuming: a (cell, seed) with a `result.json` is done and is not touched again; one without
//! resumes its run directory where its newest checkpoint stands (the engine's own resume), then
//! is evaluated. So a study killed at any moment continues where it stopped when run again.

pub mod claim;
pub mod grid;
pub mod plot;
pub mod stats;
pub mod table;

use crate::config::Config;
use crate::dist::SingleProcess;
use crate::planner::evaluate::{clip_scores, EvalOptions};
use anyhow::{Context, Result};
use grid::{CellSpec, FrameLoss, StudyConfig};
use std::path::{Path, PathBuf};
use table::CellResult;

/// Colours of the plotted series: PWM cells, constant velocity.
const PWM_COLOR: [u8; 3] = [200, 30, 30];
const CV_COLOR: [u8; 3] = [120, 120, 120];

/// What a finished (or interrupted) invocation did.
#[derive(Debug)]
pub struct StudyOutcome {
    /// (cell, seed) runs trained and evaluated in this invocation.
    pub ran: usize,
    /// Runs found already done (their `result.json`).
    pub reused: usize,
    /// False when `study.stop_after_cells` stopped it early (no table then).
    pub complete: bool,
    pub table: Option<PathBuf>,
}

/// Runs (or resumes) the study of `file` into `out`.
pub fn run(file: &Path, sets: &[String], out: &Path) -> Result<StudyOutcome> {
    let cfg = StudyConfig::load(file, sets)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::io::durable::write_atomic(&out.join("study.toml"), toml::to_string_pretty(&cfg)?.as_bytes())?;
    let s = &cfg.study;
    ensure_shards(&s.shards, &s.tokenize_config, &s.tokenize_set, "study.shards")?;
    if !s.eval_shards.as_os_str().is_empty() {
        ensure_shards(&s.eval_shards, &s.eval_tokenize_config, &held_out_tokenize_sets(&s.shards, &s.eval_tokenize_set), "study.eval_shards")?;
    }
    let cells = cfg.cells();
    check_cells(&cfg, &cells, out)?;
    let (mut ran, mut reused, mut results) = (0, 0, Vec::new());
    for cell in &cells {
        for seed in 0..cfg.study.seeds {
            let dir = out.join("cells").join(cell.id()).join(format!("seed{seed}"));
            let result_path = dir.join("result.json");
            if result_path.is_file() {
                let r: CellResult = serde_json::from_slice(&std::fs::read(&result_path)?).with_context(|| format!("{}: not a study result", result_path.display()))?;
                results.push(r);
                reused += 1;
                continue;
            }
            if cfg.study.stop_after_cells > 0 && ran >= cfg.study.stop_after_cells {
                println!("study: stopping after {ran} cell run(s) (study.stop_after_cells); run again to continue");
                return Ok(StudyOutcome { ran, reused, complete: false, table: None });
            }
            let r = run_cell(&cfg, cell, seed, out, &dir)?;
            crate::io::durable::write_atomic(&result_path, &serde_json::to_vec_pretty(&r)?)?;
            results.push(r);
            ran += 1;
        }
    }
    let table = write_outputs(&cfg, &results, out)?;
    Ok(StudyOutcome { ran, reused, complete: true, table: Some(table) })
}

/// The overrides that tokenise a held-out split for models trained on `train_shards`: `sets`,
/// plus the training shards' text tokenizer unless `sets` name one. The split must share the
/// training shards' text ids (the synthetic world's word-level tokenizer is fitted to the
/// captions it tokenises, and another split's captions may lack a word).
pub fn held_out_tokenize_sets(train_shards: &Path, sets: &[String]) -> Vec<String> {
    let mut out = sets.to_vec();
    if !out.iter().any(|kv| kv.trim_start().starts_with("data.text_tokenizer")) {
        out.push(format!("data.text_tokenizer={}", train_shards.join(crate::file_names::TEXT_TOKENIZER).display()));
    }
    out
}

/// Tokenises the world into `shards` (the study key `key`) when they are missing and a tokenize
/// config is given.
fn ensure_shards(shards: &Path, tokenize_config: &str, tokenize_set: &[String], key: &str) -> Result<()> {
    if crate::data::shards::ShardDataset::open(shards, false).is_ok() {
        return Ok(());
    }
    if tokenize_config.is_empty() {
        let cfg_key = key.replace("shards", "tokenize_config");
        anyhow::bail!("{key} = {}: no token shards there, and no {cfg_key} to make them", shards.display());
    }
    let mut sets = tokenize_set.to_vec();
    sets.push(format!("data.out={}", shards.display()));
    println!("study: tokenize -> {}", shards.display());
    crate::tokenize::run(&Config::load(Path::new(tokenize_config), &sets)?)?;
    Ok(())
}

/// The pretraining run of `level` and `seed` (trained unless done); None for `none`.
fn pretraining(cfg: &StudyConfig, level: &str, seed: u64, out: &Path) -> Result<Option<PathBuf>> {
    let Some(&steps) = cfg.study.pretrain_steps.get(level).filter(|_| level != "none") else { return Ok(None) };
    let dir = out.join("pretrain").join(format!("{level}-seed{seed}"));
    let done = out.join("pretrain").join(format!("{level}-seed{seed}.done"));
    if !done.is_file() {
        let mut sets = cfg.study.pretrain_set.clone();
        sets.extend([format!("data.shards={}", cfg.study.shards.display()), format!("train.steps={steps}"), format!("run.seed={seed}"), format!("run.name=study-pretrain-{level}-seed{seed}"), format!("run.device={}", cfg.study.device)]);
        println!("study: pretrain {level} (seed {seed}, {steps} steps) -> {}", dir.display());
        // A run cut short by SIGTERM stops the study here, before its `.done` marker.
        crate::schedule::train_stage(Config::load(&cfg.study.pretrain_config, &sets)?, &dir, &SingleProcess, "pwm study")?;
        crate::io::durable::write_atomic(&done, b"done\n")?;
    }
    Ok(Some(dir))
}

/// Checks every cell's fine-tuning config against the shards (sequence lengths, keys, data)
/// before any is trained, so a bad cell of a long grid fails in the first second, not hours in.
fn check_cells(cfg: &StudyConfig, cells: &[CellSpec], out: &Path) -> Result<()> {
    for cell in cells {
        let init = (cell.pretrain != "none" && cfg.study.pretrain_steps.contains_key(&cell.pretrain)).then(|| out.join("pretrain").join(format!("{}-seed0", cell.pretrain)));
        let mut ft = finetune_config(cfg, cell, 0, init.as_deref())?;
        crate::schedule::finetune::FinetuneTask::check(&mut ft).with_context(|| format!("study cell {}", cell.id()))?;
    }
    Ok(())
}

/// The fine-tuning config of one (cell, seed), starting from the pretraining run `init`.
fn finetune_config(cfg: &StudyConfig, cell: &CellSpec, seed: u64, init: Option<&Path>) -> Result<Config> {
    let s = &cfg.study;
    let mut sets = s.finetune_set.clone();
    sets.extend([
        format!("data.shards={}", s.shards.display()),
        format!("checkpoint.init_from={}", init.map(|p| p.display().to_string()).unwrap_or_default()),
        format!("train.steps={}", s.finetune_steps),
        format!("data.eval_clips={}", s.eval_clips),
        format!("run.seed={seed}"),
        format!("run.name=study-{}-seed{seed}", cell.id()),
        format!("run.device={}", s.device),
    ]);
    sets.extend(cell.finetune_sets());
    Config::load(&s.finetune_config, &sets)
}

/// Trains (or resumes) and evaluates one (cell, seed).
fn run_cell(cfg: &StudyConfig, cell: &CellSpec, seed: u64, out: &Path, dir: &Path) -> Result<CellResult> {
    let t0 = std::time::Instant::now();
    let init = pretraining(cfg, &cell.pretrain, seed, out)?;
    let s = &cfg.study;
    let run_dir = dir.join("run");
    println!("study: cell {} seed {seed} -> {}", cell.id(), run_dir.display());
    // A run cut short by SIGTERM stops the study here, before the cell is evaluated.
    crate::schedule::train_stage(finetune_config(cfg, cell, seed, init.as_deref())?, &run_dir, &SingleProcess, "pwm study")?;
    let opts = EvalOptions { pictures: 0, mlp_scenes: 0, shards: s.eval_shards.display().to_string(), device: s.device, batch_size: s.eval_batch_size, attention_clips: s.attention_clips, ..Default::default() };
    let scores = clip_scores(&run_dir, &opts)?;
    Ok(CellResult { spec: cell.clone(), seed, clips: scores.ours, constant_velocity: scores.constant_velocity, attention: scores.attention, seconds: t0.elapsed().as_secs_f64() })
}

/// The synthetic world of the held-out shards in `dir` (None for an empty path); `key` names
/// the setting that gave `dir` in errors.
pub fn held_out_world(dir: &Path, key: &str) -> Result<Option<crate::world::SynthConfig>> {
    if dir.as_os_str().is_empty() {
        return Ok(None);
    }
    let ds = crate::data::shards::ShardDataset::open(dir, false).with_context(|| format!("{key} = {}", dir.display()))?;
    let world = serde_json::from_value(ds.index.meta["synth"].clone()).map_err(|e| anyhow::anyhow!("{key} = {}: the shard meta has no usable `synth` config ({e}): expected shards of the synthetic world", dir.display()))?;
    Ok(Some(world))
}

/// The "Held-out split: …" line of the scored scenes `clips` of the split `dir` of `world`,
/// with their scenario mix.
pub fn split_summary(dir: &Path, world: &crate::world::SynthConfig, clips: &[u64]) -> String {
    let mix = crate::world::scenario::mix(world, clips.iter().map(|&c| c as usize));
    table::split_line(dir, world, &mix)
}

/// Writes the table, the claims and the plots; returns the Markdown table's path.
fn write_outputs(cfg: &StudyConfig, results: &[CellResult], out: &Path) -> Result<PathBuf> {
    let rows = table::rows(cfg, results);
    let claims = table::claims(cfg, results);
    let scenes = results.first().map_or(0, |r| r.clips.len());
    let mut md = format!("# pwm study\n\n{} cell(s) × {} seed(s), each evaluated on the same {scenes} held-out scenes.\n\n", cfg.cells().len(), cfg.study.seeds);
    let split = held_out_world(&cfg.study.eval_shards, "study.eval_shards")?;
    if let Some(world) = &split {
        let ids: Vec<u64> = results.first().map(|r| r.clips.iter().map(|c| c.clip).collect()).unwrap_or_default();
        md.push_str(&split_summary(&cfg.study.eval_shards, world, &ids));
    }
    md.push_str(&table::markdown(&rows, &claims));
    if let Some(world) = split.filter(|w| w.scenario == crate::world::ScenarioMode::Anticipation) {
        md.push_str(&table::by_scenario(cfg, results, |clip| crate::world::scenario::Scenario::of_scene(&world, clip as usize)));
    }
    md.push_str(&table::attention_markdown(cfg, results));
    let base = cfg.base();
    let l2 = |c: &CellSpec| rows.iter().find(|r| r.cell == c.id()).and_then(|r| r.metrics[0].1);
    let cv = rows.iter().find(|r| r.spec.is_none()).and_then(|r| r.metrics[0].1);
    for (name, title, points) in [
        ("l2_vs_horizon.png", "L2 (m, ST-P3 avg) against the forecast horizon (frames)", cfg.grid.horizon.iter().map(|&h| (h as f64, CellSpec { horizon: h, ..base.clone() })).collect::<Vec<_>>()),
        ("l2_vs_beta.png", "L2 (m, ST-P3 avg) against the DFL's β", cfg.grid.beta.iter().map(|&b| (b, CellSpec { beta: b, frame_loss: FrameLoss::Dfl, ..base.clone() })).collect()),
    ] {
        let mut pts: Vec<(f64, f64, f64, f64)> = points.iter().filter_map(|(x, c)| l2(c).map(|e| (*x, e.mean, e.lo, e.hi))).collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut series = vec![plot::Series { points: pts.clone(), color: PWM_COLOR }];
        if let (Some(e), Some(first), Some(last)) = (cv, pts.first(), pts.last()) {
            series.push(plot::Series { points: vec![(first.0, e.mean, e.lo, e.hi), (last.0, e.mean, e.lo, e.hi)], color: CV_COLOR });
        }
        plot::save(&out.join(name), &series)?;
        md.push_str(&format!("\n{title} (red: PWM, grey: constant velocity; bars: 95 % intervals):\n\n![{name}]({name})\n"));
    }
    let json = serde_json::json!({ "rows": rows, "claims": claims, "seeds": cfg.study.seeds, "scenes": scenes });
    crate::io::durable::write_atomic(&out.join("table.json"), &serde_json::to_vec_pretty(&json)?)?;
    let path = out.join("table.md");
    crate::io::durable::write_atomic(&path, md.as_bytes())?;
    Ok(path)
}
