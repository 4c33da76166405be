//! One fine-tuning example from a token-shard clip: the planning sequence of docs/MODEL.md §7 built
//! by [`build_planning_sample`] around a current frame, with its command, ego vector and
//! waypoint targets; and the batch tensors the heads and the losses need.
//!
//! Legend: B batch, L tokens, M waypoints, O values per waypoint, E ego values.

use super::config::{FinetuneData, FinetuneSchedule, PlanningStyle, TextTask};
use crate::data::ego::{ego_status_13_of, navsim_ego_8_of, EgoRow};
use super::heads::SlotTensors;
use crate::data::clips::{meta_count, ClipTokens};
use crate::data::shards::{Record, ShardDataset};
use crate::sequence::planning::{build_planning_sample, PlanningInput, PlanningSlots};
use crate::sequence::{collate, Batch, Sample};
use crate::text_tokenizer::TextTokenizer;
use crate::vocab::VocabLayout;
use anyhow::{anyhow, bail, Context, Result};
use tch::{Device, Kind, Tensor};

/// A built example.
#[derive(Debug, Clone)]
pub struct PlanningExample {
    pub sample: Sample,
    pub slots: PlanningSlots,
    /// Clip index in the shards and its current frame.
    pub clip: u64,
    pub current: usize,
    pub command: u8,
    pub ego: Vec<f32>,
    /// Waypoint targets `[M, O]` flattened, and which waypoints are valid.
    pub target: Vec<f32>,
    pub target_valid: Vec<bool>,
}

/// The answer text of a synthetic caption for a text task. Captions read
/// "<road and light>; <other road users>; the ego vehicle <move>."
pub fn answer_text(caption: &str, task: TextTask) -> Option<String> {
    let (scene, action) = match caption.rfind("; the ego vehicle ") {
        Some(i) => (&caption[..i], &caption[i + 2..]),
        None => (caption, caption),
    };
    match task {
        TextTask::None => None,
        TextTask::Scene => Some(scene.trim_end_matches('.').to_string()),
        TextTask::Action => Some(action.trim_end_matches('.').to_string()),
    }
}

/// What the shards say about their tokens and planning truth.
#[derive(Debug, Clone)]
pub struct ShardFacts {
    pub layout: VocabLayout,
    pub frames: usize,
    pub context_tokens: usize,
    pub dynamic_tokens: usize,
    pub fps: usize,
    pub waypoints: usize,
    /// Real planning shards (nuScenes, NAVSIM): each record is one packed sample whose only
    /// current frame is this one, with its ego vector (`ego_status`) and scoring truth (`truth`)
    /// stored (src/tokenize/planning.rs). `None` for synthetic clips.
    pub real: Option<RealSampleFacts>,
}

/// What real planning shards say about their samples (shard meta `planning_sample`).
#[derive(Debug, Clone)]
pub struct RealSampleFacts {
    pub current_frame: usize,
    /// `nuscenes` or `navsim`.
    pub style: String,
    pub ego_status_dim: usize,
}

impl ShardFacts {
    pub fn of(ds: &ShardDataset) -> Result<Self> {
        let tokens = ClipTokens::of(ds)?;
        if !ds.index.fields.iter().any(|f| f.name == "waypoints") {
            bail!("{}: these shards hold no planning truth (`waypoints`): fine-tuning needs shards tokenised from the synthetic world, nuScenes or NAVSIM (pwm tokenize with data.source = \"synthetic\", \"nuscenes\" or \"navsim\")", ds.dir.display());
        }
        let ps = &ds.index.meta["planning_sample"];
        let real = if ps.is_null() {
            None
        } else {
            let count = |k: &str| ps[k].as_u64().map(|v| v as usize).ok_or_else(|| anyhow!("{}: shard meta `planning_sample` has no `{k}`", ds.dir.display()));
            Some(RealSampleFacts { current_frame: count("current_frame")?, style: ps["style"].as_str().unwrap_or_default().to_string(), ego_status_dim: count("ego_status_dim")? })
        };
        Ok(Self {
            layout: tokens.layout,
            frames: tokens.frames,
            context_tokens: tokens.context_tokens,
            dynamic_tokens: tokens.dynamic_tokens,
            fps: meta_count(ds, "fps")?,
            waypoints: meta_count(ds, "future_waypoints")?,
            real,
        })
    }

