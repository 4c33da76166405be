//! Every shipped config parses, and the sections its schedule owns type-check: tiny and paper
//! configs share one schema.

use pwm::config::Config;
use std::path::Path;

#[test]
fn shipped_configs_parse_and_their_sections_type_check() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut checked = 0;
    for sub in ["debug", "paper", "study"] {
        for entry in std::fs::read_dir(root.join(sub)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                continue;
            }
            let cfg = Config::load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            let r: anyhow::Result<()> = (|| {
                match (cfg.run.schedule.as_str(), name.as_str()) {
                    (_, n) if n == "tokenize.toml" || n.starts_with("tokenize_") => drop(cfg.section::<pwm::tokenize::TokenizeConfig>("data")?),
                    ("engine", _) => drop(cfg.section::<pwm::schedule::test_lm::TestLmConfig>("model")?),
                    ("tokenizer", _) => {
                        let t: pwm::image_tokenizer::TokenizerConfig = cfg.section("tokenizer")?;
                        t.validate()?;
                        cfg.section::<pwm::schedule::tokenizer::TokenizerData>("data")?;
                        cfg.section::<pwm::schedule::tokenizer::TokenizerSchedule>("schedule")?;
                    }
                    ("pretrain", _) => {
                        cfg.section::<pwm::model::PhiConfig>("model")?;
                        cfg.section::<pwm::schedule::pretrain::PretrainData>("data")?;
                        cfg.section::<pwm::schedule::pretrain::PretrainSchedule>("schedule")?;
                    }
                    ("finetune", _) => {
                        let mut m: pwm::model::PhiConfig = cfg.section("model")?;
                        m.vocab_size = m.vocab_size.max(1); // 0 = the shards' vocabulary
                        m.validate()?;
                        let d: pwm::schedule::finetune::FinetuneData = cfg.section("data")?;
                        let s: pwm::schedule::finetune::FinetuneSchedule = cfg.section("schedule")?;
                        // The clip lengths the configs are written for: 20 (debug), 60 (paper:
                        // NAVSIM's 19 + 1 + 40 frames).
                        let frames = if sub == "debug" { 20 } else { 60 };
                        d.validate(&name, frames, 8)?;
                        anyhow::ensure!(d.waypoints == if d.style == pwm::planner::config::PlanningStyle::Navsim { 8 } else { 6 });
                        anyhow::ensure!(s.weight_traj == 1.0 && s.weight_video == 0.3);
                    }
                    (other, _) => anyhow::bail!("unknown schedule {other}"),
                }
                Ok(())
            })();
            r.unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            checked += 1;
        }
    }
    assert!(checked >= 15, "only {checked} configs found");
    // The study grid parses, and its held-out split is the anticipation world.
    let grid = pwm::study::grid::StudyConfig::load(&root.join("study/grids/cpu.toml"), &[]).unwrap();
    assert!(grid.cells().len() >= 8);
    let held_out = Config::load(&root.join(&grid.study.eval_tokenize_config["configs/".len()..]), &[]).unwrap();
    let data: pwm::tokenize::TokenizeConfig = held_out.section("data").unwrap();
    assert_eq!(data.synth.scenario, pwm::world::ScenarioMode::Anticipation);
    // The smallest grid (the three claims) is a subset of the CPU grid with the same settings,
    // so that one output folder serves both (a cell is found again by its id alone).
    let claims = pwm::study::grid::StudyConfig::load(&root.join("study/grids/cpu-claims.toml"), &[]).unwrap();
    let (a, b) = (&claims.study, &grid.study);
    assert_eq!((&a.shards, &a.eval_shards, &a.pretrain_config, &a.pretrain_set), (&b.shards, &b.eval_shards, &b.pretrain_config, &b.pretrain_set));
    assert_eq!((&a.finetune_config, &a.finetune_set, a.finetune_steps, a.eval_clips), (&b.finetune_config, &b.finetune_set, b.finetune_steps, b.eval_clips));
    assert_eq!(a.pretrain_steps.get("full"), b.pretrain_steps.get("full"));
    let ids = |g: &pwm::study::grid::StudyConfig| g.cells().iter().map(|c| c.id()).collect::<Vec<_>>();
    let all = ids(&grid);
    assert_eq!(claims.cells().len(), 4);
    assert!(ids(&claims).iter().all(|id| all.contains(id)), "{:?} not all in {all:?}", ids(&claims));
}

