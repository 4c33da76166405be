//! `pwm decode --checkpoint DIR --codes FILE --out DIR`: token codes back to PNG frames through a
//! trained tokenizer. FILE is JSON: `{"context": [[…], […]], "dynamic": [[…], …]}` — the codes of
//! the clip's context frames (as many as the tokenizer conditions on) and of the frames to decode.

use crate::tokenize::learned::LearnedCodec;
use anyhow::{anyhow, Context, Result};
use serde::Deserialize;
use std::path::Path;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CodesFile {
    context: Vec<Vec<i64>>,
    dynamic: Vec<Vec<i64>>,
}

pub fn run(checkpoint: &Path, codes: &Path, out: &Path) -> Result<()> {
    let codec = LearnedCodec::load(checkpoint, tch::Device::Cpu)?;
    let text = std::fs::read(codes).with_context(|| format!("cannot read {}", codes.display()))?;
    let c: CodesFile = serde_json::from_slice(&text).map_err(|e| anyhow!("{}: expected {{\"context\": [[…]], \"dynamic\": [[…]]}}: {e}", codes.display()))?;
    let frames = codec.decode_dynamic(&c.context, &c.dynamic).with_context(|| format!("decoding {}", codes.display()))?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    for (i, f) in frames.iter().enumerate() {
        let p = out.join(format!("frame-{i:04}.png"));
        f.save(&p).with_context(|| format!("cannot write {}", p.display()))?;
    }
    println!("{} frame(s) in {}", frames.len(), out.display());
    Ok(())
}