    /// Checks that a fine-tuning `[data]` fits real planning shards: the ego vector of its style,
    /// and history / future frames inside the packed sample around its one current frame.
    pub fn check_data(&self, data: &FinetuneData, file: &str) -> Result<()> {
        let Some(r) = &self.real else { return Ok(()) };
        if data.style.ego_dim() != r.ego_status_dim {
            bail!(
                "config {file}: data.style = \"{}\" needs a {}-value ego vector, the shards ({} samples) hold {}-value ones; set data.style = {:?}",
                format!("{:?}", data.style).to_lowercase(), data.style.ego_dim(), r.style, r.ego_status_dim, r.style
            );
        }
        let after = self.frames - 1 - r.current_frame;
        if data.history_frames * data.history_stride > r.current_frame || data.frames_after() > after {
            bail!(
                "config {file}: {} history frames × stride {} and {} future frames × stride {} do not fit the shards' packed samples ({} frames before the current one, {after} after; strides count packed frames)",
                data.history_frames, data.history_stride, data.future_frames, data.future_stride, r.current_frame
            );
        }
        Ok(())
    }
}

/// Checks the planning truth of every record before training or evaluation reads any: `ego`
/// finite, valid `waypoints` finite, each frame's `command` one the heads know. A bad value
/// would otherwise train on NaN or index past the command embedding; the error names the shard
/// file, the record and the frame.
pub fn validate_planning_records(ds: &ShardDataset) -> Result<()> {
    let commands = 0..super::heads::NUM_COMMANDS;
    for i in 0..ds.len() {
        let rec = ds.get(i)?;
        let at = || ds.describe_record(i);
        if let Some(e) = rec.get("ego_status") {
            if let Some(k) = e.floats()?.iter().position(|v| !v.is_finite()) {
                bail!("{}: field `ego_status` holds a non-finite value at entry {k}", at());
            }
        } else if let Some(k) = rec.get("ego").ok_or_else(|| anyhow!("{}: no field `ego` or `ego_status`", at()))?.floats()?.iter().position(|v| !v.is_finite()) {
            bail!("{}: field `ego` holds a non-finite value at frame {}", at(), k / crate::data::ego::EGO_FIELDS);
        }
        let (wps, valid) = (rec["waypoints"].floats()?, rec["waypoint_valid"].ints()?);
        if let Some(k) = (0..valid.len()).find(|&k| valid[k] != 0 && wps[k * 3..k * 3 + 3].iter().any(|v| !v.is_finite())) {
            bail!("{}: field `waypoints` holds a non-finite valid waypoint (entry {k})", at());
        }
        if let Some((t, c)) = rec["command"].ints()?.iter().enumerate().find(|(_, c)| !commands.contains(*c)) {
            bail!("{}: field `command` is {c} at frame {t}, expected 0..{} (left, straight, right)", at(), commands.end);
        }
    }
    Ok(())
}

/// Builds examples from clip records.
#[derive(Debug, Clone)]
pub struct ExampleBuilder {
    pub facts: ShardFacts,
    pub data: FinetuneData,
    pub sched: FinetuneSchedule,
    prompt: Vec<u32>,
}

impl ExampleBuilder {
    pub fn new(facts: ShardFacts, data: FinetuneData, sched: FinetuneSchedule, text: &TextTokenizer) -> Result<Self> {
        let prompt = text.encode(&data.system_prompt).context("encoding data.system_prompt")?;
        Ok(Self { facts, data, sched, prompt })
    }

    /// Values per waypoint.
    pub fn waypoint_dim(&self) -> usize {
        self.data.style.waypoint_dim()
    }