/// The paper's headline rows (docs/PAPER-READINGS.md): nuScenes without and with ego status
/// (the action text task), NAVSIM with it; 11 / 10 forecast frames after the seed frame, over
/// the paper's horizon; global batch 8 / 14; 16 / 20 epochs; the DFL of Eq. 3.
#[test]
fn paper_finetune_configs_are_the_papers_headline_rows() {
    use pwm::loss::DflNormalization;
    use pwm::planner::config::TextTask;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/paper");
    // (file, ego status, text task, forecast frames, fps, horizon s, global batch, epochs)
    let rows = [
        ("finetune_nuscenes.toml", false, TextTask::Action, 11, 12, 2.75, 8, 16.0),
        ("finetune_nuscenes_ego.toml", true, TextTask::Action, 11, 12, 2.75, 8, 16.0),
        ("finetune_navsim.toml", true, TextTask::None, 10, 10, 4.0, 14, 20.0),
        ("finetune_navsim_no_ego.toml", false, TextTask::None, 10, 10, 4.0, 14, 20.0),
    ];
    for (file, ego, text, frames, fps, horizon, global, epochs) in rows {
        let cfg = Config::load(&dir.join(file), &[]).unwrap();
        let d: pwm::schedule::finetune::FinetuneData = cfg.section("data").unwrap();
        let s: pwm::schedule::finetune::FinetuneSchedule = cfg.section("schedule").unwrap();
        assert_eq!((s.ego_status, s.text_task, d.future_frames), (ego, text, frames), "{file}");
        assert!((d.forecast_horizon_s(fps) - horizon).abs() < 1e-9, "{file}: horizon {}", d.forecast_horizon_s(fps));
        // The block holds the seed frame and the forecast frames; the last waypoint is 0.5 s × M away.
        assert_eq!(d.future_offsets().len(), frames + 1, "{file}");
        assert!(d.forecast_horizon_s(fps) <= 0.5 * d.waypoints as f64 + 1e-9, "{file}: forecasts past the planning horizon");
        assert_eq!((cfg.train.global_batch, cfg.train.epochs), (global, epochs), "{file}");
        let mut t = cfg.train.clone();
        t.resolve_global_batch(file, 2).unwrap();
        assert_eq!(t.samples_per_step(2), global, "{file}: global over 2 GPUs");
        assert_eq!(s.frame_loss().normalization, DflNormalization::PerFrame, "{file}: Eq. 3");
    }
    let p = Config::load(&dir.join("pretrain.toml"), &[]).unwrap();
    let ps: pwm::schedule::pretrain::PretrainSchedule = p.section("schedule").unwrap();
    assert_eq!(ps.dfl.normalization, DflNormalization::PerFrame);
}

#[test]
fn paper_pretrain_config_is_the_paper_model() {
    let cfg = Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/paper/pretrain.toml"), &[]).unwrap();
    let m: pwm::model::PhiConfig = cfg.section("model").unwrap();
    let p = pwm::model::PhiConfig::paper();
    assert_eq!((m.vocab_size, m.hidden_size, m.num_layers, m.num_heads, m.intermediate_size), (p.vocab_size, p.hidden_size, p.num_layers, p.num_heads, p.intermediate_size));
}

#[test]
fn negative_loss_weights_and_bad_model_sizes_are_config_errors() {
    let debug = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/debug");
    let load = |name: &str, set: &str| Config::load(&debug.join(name), &[set.to_string()]).unwrap();
    let err = |r: anyhow::Result<()>| r.unwrap_err().to_string();

    let c = load("pretrain.toml", "schedule.weight_video=-1.0");
    let e = err(c.section::<pwm::schedule::pretrain::PretrainSchedule>("schedule").unwrap().validate("pretrain.toml"));
    assert!(e.contains("pretrain.toml") && e.contains("schedule.weight_video") && e.contains("-1"), "{e}");
    let c = load("pretrain.toml", "schedule.dfl.beta_static=-0.4");
    assert!(err(c.section::<pwm::schedule::pretrain::PretrainSchedule>("schedule").unwrap().validate("p")).contains("schedule.dfl.beta_static"));

    let c = load("finetune_nuscenes.toml", "schedule.dfl_weights.alpha_changed=nan");
    let e = err(c.section::<pwm::planner::config::FinetuneSchedule>("schedule").unwrap().validate("f"));
    assert!(e.contains("schedule.dfl_weights.alpha_changed"), "{e}");

    let c = load("tokenizer.toml", "schedule.loss.perceptual_weight=-2.0");
    let e = err(c.section::<pwm::schedule::tokenizer::TokenizerSchedule>("schedule").unwrap().validate("t"));
    assert!(e.contains("schedule.loss.perceptual_weight"), "{e}");

    let c = load("engine.toml", "model.num_heads=0");
    let e = err(c.section::<pwm::schedule::test_lm::TestLmConfig>("model").unwrap().validate("engine.toml"));
    assert!(e.contains("model.num_heads") && e.contains("at least 1"), "{e}");
}
