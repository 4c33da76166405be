//! Schedule 1: the context-guided image tokenizer as a VQ-GAN (docs/MODEL.md §5).
//!
//! Two stages, chosen by `tokenizer.train_high`:
//! - `true`: train Q_h (MAGVIT-v2) alone on context-resolution frames. The paper starts from
//!   Show-o's frozen Q_h; without those weights (the synthetic world) this stage makes one.
//! - `false` (the paper's schedule): Q_h frozen (from `schedule.high_from`, a stage-1 run or a
//!   Show-o `pytorch_model.safetensors`), Q_l trained. Each sample is a random window of
//!   `window` frames, in which `context_frames` random frames (in time order, not necessarily
//!   consecutive) are the high-resolution context and `future_frames` random frames after the
//!   last of them the low-resolution inputs
//!   ([`WindowPick::random`]; evaluation uses the fixed [`WindowPick::evenly_spaced`]); the L1
//!   weight grows with a frame's distance from the context.
//!
//! The frames come from one or more sources mixed by weight ([`super::tokenizer_sources`]:
//! OpenDV-YouTube, nuScenes CAM_FRONT, frame folders, the synthetic world); each source holds
//! out its last clips as a fixed evaluation set, reported per source.
//! Both stages add the LFQ losses, a perceptual loss when configured, and a patch discriminator
//! with hinge loss after `loss.disc_start_step`, with its own AdamW whose state is checkpointed.

use super::setup::{self, Placement};
use super::tokenizer_sources::{self as sources, LoadedSource, SceneFrames, SourceMix, TokenizerSource};
use crate::config::Config;
use crate::data::sampler::StreamPosition;
use crate::runtime::splitmix64;
use crate::engine::{MicroBatch, Task};
use crate::observe::MetricsSink;
use crate::optim::{default_decay_rule, AdamW, AdamWParams, FlatParams};
use crate::image_tokenizer::{codebook_stats, psnr, ssim, ContextTokenizer, LossConfig, LfqOutput, PatchDiscriminator, TokenizerConfig, TokenizerLoss};
use crate::data::opendv::OpenDvConfig;
use crate::data::window::WindowPick;
use crate::world::SynthConfig;
use anyhow::{bail, Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use tch::{nn, Device, Kind, Tensor};

/// A training or evaluation sample: scene, window start, the frames picked in the window.
type Pick = (usize, usize, WindowPick);
/// The tensors of a batch of picks: context images, future frames, future frames' distances.
type Batch = (Tensor, Tensor, Tensor);

/// `[data]` of the tokenizer schedule.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TokenizerData {
    /// The sources mixed by weight (docs/data/opendv.md); empty = the one `source` below.
    pub sources: Vec<TokenizerSource>,
    /// The one-source form of older configs: `synthetic` (the world of `[data.synth]`) or
    /// `opendv` (an OpenDV-YouTube-layout root, `[data.opendv]`; every clip is one "scene").
    pub source: String,
    /// The synthetic world the clips come from (frame sizes are taken from `[tokenizer]`).
    pub synth: SynthConfig,
    /// The OpenDV reader's settings (`source = "opendv"`); frames are resized to `[tokenizer]`'s sizes.
    pub opendv: Option<OpenDvConfig>,
    /// Scenes held out for evaluation (the last ones) with the one-source `source`.
    pub eval_scenes: usize,
    /// Frames of one training window (paper: 30 of the 40-frame clips).
    pub window: usize,
    /// Low-resolution frames reconstructed per window (paper: 8).
    pub future_frames: usize,
}

impl Default for TokenizerData {
    fn default() -> Self {
        Self { sources: Vec::new(), source: "synthetic".into(), synth: SynthConfig::default(), opendv: None, eval_scenes: 2, window: 30, future_frames: 8 }
    }
}

/// `[schedule]` of the tokenizer schedule.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TokenizerSchedule {
    /// Q_h weights for the low-resolution stage: a pwm run directory / checkpoint of the
    /// high stage, or a safetensors file in Show-o's MAGVIT-v2 layout. Empty = random Q_h
    /// (only for tests).
    pub high_from: String,
    pub loss: LossConfig,
    /// Learning rate of the discriminator's AdamW.
    pub disc_lr: f64,
}