    /// The current frame used for evaluation: the first frame with a full history. It does
    /// not depend on the future block, so the forecasting ablations (`data.future_frames`) are
    /// scored on the same cases.
    pub fn eval_current(&self) -> usize {
        match &self.facts.real {
            Some(r) => r.current_frame,
            None => self.data.current_range(self.facts.frames).start,
        }
    }

    /// The current frame of training draw `draw` (uniform over the valid range; a real
    /// planning sample has one).
    pub fn train_current(&self, draw: u64) -> usize {
        if let Some(r) = &self.facts.real {
            return r.current_frame;
        }
        let r = self.data.current_range(self.facts.frames);
        r.start + (draw % (r.end - r.start).max(1) as u64) as usize
    }

    /// The ego vector of frame `t` of a record.
    pub fn ego_vector(&self, rec: &Record, t: usize, command: u8) -> Result<Vec<f32>> {
        if let Some(e) = rec.get("ego_status") {
            // Real samples store the dataset's own vector of the style (checked at set-up).
            return Ok(e.floats()?.to_vec());
        }
        let ego = rec["ego"].floats()?;
        let now = EgoRow::from_field(ego, t);
        Ok(match self.data.style {
            PlanningStyle::Nuscenes => {
                let back = self.facts.fps / 2;
                let earlier = (t >= back).then(|| EgoRow::from_field(ego, t - back));
                ego_status_13_of(&now, earlier.as_ref(), command).to_vec()
            }
            PlanningStyle::Navsim => navsim_ego_8_of(&now, command).to_vec(),
        })
    }

    /// Builds the example of clip `clip` at current frame `t`; `text` encodes the answer.
    pub fn build(&self, rec: &Record, clip: u64, t: usize, text: &TextTokenizer) -> Result<PlanningExample> {
        self.build_with(rec, clip, t, text, None)
    }

    /// [`Self::build`] with the planner's own output in place of the ground truth: its answer
    /// text and its forecast frames (the seed frame stays the recorded one), i.e. the sequence
    /// the KV-cached planning loop attended over.
    pub fn build_with(&self, rec: &Record, clip: u64, t: usize, text: &TextTokenizer, generated: Option<&Generated>) -> Result<PlanningExample> {
        let (nc, nd) = (self.facts.context_tokens, self.facts.dynamic_tokens);
        let codes = |v: &[i64], f: usize, n: usize| -> Vec<u32> { v[f * n..(f + 1) * n].iter().map(|&c| c as u32).collect() };
        let (ctx, dynamic) = (rec["context"].ints()?, rec["dynamic"].ints()?);
        let d = &self.data;
        if self.facts.real.is_none() && !d.current_range(self.facts.frames).contains(&t) {
            bail!("clip {clip}: current frame {t} is outside the valid range {:?}", d.current_range(self.facts.frames));
        }
        let first = t - d.history_frames * d.history_stride;
        let history: Vec<Vec<u32>> = (0..d.history_frames).map(|k| codes(dynamic, first + k * d.history_stride, nd)).collect();
        let mut future: Vec<Vec<u32>> = d.future_offsets().into_iter().map(|k| codes(dynamic, t + k, nd)).collect();
        let command = rec["command"].ints()?[t] as u8;
        let captions: Vec<&str> = rec["captions"].text()?.lines().collect();
        let mut answer = match answer_text(captions.get(t).copied().unwrap_or(""), self.sched.text_task) {
            Some(s) => Some(text.encode(&s)?),
            None => None,
        };
        if let Some(g) = generated {
            // The block is the seed frame and the forecasts, or nothing at horizon 0.
            if g.forecasts.len() != future.len().saturating_sub(1) {
                bail!("clip {clip}: {} generated forecast frames for a future block of {} (seed + forecasts)", g.forecasts.len(), future.len());
            }
            if !future.is_empty() {
                future.splice(1.., g.forecasts.iter().cloned());
            }
            if answer.is_some() {
                answer = Some(g.answer.clone());
            }
        }
        let input = PlanningInput {
            system_prompt: &self.prompt,
            history_context: &codes(ctx, first, nc),
            history: &history,
            current_context: &codes(ctx, t, nc),
            with_ego: self.sched.ego_status,
            answer: answer.as_deref(),
            future: &future,
            num_act: d.num_act,
            num_queries: d.waypoints,
        };
        let (sample, slots) = build_planning_sample(&self.facts.layout, &input).with_context(|| format!("clip {clip}, frame {t}"))?;
        let (wps, valid) = (rec["waypoints"].floats()?, rec["waypoint_valid"].ints()?);
        let w = self.facts.waypoints;
        let o = self.waypoint_dim();
        let mut target = Vec::with_capacity(d.waypoints * o);
        for k in 0..d.waypoints {
            target.extend_from_slice(&wps[(t * w + k) * 3..(t * w + k) * 3 + o]);
        }
        let target_valid = (0..d.waypoints).map(|k| valid[t * w + k] != 0).collect();
        Ok(PlanningExample { sample, slots, clip, current: t, command, ego: self.ego_vector(rec, t, command)?, target, target_valid })
    }
}

