//! Throughput of the dynamic branch, for `pwm bench tokenizer`.
//!
//! Measures what the world model's data path repeats per future frame: Q_l encoding of a
//! low-resolution frame and Q_l decoding of its codes, both given already computed context
//! features (the two Q_h context frames are encoded / decoded once per clip, so they are set up
//! outside the timed loop). Weights are random (speed does not depend on them), autograd is off,
//! one untimed warm-up iteration runs first, and CUDA is synchronised around each timed loop.
use std::time::Instant;

use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

use super::config::TokenizerConfig;
use super::context::{ContextTokenizer, DecoderContext, EncoderContext};

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Returns `(enc_fps, dec_fps)`: low-resolution frames per second through `encode_dynamic` and
/// through `decode_dynamic`, at `batch` frames per call, averaged over `iters` calls.
pub fn bench_encode_decode(cfg: &TokenizerConfig, device: Device, batch: i64, iters: usize) -> Result<(f64, f64)> {
    if batch < 1 || iters < 1 {
        bail!("bench needs batch >= 1 and iters >= 1 (got {batch}, {iters})");
    }
    let tok = ContextTokenizer::new(cfg, device)?;
    let t = cfg.low.context_frames;
    let [hh, hw] = cfg.high.image_size;
    let [lh, lw] = cfg.low.arch.image_size;
    let opts = (Kind::Float, device);
    tch::no_grad(|| {
        let ctx_img = Tensor::f_rand([batch * t, cfg.high.image_channels, hh, hw], opts)?.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?;
        let frames = Tensor::f_rand([batch, cfg.low.arch.image_channels, lh, lw], opts)?.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?;
        let enc = tok.encode_context(&ctx_img)?;
        let ectx = EncoderContext::group(&enc.features, t, 1)?;
        let dfeat = tok.context_decoder_features(&enc.codes_BN)?;
        let dctx = DecoderContext::group(&dfeat, t, 1)?;
        let mut codes = tok.encode_dynamic(&frames, &ectx)?;
        let _ = tok.decode_dynamic(&codes, &dctx)?;
        sync(device);
        let start = Instant::now();
        for _ in 0..iters {
            codes = tok.encode_dynamic(&frames, &ectx)?;
        }
        sync(device);
        let enc_s = start.elapsed().as_secs_f64();
        let start = Instant::now();
        for _ in 0..iters {
            let _ = tok.decode_dynamic(&codes, &dctx)?;
        }
        sync(device);
        let dec_s = start.elapsed().as_secs_f64();
        let frames_total = (batch as usize * iters) as f64;
        Ok((frames_total / enc_s, frames_total / dec_s))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_bench_runs() {
        let (e, d) = bench_encode_decode(&TokenizerConfig::tiny(), Device::Cpu, 2, 1).unwrap();
        assert!(e > 0.0 && d > 0.0 && e.is_finite() && d.is_finite());
        assert!(bench_encode_decode(&TokenizerConfig::tiny(), Device::Cpu, 0, 1).is_err());
    }
}
