//! Forecasting future frames with the world model (docs/MODEL.md §4, §7): KV-cached generation in
//! which each future frame is ONE forward step of its `dynamic_tokens + 2` tokens, because the
//! output at position p of frame t predicts position p of frame t + 1.
//!
//! The prefix (history frames, with their context frames) is prefilled once; then every step
//! feeds the frame just produced as one bidirectional chunk and reads the next frame from its
//! logits, restricted to the dynamic codes. [`forecast_uncached`] is the reference: one full
//! forward of the whole sequence per frame, no cache.

use crate::model::{ChunkAttention, Decoder, Phi, StepHead};
use crate::sequence::{build_video_sample, collate, VideoFrame, VideoSeqConfig};
use crate::vocab::VocabLayout;
use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

/// How the codes of a frame are chosen from the logits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    Greedy,
    /// Softmax sampling at a temperature (seeded through libtorch's generator).
    Temperature(f64),
}

/// The generated frames (dynamic codes) and how many forward calls produced them.
#[derive(Debug, Clone, PartialEq)]
pub struct Forecast {
    pub frames: Vec<Vec<u32>>,
    pub forward_calls: usize,
}

/// The next frame's dynamic codes from the logits of the current frame's positions
/// `[1, nd + 2, V]` (the sod/eod slots are fixed tokens, not sampled).
fn next_frame(logits_BTV: &Tensor, layout: &VocabLayout, sampling: Sampling) -> Result<Vec<u32>> {
    let r = layout.dynamic_range();
    let (lo, n) = (r.start as i64, (r.end - r.start) as i64);
    let t = logits_BTV.size()[1];
    let codes_logits = logits_BTV.narrow(1, 1, t - 2).narrow(2, lo, n).to_kind(Kind::Float);
    let idx = match sampling {
        Sampling::Greedy => codes_logits.argmax(2, false),
        Sampling::Temperature(temp) => {
            let p = (codes_logits / temp.max(1e-6)).softmax(2, Kind::Float).squeeze_dim(0);
            p.multinomial(1, true).squeeze_dim(1).unsqueeze(0)
        }
    };
    Ok(Vec::<i64>::try_from(idx.view([-1]).to_device(Device::Cpu))?.into_iter().map(|c| c as u32).collect())
}

fn frame_ids(layout: &VocabLayout, codes: &[u32]) -> Result<Vec<i64>> {
    let mut ids = vec![layout.sod() as i64];
    for &c in codes {
        ids.push(layout.dynamic_code(c)? as i64);
    }
    ids.push(layout.eod() as i64);
    Ok(ids)
}

/// Positions a forecast of `n_future` frames after `history` needs in the cache.
pub fn forecast_len(layout: &VocabLayout, seq: &VideoSeqConfig, history: &[VideoFrame], n_future: usize) -> Result<i64> {
    let prefix = build_video_sample(layout, seq, history)?;
    Ok((prefix.len() + (seq.dynamic_tokens + 2) * n_future.saturating_sub(1)) as i64)
}

/// Forecasts `n_future` frames after `history` with a preallocated KV cache.
pub fn forecast(model: &Phi, layout: &VocabLayout, seq: &VideoSeqConfig, history: &[VideoFrame], n_future: usize, sampling: Sampling) -> Result<Forecast> {
    let mut decoder = Decoder::new(model, forecast_len(layout, seq, history, n_future)?)?;
    forecast_with(&mut decoder, layout, seq, history, n_future, sampling)
}

/// [`forecast`] on a reusable decoder (reset here): its captured CUDA graphs carry over from
/// call to call. Greedy frames are chosen on the device, and each frame's output ids are the
/// next step's input, so nothing returns to the host until the end; sampling reads each frame.
pub fn forecast_with(decoder: &mut Decoder, layout: &VocabLayout, seq: &VideoSeqConfig, history: &[VideoFrame], n_future: usize, sampling: Sampling) -> Result<Forecast> {
    if history.is_empty() {
        bail!("forecasting needs at least one history frame");
    }
    let model = decoder.model();
    let device = model.device();
    let frame_len = (seq.dynamic_tokens + 2) as i64;
    let prefix = collate(&[build_video_sample(layout, seq, history)?], layout, None, device)?;
    let l = prefix.ids_BL.size()[1];
    let needed = forecast_len(layout, seq, history, n_future)?;
    if needed > decoder.cache.max_len() {
        bail!("forecasting {n_future} frames after {l} tokens needs {needed} cache positions, the decoder has {}", decoder.cache.max_len());
    }
    decoder.reset()?;
    let r = layout.dynamic_range();
    let (lo, n) = (r.start as i64, (r.end - r.start) as i64);
    let head = StepHead::NextFrame { sod: layout.sod() as i64, eod: layout.eod() as i64, codes_lo: lo, codes_n: n };
    tch::no_grad(|| {
        let h = model.prefill_batch(&model.embed(&prefix.ids_BL)?, &prefix.mask_B1LL, prefix.prefix.as_ref(), &mut decoder.cache)?;
        let last_frame = h.narrow(1, l - frame_len, frame_len);
        let mut out = Forecast { frames: Vec::with_capacity(n_future), forward_calls: 1 };
        if n_future == 0 {
            return Ok(out);
        }
        if let Sampling::Temperature(_) = sampling {
            // Sampled frames are read on the host (the sampler runs there) and fed back through a
            // fixed-shape step that returns hidden states, replayed as a graph like the greedy one.
            let mut logits = model.lm_head(&last_frame)?;
            for i in 0..n_future {
                let codes = next_frame(&logits, layout, sampling)?;
                if i + 1 < n_future {
                    let ids = Tensor::from_slice(&frame_ids(layout, &codes)?).view([1, frame_len]).to_device(device);
                    let h = decoder.step_embeds(&model.embed(&ids)?, ChunkAttention::Bidirectional)?;
                    logits = model.lm_head(&h)?;
                    out.forward_calls += 1;
                }
                out.frames.push(codes);
            }
            return Ok(out);
        }
        // Greedy: the first frame from the prefill's last frame, then one fixed-shape step per frame.
        let mut ids = head.apply(model, &last_frame)?;
        let mut frames_ids = vec![ids.copy()];
        for _ in 1..n_future {
            ids = decoder.step(&ids, ChunkAttention::Bidirectional, head)?;
            frames_ids.push(ids.copy());
            out.forward_calls += 1;
        }
        out.frames = codes_of(&frames_ids, layout)?;
        Ok(out)
    })
}