/// What the planning loop generated, to rebuild the sequence it attended over.
#[derive(Debug, Clone)]
pub struct Generated {
    /// Answer text ids without `<|sot|>` / `<|eot|>`.
    pub answer: Vec<u32>,
    /// Forecast frames' dynamic codes, after the seed frame.
    pub forecasts: Vec<Vec<u32>>,
}

/// A collated planning batch.
pub struct PlanningBatch {
    pub batch: Batch,
    pub slots: SlotTensors,
    /// Targets `[B, M, O]` and validity `[B, M]` (float 0/1).
    pub target_BMO: Tensor,
    pub valid_BM: Tensor,
}

/// Collates examples on `device`.
pub fn collate_examples(examples: &[PlanningExample], layout: &VocabLayout, waypoint_dim: usize, device: Device) -> Result<PlanningBatch> {
    let samples: Vec<Sample> = examples.iter().map(|e| e.sample.clone()).collect();
    let batch = collate(&samples, layout, None, device)?;
    let b = examples.len() as i64;
    let m = examples[0].slots.action_queries.len() as i64;
    let ints = |v: Vec<i64>, shape: &[i64]| -> Result<Tensor> { crate::runtime::upload(&Tensor::from_slice(&v).f_view(shape)?, device) };
    let floats = |v: Vec<f32>, shape: &[i64]| -> Result<Tensor> { crate::runtime::upload(&Tensor::from_slice(&v).f_view(shape)?, device) };
    let ego = match examples[0].slots.ego {
        Some(_) => {
            let pos = examples.iter().map(|e| e.slots.ego.map(|p| p as i64).ok_or_else(|| anyhow!("mixed ego slots in one batch"))).collect::<Result<Vec<_>>>()?;
            let e = examples[0].ego.len() as i64;
            Some((ints(pos, &[b, 1])?, floats(examples.iter().flat_map(|x| x.ego.iter().copied()).collect(), &[b, e])?))
        }
        None => None,
    };
    let slots = SlotTensors {
        command_pos_B1: ints(examples.iter().map(|e| e.slots.command as i64).collect(), &[b, 1])?,
        command_B: ints(examples.iter().map(|e| e.command as i64).collect(), &[b])?,
        ego,
        query_pos_BM: ints(examples.iter().flat_map(|e| e.slots.action_queries.iter().map(|&p| p as i64)).collect(), &[b, m])?,
    };
    let o = waypoint_dim as i64;
    let target_BMO = floats(examples.iter().flat_map(|e| e.target.iter().copied()).collect(), &[b, m, o])?;
    let valid: Vec<f32> = examples.iter().flat_map(|e| e.target_valid.iter().map(|&v| v as u8 as f32)).collect();
    Ok(PlanningBatch { batch, slots, target_BMO, valid_BM: floats(valid, &[b, m])? })
}

