//! Batched KV-cached planning: B examples through the steps of [`super::infer`] at once (prefill,
//! greedy answer text, the seed and forecast frames as bidirectional chunks, the action chunk),
//! in one KV cache of batch B.
//!
//! Prompts differ in length, and answers stop at `<|eot|>` at different steps. Left padding with a
//! per-row attention mask handles both with the cache's plain append: every row's prefill ends at
//! the same column, so the first answer token of every row is read at the last row of the prefill,
//! and a row that has finished its answer feeds a dead column (hidden from every later query of
//! that row) while the others go on. Packing the B sequences into one row would need a
//! block-diagonal cache and per-sequence write offsets for every step; padding needs only the mask
//! and per-row rotary positions, both built on the host here from [`Columns`].
//!
//! Each row keeps its own rotary positions (those of its batch-1 plan: the count of its live
//! columns) and sees exactly the columns its batch-1 plan would see, so the plan of each row is the
//! batch-1 plan of its example. It equals it up to fp32 rounding only: the batched matmuls and
//! softmaxes sum in another order (masked columns add exact zeros, but the blocking differs), so
//! greedy choices agree unless two logits tie within rounding.
//!
//! The steps run eagerly through `forward_embeds`: the CUDA graphs of [`crate::model::Decoder`]
//! stay the batch-1 path, since a graph would have to be captured per batch size and per mask
//! layout; at batch > 1 the kernel launches are shared by B rows, which is what graphs buy at 1.
//!
//! Legend: B batch, T chunk length, K key columns (cached + T), D hidden size.

use super::example::{PlanningBatch, PlanningExample};
use super::infer::{prefix, Plan, PlanOutput};
use super::PlannerModel;
use crate::forecast::codes_of;
use crate::model::{ChunkAttention, KvCache, StepHead};
use crate::sequence::collate;
use crate::vocab::VocabLayout;
use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

/// Which cache columns of each row are live (seen by that row's later queries), and each row's
/// next rotary position.
struct Columns {
    live: Vec<Vec<bool>>,
    next_pos: Vec<i64>,
}

impl Columns {
    /// Appends a chunk of `t` columns; `live[b]` says whether row `b` feeds a real chunk (else a
    /// dead one, whose rows see only their own column so that their outputs stay finite).
    /// Returns positions `[B, T]` and the bool mask `[B, 1, T, K]` (true = attend).
    fn chunk(&mut self, t: usize, live: &[bool], attn: ChunkAttention, device: Device) -> Result<(Tensor, Tensor)> {
        let b = self.live.len();
        let k = self.live[0].len() + t;
        let mut mask = Vec::with_capacity(b * t * k);
        let mut pos = Vec::with_capacity(b * t);
        for (row, (cols, next)) in self.live.iter_mut().zip(self.next_pos.iter_mut()).enumerate() {
            for r in 0..t {
                let seen_in_chunk = match (live[row], attn) {
                    (false, _) => r..r + 1,
                    (true, ChunkAttention::Causal) => 0..r + 1,
                    (true, ChunkAttention::Bidirectional) => 0..t,
                };
                mask.extend(cols.iter().map(|&l| l && live[row]));
                mask.extend((0..t).map(|c| seen_in_chunk.contains(&c)));
                pos.push(*next + if live[row] { r as i64 } else { 0 });
            }
            cols.extend(std::iter::repeat_n(live[row], t));
            if live[row] {
                *next += t as i64;
            }
        }
        let mask = Tensor::from_slice(&mask).view([b as i64, 1, t as i64, k as i64]).to_device(device);
        let pos = Tensor::from_slice(&pos).view([b as i64, t as i64]).to_device(device);
        Ok((pos, mask))
    }
}

