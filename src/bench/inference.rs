//! `pwm bench forecast` and `pwm bench plan`: KV-cached inference at batch 1, timed; `plan`
//! then sweeps the batched planner's samples/s (`plan.batched`).
//!
//! Both reuse one [`Decoder`] across the timed calls, so on CUDA its decode steps are captured
//! as CUDA graphs during the warm-up and replayed in the timed calls (`cuda_graphs` in the JSON;
//! `PWM_CUDA_GRAPHS=0` runs them eagerly for comparison).
//!
//! - `forecast`: [`crate::forecast::forecast`] after a `--frames` (paper 24) frame history,
//!   greedy. One call with 1 forecast frame (prefill + the first frame, read from the
//!   prefill's logits) and one with 12 are timed; their difference over 11 is the cost of one
//!   more frame (one forward of its 30 tokens over the cache + argmax): `ms_per_frame` and
//!   `frames_per_s`. `step_ms` is the whole 12-frame call.
//! - `plan`: [`crate::planner::infer::plan`] on the nuScenes planning sequence: prefill (prompt,
//!   history, context frames, command and ego slots), a greedy answer, the seed frame and 10
//!   forecast frames (one forward each), then the action queries. For a fixed amount of work
//!   the answer is always 20 tokens: `<|endoftext|>` (eot) gets a −10⁴ lm_head bias, so greedy
//!   decoding never stops early, and the budget is 20 (34 forward calls in all).

