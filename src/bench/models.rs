//! `pwm bench tokenizer` (encode / decode of both tokenizer branches, 128×224 and 256×448 at
//! paper scale; `--size tiny` for CPU checks) and `pwm bench comm` (all-reduce bandwidth of the
//! chosen back-end, 1 MiB – 1 GiB).

use super::cuda_mem::MemProbe;
use super::{emit, merge, round, time_steps, Ctx, Size};
use crate::config::{DeviceSetting, DistConfig};
use crate::image_tokenizer::{Branch, TokenizerBench, TokenizerConfig};
use anyhow::{anyhow, Result};
use serde_json::json;
use std::path::Path;
use tch::Tensor;

pub(super) fn device_of(name: &str) -> Result<tch::Device> {
    let setting = DeviceSetting::parse(name).map_err(|e| anyhow!("--device {name:?}: {e}"))?;
    crate::runtime::resolve_device(setting, crate::dist::launcher_local_rank())
}

/// One JSON line per branch (Q_l at the low resolution, then Q_h at the high one): median
/// encode and decode times over `ctx.steps` calls each, after `ctx.warmup` unmeasured
/// encode + decode pairs, and the peak memory of that branch's calls. Batch: `--batch`, else 8
/// (1 for the paper size on the CPU). `dump` writes what the PyTorch reference's selfcheck
/// compares (see [`TokenizerBench::dump`]).
pub fn tokenizer(ctx: &Ctx, dump: Option<&Path>) -> Result<()> {
    let cfg = match ctx.size {
        Size::Tiny => TokenizerConfig::tiny(),
        Size::Paper => TokenizerConfig::paper(),
    };
    if ctx.device.is_cuda() {
        // cuDNN picks its convolution algorithms by timing them (warm-up), as training does
        // (runtime/mod.rs); the PyTorch reference sets the same.
        tch::Cuda::cudnn_set_benchmark(true);
    }
    let batch = ctx.batch.unwrap_or(if ctx.size == Size::Paper && !ctx.device.is_cuda() { 1 } else { 8 });
    let bench = TokenizerBench::new(&cfg, ctx.device, ctx.kind, batch)?;
    let measured = Ctx { warmup: 0, ..ctx.clone() };
    for branch in Branch::ALL {
        let mut probe = MemProbe::start(ctx.device);
        let mut codes = bench.encode(branch)?;
        for _ in 0..ctx.warmup {
            codes = bench.encode(branch)?;
            let _ = bench.decode(branch, &codes)?;
        }
        ctx.sync();
        probe.after_warmup();
        let enc = time_steps(&measured, &format!("{}-encode", branch.name()), None, || {
            codes = bench.encode(branch)?;
            Ok(())
        })?;
        let dec = time_steps(&measured, &format!("{}-decode", branch.name()), None, || bench.decode(branch, &codes).map(|_: Tensor| ()))?;
        let [h, w] = bench.image_size(branch);
        let (enc_ms, dec_ms) = (enc.median(), dec.median());
        let per_s = |ms: f64| round(batch as f64 / (ms / 1e3), 2);
        let line = json!({
            "branch": branch.name(),
            "res": format!("{h}x{w}"),
            "image_size": [h, w],
            "batch": batch,
            "codes_per_image": bench.codes_per_image(branch),
            "context_frames": if branch == Branch::Low { cfg.low.context_frames } else { 0 },
            "params": bench.params(branch),
            "params_total": bench.params(Branch::Low) + bench.params(Branch::High),
            "encode_ms": round(enc_ms, 3),
            "decode_ms": round(dec_ms, 3),
            "step_ms": round(enc_ms + dec_ms, 3),
            "encode_images_per_s": per_s(enc_ms),
            "decode_images_per_s": per_s(dec_ms),
            "images_per_s": per_s(enc_ms + dec_ms),
            "encode_ms_min": round(enc.min(), 3),
            "encode_ms_max": round(enc.max(), 3),
            "decode_ms_min": round(dec.min(), 3),
            "decode_ms_max": round(dec.max(), 3),
            "steps": ctx.steps,
            "warmup": ctx.warmup,
            "cudnn_benchmark": ctx.device.is_cuda(),
        });
        emit("tokenizer", &ctx.device_name, merge(merge(ctx.base_fields(), line), probe.finish()));
    }
    if let Some(dir) = dump {
        bench.dump(dir)?;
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
