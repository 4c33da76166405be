//! `pwm bench …`: benchmarks that print one JSON object per line (never timed tests).
//!
//! Every line carries `bench`, `impl` = "pwm", `device`, `date` and `commit`, so results can go
//! straight into `benches/results.jsonl` next to the PyTorch reference's lines.

mod data;
mod models;

use anyhow::Result;
use serde_json::{json, Value};

/// Fields every result line carries.
pub fn header(bench: &str, device: &str) -> Value {
    json!({
        "bench": bench,
        "impl": "pwm",
        "device": device,
        "date": today(),
        "commit": crate::code_version(),
    })
}

/// Merges `fields` into the header and prints the line.
pub fn emit(bench: &str, device: &str, fields: Value) -> Value {
    let mut line = header(bench, device);
    if let (Some(l), Some(f)) = (line.as_object_mut(), fields.as_object()) {
        for (k, v) in f {
            l.insert(k.clone(), v.clone());
        }
    }
    println!("{line}");
    line
}

fn today() -> String {
    std::process::Command::new("date")
        .arg("+%Y-%m-%d")
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

/// Runs the named benchmark.
pub fn run(which: &str, device: &str) -> Result<()> {
    match which {
        "data" => data::run(device),
        "tokenizer" => models::tokenizer(device),
        "comm" => models::comm(device),
        other => anyhow::bail!("benchmark {other:?} is not available in this build (have: data, tokenizer, comm)"),
    }
}
