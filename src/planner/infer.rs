//! KV-cached planning inference (docs/MODEL.md §7), batch 1:
//! 1. prefill the prompt, history, context frames and the command / ego slots in one call;
//! 2. generate the answer greedily, one token per call, up to `<|eot|>` or the token budget;
//! 3. feed the seed frame (the current frame) and then each forecast frame as ONE
//!    bidirectional chunk of 30 tokens; the outputs of a frame predict the next frame;
//! 4. feed the `<|act|>` tokens with the action queries and read the waypoints from the head.
//!
//! Text, frame and action steps are fixed-shape [`Decoder`] steps (CUDA graphs on a GPU). Nothing leaves
//! the device inside the loops except each text token (to stop at `<|eot|>`); a frame step's
//! greedy output ids are the next step's input, and the frames are read once at the end.

use super::example::{PlanningExample, PlanningBatch};
use super::PlannerModel;
use crate::forecast::codes_of;
use crate::model::{ChunkAttention, Decoder, StepHead, TokenReadback};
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
pub(super) fn prefix(s: &Sample, n: usize) -> Result<Sample> {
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

/// Cache positions the plan of `ex` needs with an answer budget of `max_answer` tokens.
pub fn plan_len(ex: &PlanningExample, max_answer: usize) -> usize {
    let p = Plan::of(ex);
    p.prefill_end + max_answer + 1 + p.frame_len * ex.slots.future_frames.len() + p.n_act
}

/// Where the parts of a planning sequence are.
pub(super) struct Plan {
    /// Positions prefilled in one call (up to and including `<|sot|>` of the answer).
    pub(super) prefill_end: usize,
    /// Tokens of one image frame.
    pub(super) frame_len: usize,
    /// `<|act|>` tokens at the end.
    pub(super) n_act: usize,
}

impl Plan {
    pub(super) fn of(ex: &PlanningExample) -> Self {
        let slots = &ex.slots;
        let n_act = ex.sample.len() - slots.future_frames.last().map_or_else(|| slots.answer.as_ref().map_or(slots.ego.unwrap_or(slots.command) + 1, |a| a.end), |f| f.end);
        let prefill_end = match &slots.answer {
            Some(a) => a.start + 1,
            None => slots.future_frames.first().map_or(ex.sample.len() - n_act, |f| f.start),
        };
        let frame_len = slots.future_frames.first().map_or(0, |f| f.len());
        Self { prefill_end, frame_len, n_act }
    }
}

/// Plans one example. `pb` is the example collated alone (for its slot tensors); the ground
/// truth after the prefix (answer, future frames) is not used, except the seed frame.
pub fn plan(model: &PlannerModel, layout: &VocabLayout, ex: &PlanningExample, pb: &PlanningBatch, max_answer: usize) -> Result<PlanOutput> {
    let mut decoder = Decoder::new(&model.phi, plan_len(ex, max_answer) as i64)?;
    plan_with(&mut decoder, model, layout, ex, pb, max_answer)
}

/// [`plan`] on a reusable decoder of `model.phi` (reset here), whose captured CUDA graphs of the
/// text, frame and action steps carry over from call to call.
pub fn plan_with(decoder: &mut Decoder, model: &PlannerModel, layout: &VocabLayout, ex: &PlanningExample, pb: &PlanningBatch, max_answer: usize) -> Result<PlanOutput> {
    plan_timed(decoder, model, layout, ex, pb, max_answer, None)
}

/// Wall time of each part of one plan, in ms (`pwm bench plan`). Each part ends with a device
/// synchronisation, which a plan without timing does not pay.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanPhases {
    /// The prefill and the answer's first token (host-side collation included).
    pub prefill_ms: f64,
    /// The rest of the answer, one step a token.
    pub answer_ms: f64,
    /// The seed frame and the forecast frames.
    pub frames_ms: f64,
    /// The action queries and the waypoint head, up to the waypoints on the host.
    pub actions_ms: f64,
}

/// Marks the phases of a plan when asked to: [`Self::lap`] waits for the device and returns the
/// ms since the previous lap.
struct Laps {
    device: Device,
    last: std::time::Instant,
}

impl Laps {
    fn lap(&mut self) -> f64 {
        if let Device::Cuda(i) = self.device {
            tch::Cuda::synchronize(i as i64);
        }
        let now = std::time::Instant::now();
        let ms = (now - self.last).as_secs_f64() * 1e3;
        self.last = now;
        ms
    }
}