impl Default for TokenizerSchedule {
    fn default() -> Self {
        Self { high_from: String::new(), loss: LossConfig::default(), disc_lr: 2e-4 }
    }
}

impl TokenizerSchedule {
    /// Loss weights finite and not negative, a positive discriminator learning rate.
    pub fn validate(&self, file: &str) -> Result<()> {
        let l = &self.loss;
        for (key, w) in [
            ("schedule.loss.l1_weight", l.l1_weight),
            ("schedule.loss.l1_distance_gamma", l.l1_distance_gamma),
            ("schedule.loss.perceptual_weight", l.perceptual_weight),
            ("schedule.loss.adversarial_weight", l.adversarial_weight),
        ] {
            crate::config::limits::check_weight(file, key, w)?;
        }
        if !(l.l1_distance_horizon > 0.0 && l.l1_distance_horizon.is_finite()) {
            bail!("config {file}: key `schedule.loss.l1_distance_horizon`: must be a positive number, got {}", l.l1_distance_horizon);
        }
        if !(self.disc_lr > 0.0 && self.disc_lr.is_finite()) {
            bail!("config {file}: key `schedule.disc_lr`: must be a positive number, got {}", self.disc_lr);
        }
        Ok(())
    }
}

/// Key prefix of Q_h inside a full tokenizer checkpoint (the public PWM layout).
const HIGH_PREFIX: &str = "context_vq_model.";

/// The tokenizer schedule.
pub struct TokenizerTask {
    tok: ContextTokenizer,
    disc: PatchDiscriminator,
    disc_flat: FlatParams,
    disc_opt: AdamW,
    disc_lr: f64,
    loss: TokenizerLoss,
    data: TokenizerData,
    scenes: Vec<SceneFrames>,
    sources: Vec<LoadedSource>,
    mix: SourceMix,
    position: StreamPosition,
    /// Draws of each source so far (all ranks together): its cursor into its epoch stream.
    source_cursors: Vec<u64>,
    batch: usize,
    rank: usize,
    world: usize,
    seed: u64,
    device: Device,
    /// The last micro-batch's targets and reconstructions (detached) for the discriminator.
    last: Option<(Tensor, Tensor, u64)>,
}

