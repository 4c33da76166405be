//! Schedule 2: PWM pretraining on token shards (docs/MODEL.md §6). Next-frame video generation with
//! the Dynamic Focal Loss, mixed 3:1:1 by batch with image captioning and text language
//! modelling (loss weights 1.0 / 0.5 / 0.5).
//!
//! Data: three streams, each with its own shards, cursor and epoch
//! ([`super::pretrain_streams`]): video takes a random window of `clip_frames` frames of the
//! `video_clips` shards (context frames once every `context_every`); captioning reads
//! `captions` shards and text `text` shards, or, when those are not given, a random frame's
//! context codes and caption of a clip and a random caption. The last `eval_clips` clips and
//! the last `eval_records` records of each language shard set are held out for evaluation.
//! Shapes: B batch, L sequence, V vocabulary.

use super::pretrain_streams::{open_language, SampleShape, Source, Stream};
use super::setup::{self, ClipShards, Placement};
use crate::config::Config;
use crate::data::loader::{Loader, LoaderSpec};
use crate::data::mix::TaskMix;
use crate::data::language_shards::{CAPTIONS, TEXT};
use crate::data::sampler::StreamPosition;
use crate::runtime::splitmix64;
use crate::engine::{MicroBatch, Task};
use crate::loss::{dynamic_focal_loss, dynamic_focal_loss_at, shifted_cross_entropy_at, DflConfig};
use crate::model::{Phi, PhiConfig};
use crate::observe::MetricsSink;
use crate::sequence::{collate, Batch, Sample, VideoSeqConfig};
use crate::vocab::VocabLayout;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use tch::{nn, Device, Kind, Tensor};
use tracing::info;

/// `[data]` of the pretraining schedule.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainData {
    /// Token shards of `video_clips` (from `pwm tokenize`).
    pub shards: PathBuf,
    /// Token shards of `captions` (from `pwm data captions --like <shards>`) for the captioning
    /// task; empty = the clips' own frames and captions.
    pub caption_shards: PathBuf,
    /// Token shards of `text` (from `pwm data text`) for the text task; empty = the clips'
    /// captions.
    pub text_shards: PathBuf,
    /// Frames per video sample (paper: 24 of the 40-frame clips).
    pub clip_frames: usize,
    /// A high-resolution context frame enters every this many frames (10 = once per second).
    pub context_every: usize,
    /// Clips held out (the last ones) for evaluation.
    pub eval_clips: usize,
    /// Records held out (the last ones) of each of `caption_shards` and `text_shards`.
    pub eval_records: usize,
    /// Batches prefetched per task stream.
    pub prefetch: usize,
}

