//! KV-cached planning inference (MODEL.md §7), batch 1:
//! 1. prefill the prompt, history, context frames and the command / ego slots in one call;
//! 2. generate the answer greedily, one token per call, up to `<|eot|>` or the token budget;
//! 3. feed the seed frame (the current frame) and then each forecast frame as ONE
//!    bidirectional chunk of 30 tokens; the outputs of a frame predict the next frame;
//! 4. feed the `<|act|>` tokens with the action queries and read the waypoints from the head.
//!
//! Nothing leaves the device inside the loops except the codes of each frame and each text
//! token, which the next step needs as input ids.

use super::example::{PlanningExample, PlanningBatch};
use super::PlannerModel;
use crate::model::{ChunkAttention, KvCache};
use crate::sequence::{collate, Sample};
use crate::vocab::VocabLayout;
use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

/// What one planning call produced.
#[derive(Debug, Clone)]
pub struct PlanOutput {
    /// Waypoints `[M][O]` in the current ego frame.
    pub waypoints: Vec<Vec<f64>>,
    /// Generated answer text ids (without `<|sot|>`, with `<|eot|>` if it came).
    pub answer: Vec<u32>,
    /// Forecast frames (dynamic codes), after the seed frame.
    pub frames: Vec<Vec<u32>>,
    /// Forward calls of the whole plan.
    pub forward_calls: usize,
}

/// The first `n` positions of a sample (its attention spec must not reach past `n`).
fn prefix(s: &Sample, n: usize) -> Result<Sample> {
    if s.attn.horizon[..n].iter().any(|&h| h as usize > n) {
        bail!("planning prefix of {n} tokens cuts through an image block");
    }
    let mut p = s.clone();
    p.ids.truncate(n);
    p.text_labels.truncate(n);
    p.frame_labels.truncate(n);
    p.unchanged.truncate(n);
    p.attn.horizon.truncate(n);
    p.attn.is_pad.truncate(n);
    Ok(p)
}

fn ids_tensor(ids: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(ids).view([1, ids.len() as i64]).to_device(device)
}

fn argmax_in(logits_V: &Tensor, lo: i64, n: i64) -> Result<i64> {
    Ok(logits_V.f_narrow(0, lo, n)?.f_argmax(0, false)?.int64_value(&[]) + lo)
}

/// Plans one example. `pb` is the example collated alone (for its slot tensors); the ground
/// truth after the prefix (answer, future frames) is not used, except the seed frame.
pub fn plan(model: &PlannerModel, layout: &VocabLayout, ex: &PlanningExample, pb: &PlanningBatch, max_answer: usize) -> Result<PlanOutput> {
    let device = pb.batch.ids_BL.device();
    let phi = &model.phi;
    let slots = &ex.slots;
    let n_act = ex.sample.len() - slots.future_frames.last().map_or_else(|| slots.answer.as_ref().map_or(slots.ego.unwrap_or(slots.command) + 1, |a| a.end), |f| f.end);
    let prefill_end = match &slots.answer {
        Some(a) => a.start + 1,
        None => slots.future_frames.first().map_or(ex.sample.len() - n_act, |f| f.start),
    };
    let frame_len = slots.future_frames.first().map_or(0, |f| f.len());
    let budget = prefill_end + max_answer + 1 + frame_len * slots.future_frames.len() + n_act;
    let mut cache = KvCache::new(phi.config(), 1, budget as i64, phi.kind(), device)?;
    let head = prefix(&ex.sample, prefill_end)?;
    let hb = collate(&[head], layout, None, device)?;
    tch::no_grad(|| {
        let s = &pb.slots;
        let x = model.heads.fill_conditions(&phi.embed(&hb.ids_BL)?, &s.command_pos_B1, &s.command_B, s.ego.as_ref())?;
        let h = phi.forward_embeds(&x, Some(&hb.mask_B1LL), None, Some(&mut cache))?;
        let mut calls = 1;
        let mut last_h = h.narrow(1, prefill_end as i64 - 1, 1);
        // 2. answer text.
        let mut answer = Vec::new();
        if slots.answer.is_some() {
            let text_n = layout.text_vocab_size() as i64;
            for _ in 0..max_answer {
                let tok = argmax_in(&phi.lm_head(&last_h)?.view([-1]), 0, text_n)?;
                answer.push(tok as u32);
                last_h = phi.forward_chunk(&phi.embed(&ids_tensor(&[tok], device))?, &mut cache, ChunkAttention::Causal, None)?;
                calls += 1;
                if tok == layout.eot() as i64 {
                    break;
                }
            }
            if answer.last() != Some(&layout.eot()) {
                let eot = layout.eot() as i64;
                let _ = phi.forward_chunk(&phi.embed(&ids_tensor(&[eot], device))?, &mut cache, ChunkAttention::Causal, None)?;
                calls += 1;
            }
        }
        // 3. future frames: the seed, then each forecast.
        let mut frames = Vec::new();
        if let Some(seed) = slots.future_frames.first() {
            let mut ids: Vec<i64> = ex.sample.ids[seed.clone()].to_vec();
            let r = layout.dynamic_range();
            let (lo, n) = (r.start as i64, (r.end - r.start) as i64);
            for k in 0..slots.future_frames.len() {
                let h = phi.forward_chunk(&phi.embed(&ids_tensor(&ids, device))?, &mut cache, ChunkAttention::Bidirectional, None)?;
                calls += 1;
                if k + 1 == slots.future_frames.len() {
                    break;
                }
                let codes_logits = phi.lm_head(&h.narrow(1, 1, frame_len as i64 - 2))?.narrow(2, lo, n);
                let codes: Vec<i64> = Vec::<i64>::try_from(codes_logits.argmax(2, false).view([-1]).to_device(Device::Cpu))?;
                frames.push(codes.iter().map(|&c| c as u32).collect());
                ids = std::iter::once(layout.sod() as i64).chain(codes.iter().map(|&c| c + lo)).chain(std::iter::once(layout.eod() as i64)).collect();
            }
        }
        // 4. action queries.
        let acts = vec![layout.act() as i64; n_act];
        let m = slots.action_queries.len();
        let q_pos = Tensor::arange_start((n_act - m) as i64, n_act as i64, (Kind::Int64, device)).view([1, m as i64]);
        let x = model.heads.fill_queries(&phi.embed(&ids_tensor(&acts, device))?, &q_pos)?;
        let h = phi.forward_chunk(&x, &mut cache, ChunkAttention::Causal, None)?;
        calls += 1;
        let wp = model.heads.waypoints(&h, &q_pos)?.squeeze_dim(0).to_device(Device::Cpu);
        let o = wp.size()[1] as usize;
        let flat = Vec::<f32>::try_from(wp.view([-1]))?;
        let waypoints = flat.chunks(o).map(|c| c.iter().map(|&v| v as f64).collect()).collect();
        Ok(PlanOutput { waypoints, answer, frames, forward_calls: calls })
    })
}
