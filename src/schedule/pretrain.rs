//! Schedule 2: PWM pretraining on token shards (docs/MODEL.md §6). Next-frame video generation with
//! the Dynamic Focal Loss, mixed 3:1:1 by batch with image captioning and text language
//! modelling (loss weights 1.0 / 0.5 / 0.5).
//!
//! Data: one `video_clips` shard dataset (from `pwm tokenize`). Every task draws clips from it
//! with its own stream: video takes a random window of `clip_frames` frames (context frames once
//! every `context_every`), captioning a random frame's context codes and caption, text a random
//! caption. The last `eval_clips` clips are held out for evaluation.
//! Shapes: B batch, L sequence, V vocabulary.

use super::setup::{self, ClipShards, Placement};
use crate::config::Config;
use crate::data::loader::{Loader, LoaderSpec};
use crate::data::mix::TaskMix;
use crate::data::sampler::StreamPosition;
use crate::data::shards::{Record, ShardDataset};
use crate::runtime::splitmix64;
use crate::engine::{MicroBatch, Task};
use crate::loss::{dynamic_focal_loss, dynamic_focal_loss_at, shifted_cross_entropy_at, DflConfig};
use crate::model::{Phi, PhiConfig};
use crate::observe::MetricsSink;
use crate::sequence::{build_caption_sample, build_text_sample, build_video_sample, collate, Batch, Sample, VideoFrame, VideoSeqConfig};
use crate::text_tokenizer::TextTokenizer;
use crate::vocab::VocabLayout;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use tch::{nn, Device, Kind, Tensor};

/// `[data]` of the pretraining schedule.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainData {
    /// Token shards of `video_clips` (from `pwm tokenize`).
    pub shards: PathBuf,
    /// Frames per video sample (paper: 24 of the 40-frame clips).
    pub clip_frames: usize,
    /// A high-resolution context frame enters every this many frames (10 = once per second).
    pub context_every: usize,
    /// Clips held out (the last ones) for evaluation.
    pub eval_clips: usize,
    /// Batches prefetched per task stream.
    pub prefetch: usize,
}

impl Default for PretrainData {
    fn default() -> Self {
        Self { shards: PathBuf::from("checkpoints/shards/synthetic"), clip_frames: 24, context_every: 10, eval_clips: 8, prefetch: 2 }
    }
}

/// `[schedule]` of the pretraining schedule.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainSchedule {
    /// Batches of each task in one mix cycle (3:1:1).
    pub mix_video: u32,
    pub mix_caption: u32,
    pub mix_text: u32,
    /// Loss weights (1.0 / 0.5 / 0.5).
    pub weight_video: f64,
    pub weight_caption: f64,
    pub weight_text: f64,
    pub dfl: DflConfig,
}

impl Default for PretrainSchedule {
    fn default() -> Self {
        Self { mix_video: 3, mix_caption: 1, mix_text: 1, weight_video: 1.0, weight_caption: 0.5, weight_text: 0.5, dfl: DflConfig::default() }
    }
}

impl PretrainSchedule {
    /// Loss and DFL weights finite and not negative; a mix cycle with at least one batch.
    pub fn validate(&self, file: &str) -> Result<()> {
        use crate::config::limits::check_weight;
        for (key, w) in [
            ("schedule.weight_video", self.weight_video),
            ("schedule.weight_caption", self.weight_caption),
            ("schedule.weight_text", self.weight_text),
            ("schedule.dfl.alpha_changed", self.dfl.alpha_changed),
            ("schedule.dfl.beta_static", self.dfl.beta_static),
        ] {
            check_weight(file, key, w)?;
        }
        if self.mix_video + self.mix_caption + self.mix_text == 0 {
            bail!("config {file}: keys `schedule.mix_*`: the task mix needs at least one batch per cycle, got 0:0:0");
        }
        Ok(())
    }
}

/// The tasks of the pretraining mix. Their names label the losses (`metrics.jsonl`), the
/// evaluation metrics and the data streams in the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Objective {
    /// Next-frame video generation (the Dynamic Focal Loss).
    Video,
    /// Image captioning from a frame's context codes.
    Caption,
    /// Text-only language modelling.
    Text,
}

impl Objective {
    /// In the order of their data streams' seeds.
    pub const ALL: [Objective; 3] = [Objective::Video, Objective::Caption, Objective::Text];

    pub fn name(self) -> &'static str {
        match self {
            Objective::Video => "video",
            Objective::Caption => "caption",
            Objective::Text => "text",
        }
    }
}