impl Default for PretrainData {
    fn default() -> Self {
        Self {
            shards: PathBuf::from("checkpoints/shards/synthetic"),
            caption_shards: PathBuf::new(),
            text_shards: PathBuf::new(),
            clip_frames: 24,
            context_every: 10,
            eval_clips: 8,
            eval_records: 8,
            prefetch: 2,
        }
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

/// Each task's stream: video from the clips; captioning and text from their own shards when
/// `data.caption_shards` / `data.text_shards` are set, else from the clips (and the log says so).
fn open_streams(file: &str, data: &PretrainData, clips: &ClipShards, model: &PhiConfig) -> Result<BTreeMap<Objective, Stream>> {
    let from_clips = Stream { source: Source::Clips(Arc::clone(&clips.dataset)), n_train: clips.n_train };
    let mut streams = BTreeMap::from([(Objective::Video, from_clips.clone())]);
    for (task, key, dir, kind) in [(Objective::Caption, "caption_shards", &data.caption_shards, CAPTIONS), (Objective::Text, "text_shards", &data.text_shards, TEXT)] {
        let stream = if dir.as_os_str().is_empty() {
            info!("data.{key} is not set: the `{}` task reads the video clips' own captions", task.name());
            from_clips.clone()
        } else {
            open_language(file, key, dir, kind, clips, data.eval_records, model)?
        };
        streams.insert(task, stream);
    }
    Ok(streams)
}

/// PWM pretraining.
pub struct PretrainTask {
    vs: nn::VarStore,
    model: Phi,
    layout: VocabLayout,
    shape: SampleShape,
    sched: PretrainSchedule,
    /// Each task's stream.
    streams: BTreeMap<Objective, Stream>,
    mix: TaskMix<Objective>,
    loaders: BTreeMap<Objective, Loader<Sample>>,
    device: Device,
}

impl PretrainTask {
    pub fn new(cfg: &mut Config, at: Placement) -> Result<Self> {
        let file = cfg.source.display().to_string();
        let data: PretrainData = cfg.section("data")?;
        let sched: PretrainSchedule = cfg.section("schedule")?;
        let mut model_cfg: PhiConfig = cfg.section("model")?;
        let clips = ClipShards::open(&file, &data.shards, data.eval_clips)?;
        let tokens = clips.tokens.clone();
        setup::fit_vocab(&file, &mut model_cfg, tokens.layout.total())?;
        if data.clip_frames == 0 || data.clip_frames > tokens.frames {
            bail!("config {file}: key `data.clip_frames` = {} must be in 1..={} (frames per clip in the shards)", data.clip_frames, tokens.frames);
        }
        let seq = VideoSeqConfig { context_tokens: tokens.context_tokens, dynamic_tokens: tokens.dynamic_tokens, context_every: data.context_every };
        // Codes made with the context the sequence carries agree with it only on the same grid.
        if let Some(every) = tokens.carried_context_every.filter(|&e| e != data.context_every) {
            bail!("config {file}: key `data.context_every` = {} differs from the {every} the shards in {} were tokenized with (their dynamic codes use that context); set it to {every}", data.context_every, data.shards.display());
        }
        setup::check_positions(&file, "video", seq.sequence_len(data.clip_frames), &model_cfg)?;
        let streams = open_streams(&file, &data, &clips, &model_cfg)?;
        model_cfg.validate().with_context(|| format!("config {file}"))?;
        sched.validate(&file)?;
        cfg.resolve_section("model", &model_cfg)?;
        cfg.resolve_section("data", &data)?;
        cfg.resolve_section("schedule", &sched)?;

        let (vs, model) = setup::seeded_var_store(cfg.run.seed, at, |root| Phi::new(root, &model_cfg))?;
        let layout = tokens.layout;
        let shape = SampleShape { layout, seq, clip_frames: data.clip_frames, start_every: tokens.carried_context_every.unwrap_or(1), text: Arc::clone(&clips.text) };
        let mix = TaskMix::new(&[(Objective::Video, sched.mix_video), (Objective::Caption, sched.mix_caption), (Objective::Text, sched.mix_text)])?;
        let ratio = format!("{}:{}:{}", sched.mix_video, sched.mix_caption, sched.mix_text);
        let mut loaders = BTreeMap::new();
        for (t, task) in Objective::ALL.into_iter().enumerate() {
            let (stream, shape) = (streams[&task].clone(), shape.clone());
            info!("pretraining stream `{}` ({ratio} video:caption:text): {}", task.name(), stream.describe());
            let seed = cfg.run.seed ^ ((t as u64 + 1) << 32);
            let sample = Arc::new(move |i: u64, pos: u64| stream.sample(task, i, &shape, splitmix64(seed ^ pos)));
            let spec = LoaderSpec { len: streams[&task].n_train, seed, shuffle: true, batch: cfg.train.batch_size, rank: at.rank, world: at.world, prefetch: data.prefetch };
            loaders.insert(task, Loader::new(spec, sample)?);
        }
        Ok(Self { vs, model, layout, shape, sched, streams, mix, loaders, device: at.device })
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
        let h_BLD = self.model.forward_batch(&self.model.embed(&b.ids_BL)?, &b.mask_B1LL, b.prefix.as_ref())?;
        let lm_head = |h: &Tensor| self.model.lm_head(h);
        match task {
            Objective::Video => dynamic_focal_loss_at(&h_BLD, lm_head, &b.frame_rows, &self.sched.dfl),
            Objective::Caption | Objective::Text => shifted_cross_entropy_at(&h_BLD, lm_head, &b.text_rows),
        }
    }

    /// Held-out next-frame metrics: token accuracy vs the copy-previous-frame baseline, and
    /// accuracy on the tokens that changed.
    fn video_eval(&self) -> Result<BTreeMap<String, f64>> {
        let stream = &self.streams[&Objective::Video];
        let samples = stream.eval_range().map(|i| stream.sample(Objective::Video, i, &self.shape, 0)).collect::<Result<Vec<_>>>()?;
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
        let stream = &self.streams[&task];
        let samples = stream.eval_range().map(|i| stream.sample(task, i, &self.shape, i)).collect::<Result<Vec<_>>>()?;
        let b = collate(&samples, &self.layout, None, self.device)?;
        Ok(tch::no_grad(|| self.loss(task, &b))?.double_value(&[]))
    }
}

impl Task for PretrainTask {
    fn named_parameters(&self) -> Vec<(String, Tensor)> {
        setup::parameters_of(&self.vs)
    }

    /// Every objective of the mix is one pass of the model; evaluation comes after a join.
    fn overlappable_layers(&self) -> Option<usize> {
        Some(self.model.config().num_layers.max(0) as usize)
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

    /// Per stream: the cursor (samples consumed by all ranks together, so a run resumes on any
    /// world size), the epoch it is in, and the training records it cycles over.
    fn state(&self) -> serde_json::Value {
        let pos: BTreeMap<&str, serde_json::Value> = self
            .loaders
            .iter()
            .map(|(k, l)| {
                let (p, records) = (l.position(), self.streams[k].n_train);
                (k.name(), serde_json::json!({ "cursor": p.cursor, "epoch": p.epoch(records), "records": records }))
            })
            .collect();
        serde_json::json!({ "mix_cursor": self.mix.cursor, "streams": pos })
    }

    fn load_state(&mut self, state: &serde_json::Value) -> Result<()> {
        self.mix.cursor = state["mix_cursor"].as_u64().context("pretraining state has no `mix_cursor`")?;
        for (task, l) in self.loaders.iter_mut() {
            let k = task.name();
            let saved = &state["streams"][k];
            let pos: StreamPosition = serde_json::from_value(saved.clone()).with_context(|| format!("pretraining state: stream `{k}`"))?;
            // Checkpoints before the streams had their own shards do not record their size.
            let records = self.streams[task].n_train;
            if let Some(was) = saved["records"].as_u64().filter(|&was| was != records) {
                bail!("pretraining state: stream `{k}` cycled over {was} training records, its shards now give {records} ({}); resuming would read other data", self.streams[task].describe());
            }
            l.restore(pos);
        }
        Ok(())
    }
}