impl TokenizerTask {
    /// The tokenizer trains in fp32 whatever `run.precision` says (`at.kind` is not used).
    pub fn new(cfg: &mut Config, at: Placement) -> Result<Self> {
        let Placement { device, rank, world, .. } = at;
        let file = cfg.source.display().to_string();
        let tcfg: TokenizerConfig = cfg.section("tokenizer")?;
        let mut data: TokenizerData = cfg.section("data")?;
        let sched: TokenizerSchedule = cfg.section("schedule")?;
        tcfg.validate().with_context(|| format!("config {file}: [tokenizer]"))?;
        sched.validate(&file)?;
        let [hh, hw] = tcfg.high.image_size;
        let [lh, lw] = tcfg.low.arch.image_size;
        data.synth.hi = crate::world::Resolution { height: hh as u32, width: hw as u32 };
        data.synth.lo = crate::world::Resolution { height: lh as u32, width: lw as u32 };
        data.synth.validate().with_context(|| format!("config {file}: [data.synth]"))?;
        let ctx_frames = tcfg.low.context_frames as usize;
        if data.window < ctx_frames + data.future_frames {
            bail!("config {file}: key `data.window` = {} must hold {} context + {} future frames", data.window, ctx_frames, data.future_frames);
        }
        let list = sources::resolve(&data.sources, &data.source, &data.opendv, data.eval_scenes, &file)?;
        let (scenes, loaded) = sources::load(&list, &data.synth, data.window, &file)?;
        if loaded.len() > 1 {
            let parts: Vec<String> = loaded.iter().map(|s| format!("{} (weight {}, {} + {} clips)", s.name, s.weight, s.train.len(), s.eval.len())).collect();
            tracing::info!("tokenizer sources: {}", parts.join(", "));
        }
        cfg.resolve_section("tokenizer", &tcfg)?;
        cfg.resolve_section("data", &data)?;
        cfg.resolve_section("schedule", &sched)?;

        setup::seed_initial_weights(cfg.run.seed);
        let mut tok = ContextTokenizer::new(&tcfg, device)?;
        if !tcfg.train_high && !sched.high_from.is_empty() {
            let (path, prefix) = resolve_high_weights(&sched.high_from)?;
            let report = tok.load_high(&path, &prefix)?;
            tracing::info!("Q_h from {}: {report:?}", path.display());
        }
        let disc = PatchDiscriminator::new(&sched.loss.discriminator, device)?;
        let disc_flat = FlatParams::adopt(disc.vs.variables().into_iter().collect(), default_decay_rule)?;
        let hp = AdamWParams { beta1: 0.5, beta2: 0.9, eps: 1e-8, weight_decay: 0.0 };
        let disc_opt = AdamW::new(hp, &disc_flat.data, disc_flat.decay_len, 0..disc_flat.used_len(), false);
        let loss = TokenizerLoss::new(&sched.loss, device)?;

        let mix = SourceMix::new(&loaded, cfg.run.seed);
        Ok(Self {
            tok, disc, disc_flat, disc_opt, disc_lr: sched.disc_lr, loss, data, scenes, source_cursors: vec![0; loaded.len()], sources: loaded, mix,
            position: StreamPosition::default(), batch: cfg.train.batch_size, rank, world, seed: cfg.run.seed, device, last: None,
        })
    }

    fn train_high(&self) -> bool {
        self.tok.config().train_high
    }

    /// Context images [S·T, 3, H, W], future frames [S·F, 3, h, w] and each future frame's
    /// distance (in frames) from the last context frame, for (scene, window start, frames).
    /// Frames of folder sources are decoded here, only those picked.
    fn window_batch(&self, picks: &[Pick]) -> Result<Batch> {
        let (mut ctx, mut fut, mut dist) = (Vec::new(), Vec::new(), Vec::new());
        for (scene, start, pick) in picks {
            let s = &self.scenes[*scene];
            for &k in &pick.context {
                ctx.push(s.hi(start + k)?);
            }
            for &k in &pick.future {
                fut.push(s.lo(start + k)?);
            }
            dist.extend(pick.distances());
        }
        Ok((Tensor::stack(&ctx, 0).to_device(self.device), Tensor::stack(&fut, 0).to_device(self.device), Tensor::from_slice(&dist).to_kind(Kind::Float)))
    }

    /// The evaluation picks of `source`: each held-out clip's first window in the fixed layout.
    fn eval_picks(&self, source: &LoadedSource) -> Vec<Pick> {
        let pick = WindowPick::evenly_spaced(self.data.window, self.tok.config().low.context_frames as usize, self.data.future_frames);
        source.eval.clone().map(|s| (s, 0, pick.clone())).collect()
    }

    /// Reconstruction of a batch: (recon, target, distance, LFQ output).
    fn reconstruct(&self, batch: &Batch, train: bool, zero_context: bool) -> Result<(Tensor, Tensor, Tensor, LfqOutput)> {
        let (ctx, fut, dist) = (batch.0.shallow_clone(), batch.1.shallow_clone(), batch.2.shallow_clone());
        if self.train_high() {
            let enc = self.tok.high.encode(&ctx, train)?;
            let (recon, _) = self.tok.high.decode_latent(&enc.quant.zq_BDHW, train)?;
            let zeros = Tensor::zeros([ctx.size()[0]], (Kind::Float, Device::Cpu));
            return Ok((recon, ctx, zeros, enc.quant));
        }
        let out = self.tok.forward_train(&ctx, &fut, train, zero_context)?;
        Ok((out.recon_BCHW, fut, dist, out.low))
    }