/// Builds the sample of `task` from clip record `rec`; `draw` seeds the random window/frame.
fn make_sample(task: Objective, rec: &Record, layout: &VocabLayout, seq: &VideoSeqConfig, clip_frames: usize, text: &TextTokenizer, draw: u64) -> Result<Sample> {
    let ctx = rec["context"].ints()?;
    let dynamic = rec["dynamic"].ints()?;
    let captions: Vec<&str> = rec["captions"].text()?.lines().collect();
    let frames = captions.len();
    let pick = |n: usize| (splitmix64(draw) % n.max(1) as u64) as usize;
    let (nc, nd) = (seq.context_tokens, seq.dynamic_tokens);
    let codes = |v: &[i64], f: usize, n: usize| v[f * n..(f + 1) * n].iter().map(|&c| c as u32).collect::<Vec<u32>>();
    match task {
        Objective::Video => {
            let start = pick(frames - clip_frames + 1);
            let ctx_at = seq.context_frames(clip_frames);
            let fr: Vec<VideoFrame> = (0..clip_frames)
                .map(|i| VideoFrame { dynamic: codes(dynamic, start + i, nd), context: ctx_at.contains(&i).then(|| codes(ctx, start + i, nc)) })
                .collect();
            build_video_sample(layout, seq, &fr)
        }
        Objective::Caption => {
            let f = pick(frames);
            build_caption_sample(layout, &codes(ctx, f, nc), &text.encode(captions[f])?)
        }
        Objective::Text => build_text_sample(layout, &text.encode(captions[pick(frames)])?),
    }
}

/// PWM pretraining.
pub struct PretrainTask {
    vs: nn::VarStore,
    model: Phi,
    layout: VocabLayout,
    seq: VideoSeqConfig,
    sched: PretrainSchedule,
    data: PretrainData,
    dataset: Arc<ShardDataset>,
    text: Arc<TextTokenizer>,
    mix: TaskMix<Objective>,
    loaders: BTreeMap<Objective, Loader<Sample>>,
    n_train: u64,
    device: Device,
}

impl PretrainTask {
    pub fn new(cfg: &mut Config, at: Placement) -> Result<Self> {
        let file = cfg.source.display().to_string();
        let data: PretrainData = cfg.section("data")?;
        let sched: PretrainSchedule = cfg.section("schedule")?;
        let mut model_cfg: PhiConfig = cfg.section("model")?;
        let ClipShards { dataset, tokens, text, n_train } = ClipShards::open(&file, &data.shards, data.eval_clips)?;
        setup::fit_vocab(&file, &mut model_cfg, tokens.layout.total())?;
        if data.clip_frames == 0 || data.clip_frames > tokens.frames {
            bail!("config {file}: key `data.clip_frames` = {} must be in 1..={} (frames per clip in the shards)", data.clip_frames, tokens.frames);
        }
        let seq = VideoSeqConfig { context_tokens: tokens.context_tokens, dynamic_tokens: tokens.dynamic_tokens, context_every: data.context_every };
        setup::check_positions(&file, "video", seq.sequence_len(data.clip_frames), &model_cfg)?;
        model_cfg.validate().with_context(|| format!("config {file}"))?;
        sched.validate(&file)?;
        cfg.resolve_section("model", &model_cfg)?;
        cfg.resolve_section("data", &data)?;
        cfg.resolve_section("schedule", &sched)?;

        let (vs, model) = setup::seeded_var_store(cfg.run.seed, at, |root| Phi::new(root, &model_cfg))?;
        let layout = tokens.layout;
        let mix = TaskMix::new(&[(Objective::Video, sched.mix_video), (Objective::Caption, sched.mix_caption), (Objective::Text, sched.mix_text)])?;
        let mut loaders = BTreeMap::new();
        for (t, task) in Objective::ALL.into_iter().enumerate() {
            let (ds, layout, seq, text, frames) = (Arc::clone(&dataset), layout.clone(), seq.clone(), Arc::clone(&text), data.clip_frames);
            let seed = cfg.run.seed ^ ((t as u64 + 1) << 32);
            let sample = Arc::new(move |i: u64, pos: u64| make_sample(task, &ds.get(i)?, &layout, &seq, frames, &text, splitmix64(seed ^ pos)));
            let spec = LoaderSpec { len: n_train, seed, shuffle: true, batch: cfg.train.batch_size, rank: at.rank, world: at.world, prefetch: data.prefetch };
            loaders.insert(task, Loader::new(spec, sample)?);
        }
        Ok(Self { vs, model, layout, seq, sched, data, dataset, text, mix, loaders, n_train, device: at.device })
    }

    fn weight(&self, task: Objective) -> f64 {
        match task {
            Objective::Video => self.sched.weight_video,
            Objective::Caption => self.sched.weight_caption,
            Objective::Text => self.sched.weight_text,
        }
    }

    /// Loss of a collated batch of `task`, with `lm_head` applied at the supervised rows only
    /// (the frame codes of a video batch, the caption / text tokens of a language batch).
    fn loss(&self, task: Objective, b: &Batch) -> Result<Tensor> {
        let h_BLD = self.model.forward_embeds(&self.model.embed(&b.ids_BL)?, Some(&b.mask_B1LL), None, None)?;
        let lm_head = |h: &Tensor| self.model.lm_head(h);
        match task {
            Objective::Video => dynamic_focal_loss_at(&h_BLD, lm_head, &b.frame_rows, &self.sched.dfl),
            Objective::Caption | Objective::Text => shifted_cross_entropy_at(&h_BLD, lm_head, &b.text_rows),
        }
    }