/// [`plan_with`], and with `phases` the time of each of its parts.
#[allow(clippy::too_many_arguments)]
pub fn plan_timed(decoder: &mut Decoder, model: &PlannerModel, layout: &VocabLayout, ex: &PlanningExample, pb: &PlanningBatch, max_answer: usize, mut phases: Option<&mut PlanPhases>) -> Result<PlanOutput> {
    let device = pb.batch.ids_BL.device();
    let mut laps = phases.is_some().then(|| Laps { device, last: std::time::Instant::now() });
    let mut lap = |set: fn(&mut PlanPhases, f64)| {
        if let (Some(l), Some(p)) = (laps.as_mut(), phases.as_deref_mut()) {
            set(p, l.lap());
        }
    };
    let phi = &model.phi;
    let slots = &ex.slots;
    let Plan { prefill_end, n_act, .. } = Plan::of(ex);
    let budget = plan_len(ex, max_answer) as i64;
    if budget > decoder.cache.max_len() {
        bail!("this plan needs {budget} cache positions, the decoder has {}", decoder.cache.max_len());
    }
    decoder.reset()?;
    let head = prefix(&ex.sample, prefill_end)?;
    let hb = collate(&[head], layout, None, device)?;
    tch::no_grad(|| {
        let s = &pb.slots;
        let x = model.heads.fill_conditions(&phi.embed(&hb.ids_BL)?, &s.command_pos_B1, &s.command_B, s.ego.as_ref())?;
        let h = phi.prefill_batch(&x, &hb.mask_B1LL, hb.prefix.as_ref(), &mut decoder.cache)?;
        let mut calls = 1;
        // 2. answer text: the first token from the prefill, then one step per token; each
        // token is read on the host only to stop at `<|eot|>`, after the step that feeds it
        // back is queued (the step on `<|eot|>` itself belongs to the plan), so the device
        // never waits for the host.
        let mut answer = Vec::new();
        let mut readback = TokenReadback::new(device);
        if slots.answer.is_some() {
            let text_n = layout.text_vocab_size() as i64;
            let text_head = StepHead::NextToken { lo: 0, n: text_n };
            let eot = layout.eot() as i64;
            let mut tok = phi.lm_head_columns(&h.narrow(1, prefill_end as i64 - 1, 1), 0, text_n)?.argmax(2, false);
            lap(|p, ms| p.prefill_ms = ms);
            for _ in 0..max_answer {
                readback.start(&tok)?;
                let next = decoder.step(&tok, ChunkAttention::Causal, text_head)?;
                let id = readback.finish()?;
                answer.push(id as u32);
                tok = next;
                calls += 1;
                if id == eot {
                    break;
                }
            }
            if answer.last() != Some(&layout.eot()) {
                let _ = decoder.step(&ids_tensor(&[eot], device), ChunkAttention::Causal, text_head)?;
                calls += 1;
            }
        }
        if slots.answer.is_none() {
            lap(|p, ms| p.prefill_ms = ms);
        } else {
            lap(|p, ms| p.answer_ms = ms);
        }
        // 3. future frames: the seed, then each forecast; a frame step's output ids are the
        // next frame's input, so the frames stay on the device until the end.
        let mut frame_ids = Vec::new();
        if let Some(seed) = slots.future_frames.first() {
            let r = layout.dynamic_range();
            let frame_head = StepHead::NextFrame { sod: layout.sod() as i64, eod: layout.eod() as i64, codes_lo: r.start as i64, codes_n: (r.end - r.start) as i64 };
            let mut ids = ids_tensor(&ex.sample.ids[seed.clone()], device);
            for k in 0..slots.future_frames.len() {
                ids = decoder.step(&ids, ChunkAttention::Bidirectional, frame_head)?;
                calls += 1;
                if k + 1 < slots.future_frames.len() {
                    frame_ids.push(ids.copy());
                }
            }
        }
        let frames = codes_of(&frame_ids, layout)?;
        lap(|p, ms| p.frames_ms = ms);
        // 4. action queries.
        let acts = vec![layout.act() as i64; n_act];
        let m = slots.action_queries.len();
        let q_pos = Tensor::arange_start((n_act - m) as i64, n_act as i64, (Kind::Int64, device)).view([1, m as i64]);
        let x = model.heads.fill_queries(&phi.embed(&ids_tensor(&acts, device))?, &q_pos)?;
        // A fixed-shape step too: eager, its few hundred batch-1 kernels would cost
        // milliseconds of host dispatch.
        let h = decoder.step_embeds(&x, ChunkAttention::Causal)?;
        calls += 1;
        let wp = model.heads.waypoints(&h, &q_pos)?.squeeze_dim(0).to_device(Device::Cpu);
        let o = wp.size()[1] as usize;
        let flat = Vec::<f32>::try_from(wp.view([-1]))?;
        let waypoints = flat.chunks(o).map(|c| c.iter().map(|&v| v as f64).collect()).collect();
        lap(|p, ms| p.actions_ms = ms);
        Ok(PlanOutput { waypoints, answer, frames, forward_calls: calls })
    })
}