    /// Reconstruction metrics of the evaluation `picks`, with the targets and reconstructions
    /// in [0, 1].
    fn eval_metrics(&self, picks: &[Pick]) -> Result<(BTreeMap<String, f64>, Tensor, Tensor)> {
        let batch = self.window_batch(picks)?;
        let (recon, target, _, lfq) = tch::no_grad(|| self.reconstruct(&batch, false, false))?;
        let (r01, t01) = ((&recon.clamp(-1.0, 1.0) + 1.0) / 2.0, (&target + 1.0) / 2.0);
        let branch = if self.train_high() { "high" } else { "low" };
        let size = 1i64 << self.tok.config().high.latent_channels;
        let stats = codebook_stats(&lfq.codes_BN, if self.train_high() { size } else { 1i64 << self.tok.config().low.arch.latent_channels })?;
        let mut m = BTreeMap::from([
            (format!("{branch}_psnr"), psnr(&r01, &t01, 1.0)?),
            (format!("{branch}_ssim"), ssim(&r01, &t01, 1.0)?),
            (format!("{branch}_codebook_usage"), stats.usage),
            (format!("{branch}_perplexity"), stats.perplexity),
        ]);
        if !self.train_high() {
            let (zr, _, _, _) = tch::no_grad(|| self.reconstruct(&batch, false, true))?;
            m.insert("low_psnr_context_zeroed".into(), psnr(&((zr.clamp(-1.0, 1.0) + 1.0) / 2.0), &t01, 1.0)?);
        }
        Ok((m, t01, r01))
    }

    fn set_disc_trainable(&self, on: bool) {
        for v in self.disc.vs.trainable_variables() {
            let _ = v.set_requires_grad(on);
        }
    }

    fn trainable_vs(&self) -> &nn::VarStore {
        if self.train_high() { &self.tok.high_vs } else { &self.tok.low_vs }
    }
}

/// The training picks of one rank's batch: (scene, its last possible window start) at global
/// stream positions `first..`, each with a window start in `0..=max_start` and its frames
/// (`shape`: window, context, future frames), all drawn from the run seed and the position (so
/// a resumed run repeats them).
fn train_picks(seed: u64, idx: &[(usize, usize)], first: u64, shape: (usize, usize, usize)) -> Vec<Pick> {
    let (window, ctx, fut) = shape;
    idx.iter()
        .zip(first..)
        .map(|(&(s, max_start), pos)| {
            let draw = splitmix64(seed ^ pos);
            let start = (draw % (max_start as u64 + 1)) as usize;
            (s, start, WindowPick::random(window, ctx, fut, splitmix64(draw)))
        })
        .collect()
}

/// Finds Q_h weights: a safetensors file (Show-o layout, no prefix), or a pwm run/checkpoint
/// directory of either stage (stage 1 saves Q_h as its model; stage 2 carries it as extras).
fn resolve_high_weights(from: &str) -> Result<(std::path::PathBuf, String)> {
    let p = std::path::Path::new(from);
    if p.is_file() {
        return Ok((p.to_path_buf(), String::new()));
    }
    let dir = if p.join(crate::file_names::MANIFEST).exists() {
        p.to_path_buf()
    } else {
        let store = crate::checkpoint::CheckpointStore::new(p, 2);
        store.list()?.first().map(|(_, d)| d.clone()).with_context(|| format!("schedule.high_from = {from}: no checkpoint there"))?
    };
    crate::checkpoint::verify(&dir)?;
    let extra = dir.join(crate::file_names::EXTRA_FILE);
    if extra.exists() && crate::io::safetensors::SafetensorsFile::open(&extra)?.names().iter().any(|n| n.starts_with(HIGH_PREFIX)) {
        return Ok((extra, HIGH_PREFIX.into()));
    }
    Ok((dir.join(crate::file_names::MODEL_FILE), String::new()))
}

impl Task for TokenizerTask {
    fn named_parameters(&self) -> Vec<(String, Tensor)> {
        self.trainable_vs().variables().into_iter().filter(|(_, v)| v.requires_grad()).collect()
    }