    /// Held-out next-frame metrics: token accuracy vs the copy-previous-frame baseline, and
    /// accuracy on the tokens that changed.
    fn video_eval(&self) -> Result<BTreeMap<String, f64>> {
        let mut samples = Vec::new();
        for i in self.n_train..self.dataset.len() {
            samples.push(make_sample(Objective::Video, &self.dataset.get(i)?, &self.layout, &self.seq, self.data.clip_frames, &self.text, 0)?);
        }
        let b = collate(&samples, &self.layout, None, self.device)?;
        let logits = tch::no_grad(|| self.model.forward(&b.ids_BL, Some(&b.mask_B1LL)))?;
        let dyn_range = self.layout.dynamic_range();
        let (lo, n) = (dyn_range.start as i64, (dyn_range.end - dyn_range.start) as i64);
        // Predictions restricted to the dynamic codes, as generation is.
        let pred_BL = logits.narrow(2, lo, n).argmax(2, false) + lo;
        let labels = &b.frame_labels_BL;
        let is_code = labels.ge(lo).logical_and(&labels.lt(lo + n));
        let correct = pred_BL.eq_tensor(labels).logical_and(&is_code);
        let changed = is_code.logical_and(&b.unchanged_BL.logical_not());
        let count = |t: &Tensor| t.to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
        let (codes, changed_n) = (count(&is_code).max(1.0), count(&changed).max(1.0));
        let copy = count(&b.unchanged_BL.logical_and(&is_code));
        let loss = tch::no_grad(|| dynamic_focal_loss(&logits, labels, &b.unchanged_BL, &b.frame_code_BL, &self.sched.dfl))?.double_value(&[]);
        Ok(BTreeMap::from([
            ("video_token_acc".to_string(), count(&correct) / codes),
            ("video_copy_baseline_acc".to_string(), copy / codes),
            ("video_changed_token_acc".to_string(), count(&correct.logical_and(&changed)) / changed_n),
            ("video_dfl".to_string(), loss),
        ]))
    }

    fn text_eval(&self, task: Objective) -> Result<f64> {
        let mut samples = Vec::new();
        for i in self.n_train..self.dataset.len() {
            samples.push(make_sample(task, &self.dataset.get(i)?, &self.layout, &self.seq, self.data.clip_frames, &self.text, i)?);
        }
        let b = collate(&samples, &self.layout, None, self.device)?;
        Ok(tch::no_grad(|| self.loss(task, &b))?.double_value(&[]))
    }
}

impl Task for PretrainTask {
    fn named_parameters(&self) -> Vec<(String, Tensor)> {
        setup::parameters_of(&self.vs)
    }

    fn micro_batch(&mut self, _step: u64, _micro: usize) -> Result<MicroBatch> {
        let task = self.mix.next_task();
        let loader = self.loaders.get_mut(&task).expect("a loader per task");
        let samples = loader.next_batch()?;
        let data_wait_s = loader.take_wait();
        let b = collate(&samples, &self.layout, None, self.device)?;
        let tokens = samples.iter().map(|s| s.len() as u64).sum();
        let loss = self.loss(task, &b)?;
        let weighted = &loss * self.weight(task);
        Ok(MicroBatch { parts: vec![(task.name().to_string(), loss.detach())], loss: weighted, tokens, samples: samples.len() as u64, data_wait_s })
    }

    fn flops_per_token(&self) -> f64 {
        setup::dense_flops_per_token(&self.vs)
    }

    fn evaluate(&mut self, step: u64, sink: Option<&mut MetricsSink>) -> Result<BTreeMap<String, f64>> {
        let mut m = self.video_eval()?;
        m.insert("caption_loss".into(), self.text_eval(Objective::Caption)?);
        m.insert("text_loss".into(), self.text_eval(Objective::Text)?);
        if let Some(s) = sink {
            for (k, v) in &m {
                s.scalar(&format!("eval/{k}"), step, *v)?;
            }
        }
        Ok(m)
    }

    fn state(&self) -> serde_json::Value {
        let pos: BTreeMap<&str, StreamPosition> = self.loaders.iter().map(|(k, l)| (k.name(), l.position())).collect();
        serde_json::json!({ "mix_cursor": self.mix.cursor, "streams": pos })
    }

    fn load_state(&mut self, state: &serde_json::Value) -> Result<()> {
        self.mix.cursor = state["mix_cursor"].as_u64().context("pretraining state has no `mix_cursor`")?;
        for (task, l) in self.loaders.iter_mut() {
            let k = task.name();
            let pos: StreamPosition = serde_json::from_value(state["streams"][k].clone()).with_context(|| format!("pretraining state: stream `{k}`"))?;
            l.restore(pos);
        }
        Ok(())
    }
}
