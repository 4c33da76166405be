//! What the action head attends to: the share of the action queries' attention that lands on
//! each part of the planning sequence (prompt, observed frames, command and ego slots, answer
//! text, the seed frame, the forecast frames, the `<|act|>` tokens), averaged over the queries,
//! the heads and the layers (and per layer). A diagnostic of `pwm study` (docs/STUDY.md): a
//! planner whose forecasts should help but do not either looks at them and is misled, or does not
//! look at them.
//!
//! Two readings of the same clip: *planned*, on the sequence the planning loop attended over
//! (its own answer and forecasts, rebuilt with [`ExampleBuilder::build_with`]), and
//! *teacher-forced*, on the recorded sequence (true future frames), as in fine-tuning.
//!
//! [`ExampleBuilder::build_with`]: super::example::ExampleBuilder::build_with

use super::example::{collate_examples, Generated, PlanningExample};
use super::load::LoadedPlanner;
use super::infer::PlanOutput;
use crate::model::attention_probe;
use crate::vocab::VocabLayout;
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use tch::Kind;

/// The parts of a planning sequence, in sequence order; the constants below index it.
pub const SEGMENTS: [&str; 7] = ["prompt", "observed frames", "command + ego", "answer text", "seed frame", "forecast frames", "action tokens"];
const PROMPT: usize = 0;
const OBSERVED_FRAMES: usize = 1;
const COMMAND_EGO: usize = 2;
const ANSWER_TEXT: usize = 3;
const SEED_FRAME: usize = 4;
pub const FORECAST_FRAMES: usize = 5;
const ACTION_TOKENS: usize = 6;

/// Shares of attention mass per segment (same order as [`SEGMENTS`]; they sum to 1).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Shares {
    /// Averaged over the queries, heads and layers (and the clips, for a summary).
    pub mean: Vec<f64>,
    /// One row per layer, averaged over the queries and heads.
    pub per_layer: Vec<Vec<f64>>,
}

/// Both readings over a set of clips.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AttentionReport {
    pub clips: usize,
    pub planned: Shares,
    pub teacher_forced: Shares,
}

impl AttentionReport {
    /// Flat metrics for an evaluation report: `action_attention_<reading>_<part>` (share of
    /// the queries' attention, 0–1) for both readings and every part.
    pub fn metrics(&self) -> Vec<(String, f64)> {
        let mut out = vec![("action_attention_clips".to_string(), self.clips as f64)];
        for (reading, shares) in [("planned", &self.planned), ("teacher_forced", &self.teacher_forced)] {
            for (name, v) in SEGMENTS.iter().zip(&shares.mean) {
                out.push((format!("action_attention_{reading}_{}", name.replace(" + ", "_").replace(' ', "_")), *v));
            }
        }
        out
    }
}

/// The segment of every position of `ex`'s sequence (an index into [`SEGMENTS`]).
pub fn segment_of_positions(ex: &PlanningExample, layout: &VocabLayout) -> Vec<usize> {
    let s = &ex.slots;
    let ids = &ex.sample.ids;
    (0..ids.len())
        .map(|pos| {
            if pos == s.command || Some(pos) == s.ego {
                COMMAND_EGO
            } else if pos < s.command {
                let id = ids[pos] as u32;
                if layout.is_text_token(id) || id == layout.mmu() || id == layout.t2d() {
                    PROMPT
                } else {
                    OBSERVED_FRAMES
                }
            } else if s.answer.as_ref().is_some_and(|a| a.contains(&pos)) {
                ANSWER_TEXT
            } else if s.future_frames.first().is_some_and(|f| f.contains(&pos)) {
                SEED_FRAME
            } else if s.future_frames.iter().skip(1).any(|f| f.contains(&pos)) {
                FORECAST_FRAMES
            } else {
                ACTION_TOKENS
            }
        })
        .collect()
}