/// Masked trajectory L1: mean |pred − target| over the values of valid waypoints.
pub fn trajectory_l1(pred_BMO: &Tensor, target_BMO: &Tensor, valid_BM: &Tensor) -> Result<Tensor> {
    let o = pred_BMO.size()[2] as f64;
    let w = valid_BM.f_unsqueeze(-1)?;
    let err = (pred_BMO.f_to_kind(Kind::Float)? - target_BMO).f_abs()?.f_mul(&w)?.f_sum(Kind::Float)?;
    let n = valid_BM.f_sum(Kind::Float)?.f_clamp_min(1.0)? * o;
    Ok(err.f_div(&n)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answer_texts_split_the_caption() {
        let c = "A two-lane road running straight under a clear sky; a car ahead brakes; the ego vehicle slows down and keeps straight.";
        assert_eq!(answer_text(c, TextTask::Scene).unwrap(), "A two-lane road running straight under a clear sky; a car ahead brakes");
        assert_eq!(answer_text(c, TextTask::Action).unwrap(), "the ego vehicle slows down and keeps straight");
        assert!(answer_text(c, TextTask::None).is_none());
    }

    #[test]
    fn bad_planning_truth_is_named_with_shard_and_record() {
        use crate::data::shards::{FieldSpec, FieldType, Record, ShardWriter, Value};
        let (t, w) = (2i64, 2i64);
        let fields = vec![
            FieldSpec { name: "ego".into(), dtype: FieldType::F32, shape: vec![t, crate::data::ego::EGO_FIELDS as i64] },
            FieldSpec { name: "waypoints".into(), dtype: FieldType::F32, shape: vec![t, w, 3] },
            FieldSpec { name: "waypoint_valid".into(), dtype: FieldType::I16, shape: vec![t, w] },
            FieldSpec { name: "command".into(), dtype: FieldType::I16, shape: vec![t] },
        ];
        let write = |bad_ego: f32, bad_wp: f32, bad_cmd: i64| {
            let d = tempfile::tempdir().unwrap();
            let mut sw = ShardWriter::create(d.path(), "video_clips", fields.clone(), serde_json::json!({}), 2).unwrap();
            for i in 0..3 {
                let last = i == 2;
                let mut ego = vec![0.5f32; (t as usize) * crate::data::ego::EGO_FIELDS];
                let mut wps = vec![1.0f32; (t * w * 3) as usize];
                if last {
                    ego[crate::data::ego::EGO_FIELDS + 1] = bad_ego;
                    wps[4] = bad_wp;
                }
                sw.push(Record::from([
                    ("ego".into(), Value::Float(ego)),
                    ("waypoints".into(), Value::Float(wps)),
                    ("waypoint_valid".into(), Value::Int(vec![1; (t * w) as usize])),
                    ("command".into(), Value::Int(vec![0, if last { bad_cmd } else { 2 }])),
                ]))
                .unwrap();
            }
            sw.finish().unwrap();
            let ds = ShardDataset::open(d.path(), true).unwrap();
            (validate_planning_records(&ds).err().map(|e| e.to_string()), d)
        };
        assert!(write(0.5, 1.0, 1).0.is_none());
        // Record 2 is the first record of the second shard.
        let (e, _d) = write(f32::NAN, 1.0, 1);
        let e = e.unwrap();
        assert!(e.contains("shard-00001.safetensors record 0") && e.contains("`ego`") && e.contains("frame 1"), "{e}");
        let e = write(0.5, f32::INFINITY, 1).0.unwrap();
        assert!(e.contains("`waypoints`"), "{e}");
        let e = write(0.5, 1.0, 7).0.unwrap();
        assert!(e.contains("`command` is 7 at frame 1"), "{e}");
    }

    #[test]
    fn masked_l1_ignores_missing_waypoints() {
        let pred = Tensor::from_slice(&[1.0f32, 1.0, 5.0, 5.0]).view([1, 2, 2]);
        let target = Tensor::zeros([1, 2, 2], (Kind::Float, Device::Cpu));
        let valid = Tensor::from_slice(&[1.0f32, 0.0]).view([1, 2]);
        assert!((trajectory_l1(&pred, &target, &valid).unwrap().double_value(&[]) - 1.0).abs() < 1e-6);
    }
}