use super::cuda_mem::MemProbe;
use super::flops::{forward_flops, layout, param_counts};
use super::training::{planner_model, planning_example, random_clip, NuscenesLayout, SEED};
use super::{emit, merge, round, time_steps, Ctx};
use crate::forecast::{forecast_len, forecast_with, Sampling};
use crate::planner::infer::{plan_len, plan_timed, plan_with, PlanPhases};
use crate::model::{Decoder, Phi};
use crate::planner::example::collate_examples;
use crate::sequence::VideoSeqConfig;
use anyhow::{bail, Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use tch::{nn, Kind, Tensor};

fn var_store(ctx: &Ctx) -> nn::VarStore {
    tch::manual_seed(SEED as i64);
    let mut vs = nn::VarStore::new(ctx.device);
    if ctx.kind != Kind::Float {
        vs.set_kind(ctx.kind);
    }
    vs
}

/// Frames forecast by the timed long call (the first comes from the prefill's logits).
const FORECAST_FRAMES: usize = 12;

pub fn forecast(ctx: &Ctx) -> Result<()> {
    let layout = layout(ctx.size);
    let cfg = ctx.model_config();
    let seq = VideoSeqConfig::default();
    let frames = ctx.frames.unwrap_or(24);
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let history = random_clip(&mut rng, &layout, &seq, frames);
    let vs = var_store(ctx);
    let model = Phi::new(&vs.root(), &cfg)?;
    model.pack_for_inference()?;
    let named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    let (params, matmul_params) = param_counts(&named);
    let prefix_len = seq.sequence_len(frames) as i64;
    let frame_len = (seq.dynamic_tokens + 2) as i64;
    let mut probe = MemProbe::start(ctx.device);
    // One decoder for every call: its CUDA graph of the frame step is captured in the warm-up.
    let mut decoder = Decoder::new(&model, forecast_len(&layout, &seq, &history, FORECAST_FRAMES)?)?;
    let mut calls = (0, 0);
    let short = time_steps(ctx, "1-frame", Some(&mut probe), || {
        calls.0 = forecast_with(&mut decoder, &layout, &seq, &history, 1, Sampling::Greedy)?.forward_calls;
        Ok(())
    })?;
    let long = time_steps(ctx, "12-frames", None, || {
        calls.1 = forecast_with(&mut decoder, &layout, &seq, &history, FORECAST_FRAMES, Sampling::Greedy)?.forward_calls;
        Ok(())
    })?;
    let extra_frames = (FORECAST_FRAMES - 1) as f64;
    let ms_per_frame = ((long.median() - short.median()) / extra_frames).max(1e-6);
    let frames_per_s = 1e3 / ms_per_frame;
    // One more frame: 30 tokens over (on average) the prefix plus half the forecast.
    let avg_keys = prefix_len as f64 + frame_len as f64 * (FORECAST_FRAMES as f64 / 2.0);
    let tflops = forward_flops(&cfg, matmul_params, frame_len as f64, avg_keys) / (ms_per_frame / 1e3) / 1e12;
    let line = json!({
            "batch": 1,
            "seq_len": prefix_len + frame_len * (FORECAST_FRAMES as i64 - 1),
            "params": params,
            "history_frames": frames,
            "history_tokens": prefix_len,
            "forecast_frames": FORECAST_FRAMES,
            "frame_tokens": frame_len,
            "forward_calls": calls.1,
            "step_ms": round(long.median(), 3),
            "prefill_ms": round(short.median(), 3),
            "ms_per_frame": round(ms_per_frame, 4),
            "frames_per_s": round(frames_per_s, 2),
            "frames_per_s_end_to_end": round(FORECAST_FRAMES as f64 / (long.median() / 1e3), 2),
            "tokens_per_s": round(frames_per_s * frame_len as f64, 1),
            "tflops": round(tflops, 4),
            "mfu": ctx.peak_tflops().map(|p| round(tflops / p, 5)),
            "steps": ctx.steps,
            "warmup": ctx.warmup,
            "sampling": "greedy",
    });
    emit("forecast", &ctx.device_name, merge(merge(merge(ctx.transformer_fields(), line), decode_switches(ctx, &decoder)), probe.finish()));
    if calls.0 != 1 || calls.1 != FORECAST_FRAMES {
        bail!("forecast made {} and {} forward calls, expected 1 and {FORECAST_FRAMES}", calls.0, calls.1);
    }
    Ok(())
}

/// Greedy answer tokens of the timed plan (docs/MODEL.md §7 allows up to 30; the reference does 20).
const ANSWER_TOKENS: usize = 20;

pub fn plan(ctx: &Ctx) -> Result<()> {
    let layout = layout(ctx.size);
    let cfg = ctx.model_config();
    let nl = NuscenesLayout::default();
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let ex = planning_example(&mut rng, &layout, &nl, 0)?;
    let pb = collate_examples(std::slice::from_ref(&ex), &layout, 2, ctx.device)?;
    let vs = var_store(ctx);
    let model = planner_model(&vs, &cfg, ctx.size, &nl, &layout)?;
    model.phi.pack_for_inference()?;
    let named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    let (params, matmul_params) = param_counts(&named);
    // Fixed work: greedy decoding never picks eot, so the answer is always ANSWER_TOKENS long.
    let vars = vs.variables();
    let bias = vars.get("lm_head.bias").context("the planner has no lm_head.bias")?;
    tch::no_grad(|| {
        let _ = bias.narrow(0, layout.eot() as i64, 1).fill_(-1e4);
    });
    let mut probe = MemProbe::start(ctx.device);
    // One decoder for every call: its text-step and frame-step graphs are captured in the warm-up.
    let mut decoder = Decoder::new(&model.phi, plan_len(&ex, ANSWER_TOKENS) as i64)?;
    let mut out = None;
    let timing = time_steps(ctx, "plan", Some(&mut probe), || {
        out = Some(plan_with(&mut decoder, &model, &layout, &ex, &pb, ANSWER_TOKENS)?);
        Ok(())
    })?;
    let out = out.context("no plan was run")?;
    // Where a plan's time goes: a few more plans with a device sync after each part (the
    // measured ones above have none); the median of each part.
    let mut parts = Vec::new();
    for _ in 0..ctx.steps.clamp(1, 3) {
        let mut p = PlanPhases::default();
        let _ = plan_timed(&mut decoder, &model, &layout, &ex, &pb, ANSWER_TOKENS, Some(&mut p))?;
        parts.push(p);
    }
    let median = |f: fn(&PlanPhases) -> f64| {
        let mut v: Vec<f64> = parts.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        round(v[v.len() / 2], 3)
    };
    let phases = json!({
        "prefill": median(|p| p.prefill_ms),
        "answer": median(|p| p.answer_ms),
        "frames": median(|p| p.frames_ms),
        "actions": median(|p| p.actions_ms),
    });
    if out.answer.len() != ANSWER_TOKENS || out.waypoints.len() != nl.waypoints {
        bail!("plan produced {} answer tokens and {} waypoints, expected {ANSWER_TOKENS} and {}", out.answer.len(), out.waypoints.len(), nl.waypoints);
    }
    let slots = &ex.slots;
    let prefill = slots.answer.as_ref().map_or(0, |a| a.start + 1);
    let frame_len = slots.future_frames.first().map_or(0, |f| f.len());
    let processed = prefill + ANSWER_TOKENS + 1 + frame_len * slots.future_frames.len() + nl.num_act;
    // Keys: the prefill attends over half of itself on average; every later token over about
    // the prefill plus half of what follows.
    let (p, rest) = (prefill as f64, (processed - prefill) as f64);
    let flops = forward_flops(&cfg, matmul_params, p, p / 2.0) + forward_flops(&cfg, matmul_params, rest, p + rest / 2.0);
    let latency = timing.median();
    let tflops = flops / (latency / 1e3) / 1e12;
    let line = json!({
        "batch": 1,
        "seq_len": ex.sample.len(),
        "params": params,
        "prefill_tokens": prefill,
        "answer_tokens": out.answer.len(),
        "forecast_frames": out.frames.len(),
        "future_frames": slots.future_frames.len(),
        "waypoints": out.waypoints.len(),
        "forward_calls": out.forward_calls,
        "tokens_processed": processed,
        "step_ms": round(latency, 3),
        "latency_ms": round(latency, 3),
        "latency_ms_min": round(timing.min(), 3),
        "latency_ms_max": round(timing.max(), 3),
        "tokens_per_s": round(processed as f64 / (latency / 1e3), 1),
        "tflops": round(tflops, 4),
        "mfu": ctx.peak_tflops().map(|p| round(tflops / p, 5)),
        "steps": ctx.steps,
        "warmup": ctx.warmup,
        "weights": "random (seeded); eot suppressed for a fixed-length answer",
        "phases_ms": phases,
    });
    emit("plan", &ctx.device_name, merge(merge(merge(ctx.transformer_fields(), line), decode_switches(ctx, &decoder)), probe.finish()));
    plan_batched(ctx, &model, &layout, &nl, 1e3 / latency)
}

/// Batches of the batched planner's sweep: `--batch B` alone, else a doubling range that
/// reaches what a paper-size card holds (32 plans of 1.3k tokens keep 9 GB of KV cache).
fn plan_batches(ctx: &Ctx) -> Vec<usize> {
    match (ctx.batch, ctx.size) {
        (Some(b), _) => vec![b as usize],
        (None, super::Size::Paper) if ctx.device.is_cuda() => vec![4, 16, 32, 64],
        _ => vec![2, 4, 8],
    }
}

/// `plan.batched`: samples/s of [`crate::planner::batched::plan_batch`] (what `pwm plan` and
/// `pwm eval` run with `plan.batch_size` / `eval.batch_size` > 1) at each batch of the sweep,
/// on distinct examples of the same shape, beside the batch-1 CUDA-graph loop's rate; the
/// fastest batch is marked `best`.
fn plan_batched(ctx: &Ctx, model: &crate::planner::PlannerModel, layout: &crate::vocab::VocabLayout, nl: &NuscenesLayout, batch1_samples_per_s: f64) -> Result<()> {
    let mut rates = Vec::new();
    for b in plan_batches(ctx) {
        let mut rng = ChaCha8Rng::seed_from_u64(SEED + b as u64);
        let exs = (0..b as u64).map(|i| planning_example(&mut rng, layout, nl, i)).collect::<Result<Vec<_>>>()?;
        let pbs = exs.iter().map(|ex| collate_examples(std::slice::from_ref(ex), layout, 2, ctx.device)).collect::<Result<Vec<_>>>()?;
        let items: Vec<_> = exs.iter().zip(&pbs).collect();
        let mut probe = MemProbe::start(ctx.device);
        // A batched plan is b plans' work: fewer timed repeats keep the sweep short.
        let short = Ctx { steps: ctx.steps.clamp(1, 5), warmup: ctx.warmup.min(1), profile: None, ..ctx.clone() };
        let mut planned = 0;
        let timing = time_steps(&short, &format!("batch-{b}"), Some(&mut probe), || {
            planned = crate::planner::batched::plan_batch(model, layout, &items, ANSWER_TOKENS)?.len();
            Ok(())
        })?;
        if planned != b {
            bail!("batched planning returned {planned} plans for a batch of {b}");
        }
        let ms = timing.median();
        rates.push((b, b as f64 / (ms / 1e3)));
        let line = json!({
            "batch": b,
            "step_ms": round(ms, 3),
            "samples_per_s": round(b as f64 / (ms / 1e3), 3),
            "batch1_samples_per_s": round(batch1_samples_per_s, 3),
            "speedup_vs_batch1": round(b as f64 / (ms / 1e3) / batch1_samples_per_s, 3),
            "answer_tokens": ANSWER_TOKENS,
            "steps": short.steps,
            "warmup": short.warmup,
        });
        emit("plan.batched", &ctx.device_name, merge(merge(ctx.transformer_fields(), line), probe.finish()));
    }
    if let Some(&(b, rate)) = rates.iter().max_by(|x, y| x.1.total_cmp(&y.1)) {
        emit("plan.batched", &ctx.device_name, merge(ctx.base_fields(), json!({ "best": true, "batch": b, "samples_per_s": round(rate, 3), "batch1_samples_per_s": round(batch1_samples_per_s, 3) })));
    }
    Ok(())
}

/// The decode loop's A/B switches as a bench line records them (`benches/record.py` files each
/// non-default one as a variant): CUDA graphs, the packed projections, and the decode kernels
/// that take effect on the context's device.
fn decode_switches(ctx: &Ctx, decoder: &Decoder) -> serde_json::Value {
    use crate::runtime::{decode_attention, fused_ops, greedy_head, row_gemv};
    let fused = fused_ops::fused_available(ctx.device);
    // What a decode step (no gradient recorded) runs, not how the weights lie.
    let packed = tch::no_grad(|| decoder.model().runs_packed_gemms());
    json!({
        "cuda_graphs": decoder.uses_graphs(),
        "qkv_packed": packed.qkv,
        "mlp_packed": packed.inputs,
        "output_packed": packed.outputs,
        "decode_kernel": decode_attention::enabled(ctx.device),
        "decode_mma": decode_attention::enabled(ctx.device) && decode_attention::tensor_cores_enabled(),
        "decode_one_row": decode_attention::enabled(ctx.device) && decode_attention::one_row_enabled(),
        "decode_qkv": fused_ops::qkv_decode_enabled() && fused,
        "residual_norm": fused_ops::residual_norm_enabled() && fused,
        "greedy_head": greedy_head::enabled(ctx.device),
        // the packed GEMMs of one-row steps on the few-row GEMM kernel
        "row_gemv": row_gemv::enabled(ctx.device) && packed.qkv,
        "row_mma": row_gemv::mma_enabled(ctx.device) && packed.qkv,
        "decode_gelu": crate::model::block::decode_gelu_enabled() && packed.outputs && fused_ops::qkv_decode_enabled() && fused,
        // the prefill through the training attention kernel instead of the masked SDPA
        "prefill_spans": decoder.model().prefills_through_spans(),
    })
}