/// The shares of one example (teacher-forced forward of `ex` as it is).
pub fn shares_of(p: &LoadedPlanner, ex: &PlanningExample) -> Result<Shares> {
    let layout = &p.builder.facts.layout;
    let pb = collate_examples(std::slice::from_ref(ex), layout, p.builder.waypoint_dim(), p.device)?;
    let (_, layers) = tch::no_grad(|| attention_probe::capture(&pb.slots.query_pos_BM, || p.model.forward_hidden(&pb)))?;
    if layers.is_empty() {
        bail!("attention probe: the forward recorded no layer");
    }
    let segments = segment_of_positions(ex, layout);
    let per_layer = layers
        .iter()
        .map(|probs_BRK| -> Result<Vec<f64>> {
            // One sample, so [1, R, K] → per key, averaged over the queries.
            let per_key = Vec::<f64>::try_from(probs_BRK.f_mean_dim([0i64, 1].as_slice(), false, Kind::Double)?.f_to_device(tch::Device::Cpu)?)?;
            if per_key.len() != segments.len() {
                bail!("attention probe: {} keys for a sequence of {}", per_key.len(), segments.len());
            }
            let mut share = vec![0.0; SEGMENTS.len()];
            for (w, &seg) in per_key.iter().zip(&segments) {
                share[seg] += w;
            }
            Ok(share)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Shares { mean: column_means(&per_layer), per_layer })
}

/// Both readings of `clip`, given what its planning run generated.
pub fn clip_report(p: &LoadedPlanner, clip: u64, output: &PlanOutput) -> Result<(Shares, Shares)> {
    let eot = p.builder.facts.layout.eot();
    let generated = Generated { answer: output.answer.iter().copied().filter(|&t| t != eot).collect(), forecasts: output.frames.clone() };
    let planned = shares_of(p, &p.example_with(clip, &generated)?)?;
    let teacher_forced = shares_of(p, &p.example(clip)?)?;
    Ok((planned, teacher_forced))
}

/// The mean of per-clip shares.
pub fn summarise(per_clip: &[(Shares, Shares)]) -> AttentionReport {
    let mean_of = |pick: fn(&(Shares, Shares)) -> &Shares| -> Shares {
        let layers = per_clip.first().map_or(0, |c| pick(c).per_layer.len());
        let per_layer = (0..layers).map(|l| column_means(&per_clip.iter().map(|c| pick(c).per_layer[l].clone()).collect::<Vec<_>>())).collect::<Vec<_>>();
        Shares { mean: column_means(&per_layer), per_layer }
    };
    AttentionReport { clips: per_clip.len(), planned: mean_of(|c| &c.0), teacher_forced: mean_of(|c| &c.1) }
}

fn column_means(rows: &[Vec<f64>]) -> Vec<f64> {
    let n = rows.len().max(1) as f64;
    (0..rows.first().map_or(0, Vec::len)).map(|j| rows.iter().map(|r| r[j]).sum::<f64>() / n).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::planning::{build_planning_sample, PlanningInput};

    #[test]
    fn every_position_gets_the_segment_of_its_part() {
        let v = VocabLayout::paper();
        // Codebook indices (the builder maps them to vocabulary ids).
        let hist = vec![vec![1u32, 2]];
        let fut = vec![vec![3u32, 4], vec![5, 6], vec![7, 8]];
        let input = PlanningInput { system_prompt: &[7, 8], history_context: &[1], history: &hist, current_context: &[2], with_ego: true, answer: Some(&[9, 10]), future: &fut, num_act: 3, num_queries: 2 };
        let (sample, slots) = build_planning_sample(&v, &input).unwrap();
        let ex = PlanningExample { sample, slots, clip: 0, current: 0, command: 0, ego: vec![], target: vec![], target_valid: vec![] };
        let segs = segment_of_positions(&ex, &v);
        let name = |pos: usize| SEGMENTS[segs[pos]];
        let s = &ex.slots;
        // <|mmu|> <|t2d|> and the two prompt ids.
        assert!((0..4).all(|p| name(p) == "prompt"), "{segs:?}");
        assert!((4..s.command).all(|p| name(p) == "observed frames"), "{segs:?}");
        assert_eq!((name(s.command), name(s.ego.unwrap())), ("command + ego", "command + ego"));
        assert!(s.answer.clone().unwrap().all(|p| name(p) == "answer text"));
        assert!(s.future_frames[0].clone().all(|p| name(p) == "seed frame"));
        assert!(s.future_frames[1..].iter().flat_map(|f| f.clone()).all(|p| name(p) == "forecast frames"));
        assert!(s.action_queries.iter().all(|&p| name(p) == "action tokens"));
        assert_eq!(segs.len(), ex.sample.ids.len());
        assert_eq!(segs.iter().filter(|&&g| g == ACTION_TOKENS).count(), 3, "the three <|act|> tokens");
    }

    #[test]
    fn summaries_average_clips_and_layers() {
        let a = Shares { mean: vec![], per_layer: vec![vec![1.0, 0.0], vec![0.0, 1.0]] };
        let b = Shares { mean: vec![], per_layer: vec![vec![0.5, 0.5], vec![0.5, 0.5]] };
        let r = summarise(&[(a.clone(), b.clone()), (b, a)]);
        assert_eq!(r.clips, 2);
        assert_eq!(r.planned.per_layer, vec![vec![0.75, 0.25], vec![0.25, 0.75]]);
        assert_eq!(r.planned.mean, vec![0.5, 0.5]);
        let m = r.metrics();
        assert_eq!(m[0], ("action_attention_clips".to_string(), 2.0));
        assert_eq!(m[1], ("action_attention_planned_prompt".to_string(), 0.5));
        assert_eq!(m[3].0, "action_attention_teacher_forced_prompt");
    }
}