/// Dynamic codes of frames given as device ids `[1, nd + 2]` each (`sod`, codes, `eod`), in one
/// host read.
pub fn codes_of(frame_ids: &[Tensor], layout: &VocabLayout) -> Result<Vec<Vec<u32>>> {
    let Some(first) = frame_ids.first() else {
        return Ok(Vec::new());
    };
    let nd = first.size()[1] - 2;
    let lo = layout.dynamic_range().start as i64;
    let codes = Tensor::f_cat(frame_ids, 0)?.f_narrow(1, 1, nd)?.f_to_device(Device::Cpu)?.f_sub_scalar(lo)?;
    let flat = Vec::<i64>::try_from(codes.f_view([-1])?)?;
    Ok(flat.chunks(nd as usize).map(|c| c.iter().map(|&v| v as u32).collect()).collect())
}

/// The same forecast without a cache: the whole sequence is run again for every frame.
pub fn forecast_uncached(model: &Phi, layout: &VocabLayout, seq: &VideoSeqConfig, history: &[VideoFrame], n_future: usize) -> Result<Vec<Vec<u32>>> {
    let device = model.device();
    let frame_len = (seq.dynamic_tokens + 2) as i64;
    let mut frames = history.to_vec();
    let mut out = Vec::new();
    for _ in 0..n_future {
        let b = collate(&[build_video_sample(layout, seq, &frames)?], layout, None, device)?;
        let l = b.ids_BL.size()[1];
        let logits = tch::no_grad(|| model.forward(&b.ids_BL, Some(&b.mask_B1LL)))?;
        let codes = next_frame(&logits.narrow(1, l - frame_len, frame_len), layout, Sampling::Greedy)?;
        frames.push(VideoFrame { dynamic: codes.clone(), context: None });
        out.push(codes);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vocab::VocabConfig;

    #[test]
    fn cached_forecast_equals_uncached_and_costs_one_call_per_frame() {
        let layout = VocabLayout::new(&VocabConfig { text_vocab_size: 20, sot_eot_id: 19, num_specials: 9, context_codebook_size: 16, dynamic_codebook_size: 16, showo_compat_ids: false }).unwrap();
        let seq = VideoSeqConfig { dynamic_tokens: 4, context_tokens: 6, context_every: 3 };
        let cfg = crate::test_support::tiny_phi_config(layout.total() as i64, 32, 4, 256);
        // Weights of some size (greedy choices are then no near-ties) and independent of the
        // other test threads.
        let (_vs, model) = crate::test_support::seeded_phi(&cfg, 5, 0.2);
        let history: Vec<VideoFrame> = (0..4u32)
            .map(|t| VideoFrame { dynamic: (0..4).map(|k| (t * 3 + k) % 16).collect(), context: (t % 3 == 0).then(|| (0..6).map(|k| (t + k) % 16).collect()) })
            .collect();
        let cached = forecast(&model, &layout, &seq, &history, 5, Sampling::Greedy).unwrap();
        assert_eq!(cached.forward_calls, 5, "prefill + one call per further frame");
        let reference = forecast_uncached(&model, &layout, &seq, &history, 5).unwrap();
        assert_eq!(cached.frames, reference);
        assert!(cached.frames.iter().flatten().all(|&c| c < 16));
        // The sampled path (host sampler, hidden-state steps) at a temperature that leaves only
        // the top code: the greedy frames, at the same cost.
        let sampled = forecast(&model, &layout, &seq, &history, 5, Sampling::Temperature(1e-4)).unwrap();
        assert_eq!(sampled.frames, reference);
        assert_eq!(sampled.forward_calls, 5);
    }
}
