//! `pwm demo`: the whole pipeline on the embedded default. Until the synthetic world and the
//! PWM schedules are in, it trains the engine's test model with the debug config.

use anyhow::Result;
use std::path::Path;

const ENGINE_CONFIG: &str = include_str!("../configs/debug/engine.toml");

pub fn run(out: &Path) -> Result<()> {
    let cfg = crate::config::Config::from_toml_str(ENGINE_CONFIG, Path::new("configs/debug/engine.toml"), &[])?;
    crate::observe::init_logging(&cfg.logging, 0);
    let comm = crate::dist::SingleProcess;
    let outcome = crate::schedule::train(cfg, &out.join("engine"), &comm)?;
    println!("demo: engine test model trained to step {} (loss {:.4}); eval {:?}", outcome.step, outcome.last_loss, outcome.eval);
    println!("demo: run directory {}", out.join("engine").display());
    Ok(())
}
