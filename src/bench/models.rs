//! `pwm bench tokenizer` (Q_l encode/decode frames/s, tiny and paper scale) and
//! `pwm bench comm` (all-reduce bandwidth of the chosen back-end, 1 MiB – 1 GiB).

use super::emit;
use crate::config::{DistConfig, RunConfig};
use anyhow::Result;
use serde_json::json;

pub(super) fn device_of(name: &str) -> Result<tch::Device> {
    crate::engine::runtime::select_device(&RunConfig { device: name.into(), ..Default::default() }, crate::dist::launcher_local_rank())
}

pub fn tokenizer(device: &str) -> Result<()> {
    let dev = device_of(device)?;
    for (scale, cfg, batch, iters) in [("tiny", crate::tokenizer::TokenizerConfig::tiny(), 8, 5), ("paper", crate::tokenizer::TokenizerConfig::paper(), 1, 1)] {
        let (enc, dec) = crate::tokenizer::bench_encode_decode(&cfg, dev, batch, iters)?;
        emit("tokenizer", device, json!({"scale": scale, "batch": batch, "low_res": cfg.low.arch.image_size, "dtype": "fp32", "encode_frames_per_s": enc, "decode_frames_per_s": dec}));
    }
    Ok(())
}

pub fn comm(device: &str) -> Result<()> {
    let dev = device_of(device)?;
    let cfg = DistConfig::default();
    let comm = crate::dist::from_environment_on(&cfg, dev)?;
    let sizes = if dev == tch::Device::Cpu { crate::dist::default_bench_sizes().into_iter().take(4).collect() } else { crate::dist::default_bench_sizes() };
    for rec in crate::dist::bench_comm(comm.as_ref(), dev, &sizes, 10)? {
        if comm.rank() == 0 {
            emit("comm", device, rec);
        }
    }
    Ok(())
}
