//! A fine-tuned planner loaded from its checkpoint, with everything needed to build its
//! inputs: the run config stored in the manifest, the token shards it was trained on and their
//! text tokenizer.

use super::config::{FinetuneData, FinetuneSchedule};
use super::example::{collate_examples, ExampleBuilder, Generated, PlanningExample, ShardFacts};
use super::heads::load_heads;
use super::infer::{plan_len, plan_with, PlanOutput};
use super::PlannerModel;
use crate::checkpoint::{resolve_checkpoint_dir, verify};
use crate::file_names::{MANIFEST, TEXT_TOKENIZER};
use crate::config::Config;
use crate::data::shards::ShardDataset;
use crate::model::{load_weights, Decoder, ModelDir, PhiConfig};
use crate::text_tokenizer::TextTokenizer;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use tch::{nn, Device};

/// A planner ready to plan.
pub struct LoadedPlanner {
    /// The step directory it came from.
    pub checkpoint: PathBuf,
    pub cfg: Config,
    pub vs: nn::VarStore,
    pub model: PlannerModel,
    pub builder: ExampleBuilder,
    pub text: TextTokenizer,
    pub dataset: ShardDataset,
    pub device: Device,
    /// Plan every record of the shards, not only the held-out ones (a separate split given
    /// with `eval.shards`, e.g. nuScenes val).
    pub all_records: bool,
}

impl LoadedPlanner {
    /// Loads a fine-tuning checkpoint (a step directory or a run directory) on `device` in fp32;
    /// `shards` replaces the run's `data.shards` (evaluating on another tokenised world).
    pub fn load(dir: &Path, device: Device, shards: Option<&Path>) -> Result<Self> {
        let checkpoint = resolve_checkpoint_dir(dir)?;
        let manifest = verify(&checkpoint)?;
        let cfg = Config::from_toml_str(&manifest.config, &checkpoint.join(MANIFEST), &[])?;
        if cfg.run.schedule != crate::config::Schedule::Finetune {
            bail!("{}: a `{}` checkpoint; planning needs a fine-tuning checkpoint (run.schedule = \"finetune\")", checkpoint.display(), cfg.run.schedule);
        }
        let mut data: FinetuneData = cfg.section("data")?;
        if let Some(s) = shards {
            data.shards = s.to_path_buf();
        }
        let sched: FinetuneSchedule = cfg.section("schedule")?;
        let model_cfg: PhiConfig = cfg.section("model")?;
        let dataset = ShardDataset::open(&data.shards, true).with_context(|| format!("{}: data.shards of the run", checkpoint.display()))?;
        let facts = ShardFacts::of(&dataset)?;
        facts.check_data(&data, &checkpoint.join(MANIFEST).display().to_string())?;
        crate::planner::example::validate_planning_records(&dataset)?;
        if facts.layout.total() as i64 != model_cfg.vocab_size {
            bail!(
                "{}: the shards' vocabulary ({} ids) does not match the checkpoint's model (vocab_size {} in {}): tokenised with another codec or text tokenizer?",
                data.shards.display(), facts.layout.total(), model_cfg.vocab_size, checkpoint.display()
            );
        }
        let text = TextTokenizer::load(&data.shards.join(TEXT_TOKENIZER))?;
        let builder = ExampleBuilder::new(facts, data, sched, &text)?;
        let vs = nn::VarStore::new(device);
        let model = PlannerModel::new(&vs.root(), &model_cfg, &builder)?;
        let src = ModelDir::open(&checkpoint)?;
        load_weights(&vs, &src, None)?;
        load_heads(&vs, &src, true)?;
        // A loaded planner only plans: one q/k/v GEMM per layer.
        model.phi.pack_for_inference()?;
        Ok(Self { checkpoint, cfg, vs, model, builder, text, dataset, device, all_records: false })
    }

    /// Held-out clips (the last `data.eval_clips`, or all with [`Self::all_records`]).
    pub fn eval_clips(&self) -> std::ops::Range<u64> {
        if self.all_records {
            return 0..self.dataset.len();
        }
        self.dataset.len().saturating_sub(self.builder.data.eval_clips as u64)..self.dataset.len()
    }

    /// The example of `clip` at its evaluation frame.
    pub fn example(&self, clip: u64) -> Result<PlanningExample> {
        self.builder.build(&self.dataset.get(clip)?, clip, self.builder.eval_current(), &self.text)
    }

    /// The example of `clip` at its evaluation frame with the planner's `generated` answer and
    /// forecasts in place of the recorded ones.
    pub fn example_with(&self, clip: u64, generated: &Generated) -> Result<PlanningExample> {
        self.builder.build_with(&self.dataset.get(clip)?, clip, self.builder.eval_current(), &self.text, Some(generated))
    }

    /// Cache positions planning `ex` needs.
    pub fn plan_len(&self, ex: &PlanningExample) -> i64 {
        plan_len(ex, self.builder.sched.max_answer_tokens) as i64
    }

    /// A decoder of `max_len` positions, to pass to [`Self::plan`] for many examples so that its
    /// CUDA graphs are captured once.
    pub fn decoder(&self, max_len: i64) -> Result<Decoder<'_>> {
        Decoder::new(&self.model.phi, max_len)
    }

    /// Plans one example with the KV-cached inference loop on `decoder` (from [`Self::decoder`]).
    pub fn plan(&self, decoder: &mut Decoder, ex: &PlanningExample) -> Result<PlanOutput> {
        let pb = collate_examples(std::slice::from_ref(ex), &self.builder.facts.layout, self.builder.waypoint_dim(), self.device)?;
        plan_with(decoder, &self.model, &self.builder.facts.layout, ex, &pb, self.builder.sched.max_answer_tokens)
    }

    /// Plans `exs` in one batch ([`super::batched::plan_batch`]); output `i` is `exs[i]`'s plan.
    pub fn plan_batch(&self, exs: &[PlanningExample]) -> Result<Vec<PlanOutput>> {
        let layout = &self.builder.facts.layout;
        let pbs = exs.iter().map(|ex| collate_examples(std::slice::from_ref(ex), layout, self.builder.waypoint_dim(), self.device)).collect::<Result<Vec<_>>>()?;
        let items: Vec<_> = exs.iter().zip(&pbs).collect();
        super::batched::plan_batch(&self.model, layout, &items, self.builder.sched.max_answer_tokens)
    }
}