    fn micro_batch(&mut self, step: u64, _micro: usize) -> Result<MicroBatch> {
        let t0 = std::time::Instant::now();
        let first = self.position.cursor + (self.rank * self.batch) as u64;
        let idx = self.mix.step(&mut self.source_cursors, self.position.cursor, self.world * self.batch, first, self.batch);
        self.position.cursor += (self.world * self.batch) as u64;
        // Clips of a source may differ in length (video folders); `load` checked each fits a window.
        let idx: Vec<(usize, usize)> = idx.into_iter().map(|s| (s, self.scenes[s].len() - self.data.window)).collect();
        let shape = (self.data.window, self.tok.config().low.context_frames as usize, self.data.future_frames);
        let picks = train_picks(self.seed, &idx, first, shape);
        let batch = self.window_batch(&picks)?;
        let data_wait_s = t0.elapsed().as_secs_f64();
        let (recon, target, dist, lfq) = self.reconstruct(&batch, true, false)?;
        // The generator's adversarial term must not leave gradients in the discriminator.
        self.set_disc_trainable(false);
        let terms = self.loss.generator_losses(&recon, &target, &dist, &lfq, Some(&self.disc), step);
        self.set_disc_trainable(true);
        let terms = terms?;
        self.last = Some((target.detach(), recon.detach(), step));
        let parts = vec![
            ("l1".into(), terms.l1.detach()),
            ("perceptual".into(), terms.perceptual.detach()),
            ("adversarial".into(), terms.adversarial.detach()),
            ("commit".into(), terms.commit.detach()),
        ];
        let pixels = recon.size().iter().product::<i64>() as u64;
        Ok(MicroBatch { loss: terms.total, parts, tokens: pixels, samples: picks.len() as u64, data_wait_s })
    }

    fn after_step(&mut self, _step: u64) -> Result<()> {
        let Some((real, fake, step)) = self.last.take() else { return Ok(()) };
        let Some(d) = self.loss.discriminator_loss(&self.disc, &real, &fake, step)? else { return Ok(()) };
        self.disc_flat.zero_grads();
        d.loss.backward();
        self.disc_flat.bind_grads();
        let g = self.disc_flat.grad.shallow_clone();
        self.disc_opt.step(self.disc_lr, &g, 1.0, &self.disc_flat.data)
    }

    fn evaluate(&mut self, step: u64, sink: Option<&mut MetricsSink>) -> Result<BTreeMap<String, f64>> {
        let picks: Vec<Pick> = self.sources.iter().flat_map(|s| self.eval_picks(s)).collect();
        let (mut m, t01, r01) = self.eval_metrics(&picks)?;
        if self.sources.len() > 1 {
            for (s, &drawn) in self.sources.iter().zip(&self.source_cursors) {
                let (per, _, _) = self.eval_metrics(&self.eval_picks(s))?;
                m.extend(per.into_iter().map(|(k, v)| (format!("{}/{k}", s.name), v)));
                m.insert(format!("draws/{}", s.name), drawn as f64);
            }
        }
        let branch = if self.train_high() { "high" } else { "low" };
        if let Some(s) = sink {
            for (k, v) in &m {
                s.scalar(&format!("eval/{k}"), step, *v)?;
            }
            s.image(&format!("eval/{branch}_input_vs_recon"), step, &side_by_side(&t01.get(0), &r01.get(0)))?;
        }
        Ok(m)
    }

    fn state(&self) -> serde_json::Value {
        serde_json::json!({ "stream": self.position, "source_cursors": self.source_cursors })
    }

    fn load_state(&mut self, state: &serde_json::Value) -> Result<()> {
        self.position = serde_json::from_value(state["stream"].clone()).context("tokenizer state has no `stream`")?;
        self.source_cursors = match state.get("source_cursors") {
            Some(c) => serde_json::from_value(c.clone()).context("tokenizer state: `source_cursors` is not a list of counts")?,
            // Checkpoints from before the source mix had one source, which took every draw.
            None if self.sources.len() == 1 => vec![self.position.cursor],
            None => bail!("tokenizer state has no `source_cursors` for the {} sources of [[data.sources]]", self.sources.len()),
        };
        if self.source_cursors.len() != self.sources.len() {
            bail!("the checkpoint drew from {} tokenizer sources, the config lists {}: resume with the run's own [[data.sources]]", self.source_cursors.len(), self.sources.len());
        }
        Ok(())
    }