/// Plans `items` (each example with its batch of one from `collate_examples`, for its slot
/// tensors) in one batch; output `i` is the batch-1 plan of item `i` (module docs). The examples
/// must share the frame length, the number of future frames, of `<|act|>` tokens and of action
/// queries (examples of one builder do); their prompt lengths may differ.
pub fn plan_batch(model: &PlannerModel, layout: &VocabLayout, items: &[(&PlanningExample, &PlanningBatch)], max_answer: usize) -> Result<Vec<PlanOutput>> {
    let Some(&(first, first_pb)) = items.first() else {
        return Ok(Vec::new());
    };
    let (phi, device, b) = (&model.phi, first_pb.batch.ids_BL.device(), items.len());
    let plans: Vec<Plan> = items.iter().map(|(ex, _)| Plan::of(ex)).collect();
    let (frame_len, n_act) = (plans[0].frame_len, plans[0].n_act);
    let (n_frames, m) = (first.slots.future_frames.len(), first.slots.action_queries.len());
    for (i, ((ex, _), p)) in items.iter().zip(&plans).enumerate() {
        let got = (p.frame_len, ex.slots.future_frames.len(), p.n_act, ex.slots.action_queries.len());
        if got != (frame_len, n_frames, n_act, m) {
            bail!("batched planning: example {i} has (frame length, future frames, act tokens, queries) = {got:?}, example 0 has {:?}", (frame_len, n_frames, n_act, m));
        }
    }
    let n = plans.iter().map(|p| p.prefill_end).max().unwrap_or(0);
    let capacity = n + max_answer + 1 + frame_len * n_frames + n_act;
    let mut cache = KvCache::new(phi.config(), b as i64, capacity as i64, phi.kind(), phi.device())?;
    let mut calls = vec![1usize; b];
    tch::no_grad(|| {
        // 1. prefill, left-padded to n: row b's own block mask in the bottom-right corner; a pad
        // row sees only itself.
        let mut rows = Vec::with_capacity(b);
        let mut mask = vec![false; b * n * n];
        let mut pos = vec![0i64; b * n];
        let mut cols = Columns { live: Vec::with_capacity(b), next_pos: Vec::with_capacity(b) };
        for (row, ((ex, pb), p)) in items.iter().zip(&plans).enumerate() {
            let len = p.prefill_end;
            let pad = n - len;
            let hb = collate(&[prefix(&ex.sample, len)?], layout, None, device)?;
            let s = &pb.slots;
            let x = model.heads.fill_conditions(&phi.embed(&hb.ids_BL)?, &s.command_pos_B1, &s.command_B, s.ego.as_ref())?;
            let zeros = Tensor::f_zeros([1, pad as i64, x.size()[2]], (x.kind(), device))?;
            rows.push(Tensor::f_cat(&[&zeros, &x], 1)?);
            let own = hb.mask_B1LL.f_to_kind(Kind::Bool)?.f_to_device(Device::Cpu)?.f_view([-1])?;
            let own = Vec::<bool>::try_from(own)?;
            let base = row * n * n;
            for r in 0..n {
                if r < pad {
                    mask[base + r * n + r] = true;
                } else {
                    let src = &own[(r - pad) * len..(r - pad + 1) * len];
                    mask[base + r * n + pad..base + (r + 1) * n].copy_from_slice(src);
                    pos[row * n + r] = (r - pad) as i64;
                }
            }
            // The batch-1 plan's later steps see every prefilled column (its prefill records no
            // pad flags), so all `len` of them are live here too.
            cols.live.push((0..n).map(|c| c >= pad).collect());
            cols.next_pos.push(len as i64);
        }
        let x = Tensor::f_cat(&rows, 0)?;
        let mask = Tensor::from_slice(&mask).view([b as i64, 1, n as i64, n as i64]).to_device(device);
        let pos = Tensor::from_slice(&pos).view([b as i64, n as i64]).to_device(device);
        let h = phi.forward_embeds(&x, Some(&mask), Some(&pos), Some(&mut cache))?;
        // 2. answers: a row feeds its tokens up to `<|eot|>` (or the budget, then `<|eot|>`), as
        // its batch-1 plan does, then dead columns until every row is done.
        let text_n = layout.text_vocab_size() as i64;
        let text_head = StepHead::NextToken { lo: 0, n: text_n };
        let eot = layout.eot() as i64;
        let mut answers: Vec<Vec<u32>> = vec![Vec::new(); b];
        let mut done: Vec<bool> = items.iter().map(|(ex, _)| ex.slots.answer.is_none()).collect();
        let mut tok = Vec::<i64>::try_from(phi.lm_head_columns(&h.narrow(1, n as i64 - 1, 1), 0, text_n)?.argmax(2, false).view([-1]).to_device(Device::Cpu))?;
        while done.iter().any(|d| !d) {
            let mut feed = vec![eot; b];
            let live: Vec<bool> = done.iter().map(|d| !d).collect();
            for row in (0..b).filter(|&r| live[r]) {
                let a = &mut answers[row];
                if a.len() < max_answer && a.last() != Some(&layout.eot()) {
                    a.push(tok[row] as u32);
                    feed[row] = tok[row];
                }
                done[row] = feed[row] == eot;
                calls[row] += 1;
            }
            let (pos, mask) = cols.chunk(1, &live, ChunkAttention::Causal, device)?;
            let ids = Tensor::from_slice(&feed).view([b as i64, 1]).to_device(device);
            let h = phi.forward_embeds(&phi.embed(&ids)?, Some(&mask), Some(&pos), Some(&mut cache))?;
            tok = Vec::<i64>::try_from(text_head.apply(phi, &h)?.view([-1]).to_device(Device::Cpu))?;
        }
        // 3. the seed frame, then each forecast frame from the previous step's output ids.
        let mut frame_ids: Vec<Vec<Tensor>> = (0..b).map(|_| Vec::new()).collect();
        if n_frames > 0 {
            let r = layout.dynamic_range();
            let frame_head = StepHead::NextFrame { sod: layout.sod() as i64, eod: layout.eod() as i64, codes_lo: r.start as i64, codes_n: (r.end - r.start) as i64 };
            let seeds: Vec<i64> = items.iter().flat_map(|(ex, _)| ex.sample.ids[ex.slots.future_frames[0].clone()].to_vec()).collect();
            let mut ids = Tensor::from_slice(&seeds).view([b as i64, frame_len as i64]).to_device(device);
            let live = vec![true; b];
            for k in 0..n_frames {
                let (pos, mask) = cols.chunk(frame_len, &live, ChunkAttention::Bidirectional, device)?;
                let h = phi.forward_embeds(&phi.embed(&ids)?, Some(&mask), Some(&pos), Some(&mut cache))?;
                ids = frame_head.apply(phi, &h)?;
                if k + 1 < n_frames {
                    for (row, f) in frame_ids.iter_mut().enumerate() {
                        f.push(ids.narrow(0, row as i64, 1).copy());
                    }
                }
            }
            calls.iter_mut().for_each(|c| *c += n_frames);
        }
        // 4. the action chunk, its queries at the last m positions.
        let (pos, mask) = cols.chunk(n_act, &vec![true; b], ChunkAttention::Causal, device)?;
        let acts = Tensor::full([b as i64, n_act as i64], layout.act() as i64, (Kind::Int64, device));
        let q_pos = Tensor::arange_start((n_act - m) as i64, n_act as i64, (Kind::Int64, device)).view([1, m as i64]).expand([b as i64, m as i64], false);
        let x = model.heads.fill_queries(&phi.embed(&acts)?, &q_pos)?;
        let h = phi.forward_embeds(&x, Some(&mask), Some(&pos), Some(&mut cache))?;
        let wp = model.heads.waypoints(&h, &q_pos)?.to_device(Device::Cpu);
        let o = wp.size()[2] as usize;
        let mut out = Vec::with_capacity(b);
        for (row, (answer, frames)) in answers.into_iter().zip(&frame_ids).enumerate() {
            let flat = Vec::<f32>::try_from(wp.get(row as i64).view([-1]))?;
            let waypoints = flat.chunks(o).map(|c| c.iter().map(|&v| v as f64).collect()).collect();
            out.push(PlanOutput { waypoints, answer, frames: codes_of(frames, layout)?, forward_calls: calls[row] + 1 });
        }
        Ok(out)
    })
}
