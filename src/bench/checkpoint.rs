//! `pwm bench checkpoint`: how long a save holds the training step, synchronous against
//! asynchronous (`checkpoint.async_save`), on the engine's own state.
//!
//! The state is what the engine saves for the PWM transformer of `--size` (paper: 1.49 B
//! parameters, bf16 weights plus the fp32 master weights and both fp32 AdamW moments, about
//! 21 GB): the model's variables adopted into a flat buffer, an AdamW over it, and
//! [`crate::engine::state::payload`]'s files, saved through the run's [`CheckpointStore`].
//! One line per mode, `async` first (it waits for the snapshot into host memory only; `write_s`
//! is when the background commit landed), then `sync` (the step loop waits for the whole save). The
//! first async save also pins its host buffers; `stall_s_first` and `stall_s` (the median
//! of the later ones, which reuse them) report both. Each committed checkpoint is removed
//! before the next save, so the disk holds at most two. The files go under `$TMPDIR`.

use super::{emit, merge, median, round, Ctx};
use crate::checkpoint::{AsyncSaver, CheckpointStore, SaveRequest};
use crate::dist::SingleProcess;
use crate::engine::state;
use crate::model::Phi;
use crate::optim::{default_decay_rule, AdamW, AdamWParams, FlatParams, SLOT_ALIGN};
use anyhow::{Context, Result};
use serde_json::json;
use std::time::Instant;
use tch::{nn, Kind};

pub fn run(ctx: &Ctx) -> Result<()> {
    let cfg = super::flops::model_config(ctx.size);
    tch::manual_seed(0);
    let mut vs = nn::VarStore::new(ctx.device);
    if ctx.kind != Kind::Float {
        vs.set_kind(ctx.kind);
    }
    let _model = Phi::new(&vs.root(), &cfg)?;
    let flat = FlatParams::adopt_padded(vs.variables().into_iter().collect(), default_decay_rule, 1, SLOT_ALIGN)?;
    let opt = AdamW::new(AdamWParams { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }, &flat.data, flat.decay_len, 0..flat.used_len(), false);
    // Under $TMPDIR (the disk being measured).
    let scratch = tempfile::tempdir().context("cannot make a scratch directory under $TMPDIR")?;
    let store = CheckpointStore::new(scratch.path(), 2);
    let comm = SingleProcess;
    let request = |step: u64| -> Result<SaveRequest<'static>> {
        Ok(SaveRequest { step, trainer: json!({ "step": step }), config_toml: "", files: state::payload(0, &flat, &opt, Vec::new(), false), rank_state: json!({}) })
    };
    let bytes: i64 = request(0)?.files.iter().flat_map(|f| f.tensors.iter()).map(|(_, t)| t.numel() as i64 * t.kind().elt_size_in_bytes() as i64).sum();
    let saves = ctx.steps.max(1) as u64;
    let fields = merge(ctx.base_fields(), json!({ "params": flat.param_count(), "state_bytes": bytes, "saves": saves, "dir": scratch.path().display().to_string() }));
    let remove = |dir: &std::path::Path| std::fs::remove_dir_all(dir).with_context(|| format!("cannot remove {}", dir.display()));

    // Asynchronous: the stall is the snapshot; the write goes on while "training" (here:
    // waiting) continues, and `finish` says when the commit landed.
    let mut saver = AsyncSaver::new(ctx.device);
    // As the trainer does: the host buffers are made (and pinned) on a background thread while
    // the first steps run; here the wait for them is timed apart, so the first save's stall is
    // what training sees after at least that many seconds of steps.
    let t0 = Instant::now();
    saver.prepare(&request(0)?.files)?;
    saver.adopt_prepared()?;
    let prepare_s = t0.elapsed().as_secs_f64();
    let (mut stalls, mut writes) = (Vec::new(), Vec::new());
    for step in 1..=saves + 1 {
        ctx.sync();
        let t0 = Instant::now();
        let (_, timing) = saver.start(&store, &comm, request(step)?)?;
        stalls.push(timing.stall_s);
        let dir = saver.finish(&store, &comm)?.context("the async save committed nothing")?;
        writes.push(t0.elapsed().as_secs_f64());
        remove(&dir)?;
    }
    let steady = median(&stalls[1..]);
    emit("checkpoint", &ctx.device_name, merge(fields.clone(), json!({
        "mode": "async",
        "stall_s": round(steady, 3),
        "stall_s_first": round(stalls[0], 3),
        "prepare_s": round(prepare_s, 3),
        "write_s": round(median(&writes[1..]), 3),
        "snapshot_gb_per_s": round(bytes as f64 / steady.max(1e-9) / 1e9, 3),
        "pinned": ctx.device.is_cuda(),
    })));
    // Synchronous: the step loop waits for the whole save. Second, so that a call cut short
    // (a paper-size save writes about 38 s to a lease's disk) has the asynchronous line.
    let mut sync_s = Vec::new();
    for step in 1..=saves {
        ctx.sync();
        let t0 = Instant::now();
        let dir = store.save(&comm, request(step)?)?;
        sync_s.push(t0.elapsed().as_secs_f64());
        remove(&dir)?;
    }
    let s = median(&sync_s);
    emit("checkpoint", &ctx.device_name, merge(fields, json!({ "mode": "sync", "stall_s": round(s, 3), "write_s": round(s, 3), "gb_per_s": round(bytes as f64 / s / 1e9, 3) })));
    Ok(())
}