    /// The discriminator, its optimizer state, and (in stage 2) the frozen Q_h, so that the
    /// checkpoint is a complete tokenizer.
    fn extra_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![
            ("disc.params".to_string(), self.disc_flat.data.detach()),
            ("disc.exp_avg".to_string(), self.disc_opt.exp_avg.detach()),
            ("disc.exp_avg_sq".to_string(), self.disc_opt.exp_avg_sq.detach()),
            ("disc.step".to_string(), Tensor::from_slice(&[self.disc_opt.step as i64])),
        ];
        if !self.train_high() {
            out.extend(self.tok.high_vs.variables().into_iter().map(|(k, v)| (format!("{HIGH_PREFIX}{k}"), v.detach())));
        }
        out
    }

    fn load_extra_tensors(&mut self, tensors: &[(String, Tensor)]) -> Result<()> {
        let get = |n: &str| tensors.iter().find(|(k, _)| k == n).map(|(_, t)| t.shallow_clone()).with_context(|| format!("checkpoint extras have no `{n}`"));
        tch::no_grad(|| -> Result<()> {
            for (name, mut into) in [("disc.params", self.disc_flat.data.shallow_clone()), ("disc.exp_avg", self.disc_opt.exp_avg.shallow_clone()), ("disc.exp_avg_sq", self.disc_opt.exp_avg_sq.shallow_clone())] {
                let saved = get(name)?;
                if saved.size() != into.size() {
                    anyhow::bail!("checkpoint extras: `{name}` has {:?} elements, this discriminator {:?} (another `loss.discriminator` config?)", saved.size(), into.size());
                }
                into.f_copy_(&saved)?;
            }
            Ok(())
        })?;
        self.disc_opt.step = get("disc.step")?.int64_value(&[0]) as u64;
        Ok(())
    }
}

/// Input (left) and reconstruction (right), [3, H, W] in [0, 1], as one RGB image.
fn side_by_side(a: &Tensor, b: &Tensor) -> RgbImage {
    let both = Tensor::cat(&[a, b], 2).clamp(0.0, 1.0) * 255.0;
    let (h, w) = (both.size()[1] as u32, both.size()[2] as u32);
    let bytes: Vec<u8> = Vec::try_from(both.permute([1, 2, 0]).to_kind(Kind::Uint8).contiguous().view([-1])).unwrap_or_default();
    RgbImage::from_raw(w, h, bytes).unwrap_or_else(|| RgbImage::new(w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_picks_move_from_step_to_step_and_repeat_on_resume() {
        // One scene, batch 1: consecutive steps (stream positions) must see different frames.
        let shape = (30, 2, 8);
        let steps: Vec<Vec<Pick>> = (0..20).map(|pos| train_picks(5, &[(0, 10)], pos, shape)).collect();
        let contexts: std::collections::BTreeSet<Vec<usize>> = steps.iter().map(|p| p[0].2.context.clone()).collect();
        let futures: std::collections::BTreeSet<Vec<usize>> = steps.iter().map(|p| p[0].2.future.clone()).collect();
        let starts: std::collections::BTreeSet<usize> = steps.iter().map(|p| p[0].1).collect();
        assert!(contexts.len() > 5 && futures.len() > 15 && starts.len() > 3, "{contexts:?} {starts:?}");
        assert_eq!(train_picks(5, &[(0, 10)], 7, shape), steps[7], "a resumed run repeats the draw");
        assert_ne!(train_picks(6, &[(0, 10)], 7, shape), steps[7], "the seed matters");
        assert!(steps.iter().all(|p| p[0].1 <= 10 && p[0].2.future.iter().all(|&f| f < 30)));
    }
}
