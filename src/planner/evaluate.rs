//! `pwm eval --checkpoint` and `pwm plan`: run the fine-tuned planner with its KV-cached
//! inference loop on the held-out clips of its shards, score it next to the baselines
//! (constant velocity, an ego-status MLP fitted on the training clips, and optionally a second
//! checkpoint such as the same model fine-tuned with forecasting off), and write the report:
//! `metrics.json`, `report.md`, BEV plots and forecast strips (PNG), `predictions.json`.
//!
//! On synthetic shards the world is regenerated from the `synth` config in the shard meta, so
//! every clip gets its map, traffic and future boxes for collision and PDMS. Real planning
//! shards (nuScenes, NAVSIM) carry each sample's scoring truth in their `truth` field
//! ([`crate::eval::real_cases`]); NAVSIM's PDM score then uses map stand-ins and is marked
//! approximate.

use super::attention_share;
use super::load::LoadedPlanner;
use super::config::PlanningStyle;
use super::infer::PlanOutput;
use crate::config::command_options;
use crate::data::planning_truth::PlanningTruth;
use crate::eval::{constant_velocity, headings_of, render_bev, save_bev, score, synthetic_case, synthetic_cases, truth_case, BevConfig, BevTrajectory, EgoMlp, EgoMlpConfig, EvalCase, EvalConfig, EvalReport, APPROXIMATE_PDMS};
use crate::tokenize::painter::FramePainter;
use crate::world::{SceneSim, SynthConfig};
use crate::model::Decoder;
use anyhow::{anyhow, bail, Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// `--set eval.*` (and `plan.*`) options.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalOptions {
    /// Held-out clips to evaluate (0 = all of `data.eval_clips`).
    pub clips: usize,
    pub device: crate::config::DeviceSetting,
    /// Output directory (default `<run dir>/eval`).
    pub out: String,
    /// Token shards to evaluate on instead of the run's `data.shards`.
    pub shards: String,
    /// Score every record of the shards (a held-out split such as nuScenes val or NAVSIM
    /// navtest given with `eval.shards`), not only the last `data.eval_clips`; the ego-status
    /// MLP then has no training records before them and is left out.
    pub all_records: bool,
    /// BEV plots and forecast strips written (the first clips).
    pub pictures: usize,
    /// Another fine-tuning checkpoint scored on the same clips (e.g. forecasting off).
    pub compare: String,
    /// Its row label.
    pub compare_name: String,
    /// Training scenes the ego-status MLP baseline is fitted on (0 = none: no MLP row).
    pub mlp_scenes: usize,
    pub mlp: EgoMlpConfig,
    pub scoring: EvalConfig,
    pub bev: BevConfig,
    /// LPIPS-VGG16 weights (safetensors, the layout of [`crate::image_tokenizer::perceptual`]): adds
    /// the forecast frames' LPIPS. Empty = not computed.
    pub lpips_weights: String,
    /// A TorchScript I3D (or any video feature network) mapping `[N, 3, T, 224, 224]` clips in
    /// [−1, 1] to `[N, F]` features: adds the FVD of the forecast clips. Empty = not computed.
    pub i3d_torchscript: String,
    /// Clips planned at once (1 = the batch-1 loop with CUDA graphs; see [`super::batched`]).
    pub batch_size: usize,
    /// Team fields of the NAVSIM submission written on real NAVSIM shards.
    pub submission: crate::eval::navsim_submission::SubmissionInfo,
    /// Clips (the first ones) on which [`clip_scores`] also measures where the action queries
    /// attend ([`super::attention_share`]); 0 = not measured.
    pub attention_clips: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            clips: 0,
            device: crate::config::DeviceSetting::Cpu,
            out: String::new(),
            shards: String::new(),
            all_records: false,
            pictures: 3,
            compare: String::new(),
            compare_name: "PWM, forecasting off".into(),
            mlp_scenes: 64,
            mlp: EgoMlpConfig::default(),
            scoring: EvalConfig::default(),
            bev: BevConfig::default(),
            lpips_weights: String::new(),
            i3d_torchscript: String::new(),
            batch_size: 1,
            submission: Default::default(),
            attention_clips: 0,
        }
    }
}

/// The synthetic world the planner's shards were made from, or `None` for real planning shards.
pub(crate) fn world_of(p: &LoadedPlanner) -> Result<Option<SynthConfig>> {
    if p.builder.facts.real.is_some() {
        return Ok(None);
    }
    let meta = &p.dataset.index.meta;
    serde_json::from_value(meta["synth"].clone())
        .map(Some)
        .map_err(|e| anyhow!("{}: the shard meta has no usable `synth` config ({e}): evaluation needs shards tokenised from the synthetic world, nuScenes or NAVSIM", p.dataset.dir.display()))
}

/// Waypoints of a plan as (x, y, heading), deriving headings from the path when the style has none.
fn with_headings(out: &PlanOutput) -> Vec<[f64; 3]> {
    if out.waypoints.first().is_some_and(|w| w.len() >= 3) {
        out.waypoints.iter().map(|w| [w[0], w[1], w[2]]).collect()
    } else {
        headings_of(&out.waypoints.iter().map(|w| [w[0], w[1]]).collect::<Vec<_>>())
    }
}

/// One planned clip.
pub struct PlannedClip {
    pub clip: u64,
    pub current: usize,
    pub output: PlanOutput,
    pub waypoints: Vec<[f64; 3]>,
    pub seconds: f64,
}

/// Plans the first `n` held-out clips (all with n = 0), `batch_size` at a time (each clip's
/// `seconds` is then its batch's time over the batch size).
pub fn plan_clips(p: &LoadedPlanner, n: usize, batch_size: usize) -> Result<Vec<PlannedClip>> {
    let clips = p.eval_clips();
    let take = if n == 0 { clips.end - clips.start } else { (n as u64).min(clips.end - clips.start) };
    let mut out = Vec::new();
    if batch_size > 1 {
        let all: Vec<u64> = (clips.start..clips.start + take).collect();
        for chunk in all.chunks(batch_size) {
            let exs = chunk.iter().map(|&c| p.example(c)).collect::<Result<Vec<_>>>()?;
            let t0 = Instant::now();
            let outputs = p.plan_batch(&exs)?;
            let seconds = t0.elapsed().as_secs_f64() / chunk.len() as f64;
            for ((&clip, ex), output) in chunk.iter().zip(&exs).zip(outputs) {
                out.push(PlannedClip { clip, current: ex.current, waypoints: with_headings(&output), output, seconds });
            }
        }
        return Ok(out);
    }
    let mut decoder = None;
    for clip in clips.start..clips.start + take {
        let ex = p.example(clip)?;
        // One decoder for all clips (its graphs are captured once); prompts differ in length,
        // so it is remade with room to spare when a clip does not fit.
        let needed = p.plan_len(&ex);
        if decoder.as_ref().is_none_or(|d: &Decoder| d.cache.max_len() < needed) {
            decoder = Some(p.decoder(needed + 64)?);
        }
        let decoder = decoder.as_mut().expect("made above");
        let t0 = Instant::now();
        let output = p.plan(decoder, &ex)?;
        let seconds = t0.elapsed().as_secs_f64();
        out.push(PlannedClip { clip, current: ex.current, waypoints: with_headings(&output), output, seconds });
    }
    Ok(out)
}

/// The evaluation case of record `clip` at frame `current`: from the synthetic world (clip
/// index = scene index), or from the record's stored truth.
fn case_of(p: &LoadedPlanner, world: Option<&SynthConfig>, clip: u64, current: usize, waypoints: usize, with_pdm: bool) -> Result<EvalCase> {
    match world {
        Some(w) => synthetic_case(w, &SceneSim::new(w, clip as usize)?, clip as usize, current, waypoints, with_pdm),
        None => {
            let at = p.dataset.describe_record(clip);
            let truth = PlanningTruth::from_json(p.dataset.get(clip)?["truth"].text()?, &at)?;
            let mut case = truth_case(&truth, clip as usize, with_pdm).with_context(|| at.clone())?;
            if case.gt.len() < waypoints {
                bail!("{at}: {} waypoints stored, the planner plans {waypoints}", case.gt.len());
            }
            // Scored on the planner's horizon.
            case.gt.truncate(waypoints);
            case.mask.truncate(waypoints);
            case.objects.truncate(waypoints);
            Ok(case)
        }
    }
}

/// The evaluation cases of planned clips.
pub(crate) fn cases_of(p: &LoadedPlanner, world: Option<&SynthConfig>, planned: &[PlannedClip], waypoints: usize, with_pdm: bool) -> Result<Vec<EvalCase>> {
    planned.iter().map(|c| case_of(p, world, c.clip, c.current, waypoints, with_pdm)).collect()
}

/// Forecast frames next to the rendered ground truth, `[N, 3, H, W]` in [0, 1] each, with the
/// number of frames per clip.
fn forecast_frames(p: &LoadedPlanner, world: &SynthConfig, painter: &FramePainter, planned: &[PlannedClip]) -> Result<Option<(Tensor, Tensor, usize)>> {
    let stride = p.builder.data.future_stride;
    let (mut preds, mut truths) = (Vec::new(), Vec::new());
    for c in planned.iter().filter(|c| !c.output.frames.is_empty()) {
        let sim = SceneSim::new(world, c.clip as usize)?;
        let ctx = context_codes(p, c)?;
        for (k, img) in painter.frames(&ctx, &c.output.frames)?.into_iter().enumerate() {
            let f = c.current + (k + 1) * stride;
            let real = sim.render(f, &sim.camera_lo, Default::default())?.image;
            preds.push(image_tensor(&img)?);
            truths.push(image_tensor(&real)?);
        }
    }
    let per_clip = planned.first().map_or(0, |c| c.output.frames.len());
    Ok((!preds.is_empty()).then(|| (Tensor::stack(&preds, 0), Tensor::stack(&truths, 0), per_clip)))
}

/// Video-quality numbers of the forecast frames against the rendered ground truth: PSNR and
/// SSIM always, LPIPS and FVD when their weights are given.
fn forecast_quality(p: &LoadedPlanner, world: &SynthConfig, painter: &FramePainter, planned: &[PlannedClip], opts: &EvalOptions) -> Result<Vec<(String, f64)>> {
    let Some((pred, real, per_clip)) = forecast_frames(p, world, painter, planned)? else { return Ok(Vec::new()) };
    let mut out = vec![
        ("forecast_psnr_db".to_string(), crate::image_tokenizer::quality::psnr(&pred, &real, 1.0)?),
        ("forecast_ssim".to_string(), crate::image_tokenizer::quality::ssim(&pred, &real, 1.0)?),
    ];
    if !opts.lpips_weights.is_empty() {
        let net = crate::image_tokenizer::perceptual::Lpips::load(Path::new(&opts.lpips_weights), &[64, 128, 256, 512, 512], Device::Cpu)
            .with_context(|| format!("eval.lpips_weights = {}", opts.lpips_weights))?;
        let d = tch::no_grad(|| net.forward(&(&pred * 2.0 - 1.0), &(&real * 2.0 - 1.0)))?;
        out.push(("forecast_lpips".into(), d.mean(Kind::Float).double_value(&[])));
    }
    if !opts.i3d_torchscript.is_empty() {
        let i3d = tch::CModule::load(&opts.i3d_torchscript).with_context(|| format!("eval.i3d_torchscript = {}: not a TorchScript module", opts.i3d_torchscript))?;
        // [N·T, 3, H, W] → [N, 3, T, 224, 224] in [−1, 1].
        let clips = |x: &Tensor| -> Result<Tensor> {
            let x = x.f_upsample_bilinear2d([224, 224], false, None, None)? * 2.0 - 1.0;
            let n = x.size()[0] / per_clip as i64;
            Ok(x.f_view([n, per_clip as i64, 3, 224, 224])?.f_permute([0, 2, 1, 3, 4])?.f_contiguous()?)
        };
        let feats = |x: &Tensor| -> Result<Tensor> {
            let input = clips(x)?;
            let f = tch::no_grad(|| i3d.forward_ts(&[input]))?;
            Ok(f.f_flatten(1, -1)?.f_to_kind(Kind::Double)?)
        };
        out.push(("forecast_fvd".into(), crate::metrics::frechet::frechet_distance_features(&feats(&real)?, &feats(&pred)?)?));
    }
    Ok(out)
}

fn image_tensor(img: &RgbImage) -> Result<Tensor> {
    let (w, h) = img.dimensions();
    Ok(Tensor::from_slice(img.as_raw()).f_view([h as i64, w as i64, 3])?.f_permute([2, 0, 1])?.f_to_kind(Kind::Float)? / 255.0)
}

/// Context-frame codes the learned decoder conditions on: the clip's current frame.
fn context_codes(p: &LoadedPlanner, c: &PlannedClip) -> Result<Vec<Vec<i64>>> {
    let rec = p.dataset.get(c.clip)?;
    let nc = p.builder.facts.context_tokens;
    let ctx = rec["context"].ints()?;
    Ok((0..2).map(|k| {
        let f = c.current.saturating_sub(1 - k);
        ctx[f * nc..(f + 1) * nc].to_vec()
    }).collect())
}

pub(crate) fn output_dir(p: &LoadedPlanner, out: &str, default: &str) -> Result<PathBuf> {
    let dir = if out.is_empty() {
        // <run>/checkpoints/step-N → <run>/<default>
        p.checkpoint.parent().and_then(Path::parent).map(|r| r.join(default)).unwrap_or_else(|| PathBuf::from(default))
    } else {
        PathBuf::from(out)
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir)
}

/// Writes the BEV plot and forecast strip of each planned clip.
pub(crate) fn write_pictures(p: &LoadedPlanner, painter: &FramePainter, planned: &[PlannedClip], cases: &[EvalCase], cv: &[Vec<[f64; 3]>], bev: &BevConfig, dir: &Path) -> Result<Vec<(PathBuf, Option<PathBuf>)>> {
    let mut written = Vec::new();
    for ((c, case), cv) in planned.iter().zip(cases).zip(cv) {
        let extra = [BevTrajectory { points: cv, color: [150, 150, 150] }];
        let bev_path = dir.join(format!("bev-clip{:05}.png", c.clip));
        save_bev(&bev_path, &render_bev(case, Some(&c.waypoints), &extra, bev))?;
        let strip_path = if c.output.frames.is_empty() {
            None
        } else {
            let rec = p.dataset.get(c.clip)?;
            let nd = p.builder.facts.dynamic_tokens;
            let dynamic = rec["dynamic"].ints()?;
            let stride = p.builder.data.future_stride;
            let truth: Vec<Vec<u32>> = (1..=c.output.frames.len()).map(|k| {
                let f = c.current + k * stride;
                dynamic[f * nd..(f + 1) * nd].iter().map(|&v| v as u32).collect()
            }).collect();
            let path = dir.join(format!("forecast-clip{:05}.png", c.clip));
            painter.strip(&context_codes(p, c)?, &truth, &c.output.frames)?.save(&path).with_context(|| format!("cannot write {}", path.display()))?;
            Some(path)
        };
        written.push((bev_path, strip_path));
    }
    Ok(written)
}

/// Predictions in the `pwm eval --predictions` file format.
fn predictions_json(cases: &[EvalCase], preds: &[Vec<[f64; 3]>], style: PlanningStyle) -> serde_json::Value {
    let rows: Vec<_> = cases
        .iter()
        .zip(preds)
        .map(|(c, p)| {
            let wps: Vec<Vec<f64>> = p.iter().map(|w| if style == PlanningStyle::Navsim { w.to_vec() } else { w[..2].to_vec() }).collect();
            serde_json::json!({ "sample_token": c.token, "waypoints": wps })
        })
        .collect();
    serde_json::Value::Array(rows)
}

/// One held-out clip's numbers, for studies that bootstrap over scenes: L2 (m) and collision
/// (%) averaged over 1/2/3 s under both protocols, and the PSNR of its forecast frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipScore {
    pub clip: u64,
    pub l2_default: f64,
    pub l2_uniad: f64,
    pub collision_default: f64,
    pub collision_uniad: f64,
    /// None with forecasting off.
    pub forecast_psnr_db: Option<f64>,
}

/// Per-clip scores of a checkpoint and of constant velocity on the same clips (the first
/// `opts.clips` held-out ones, all with 0). A clip's score is [`score`] of that clip alone, so
/// the mean over clips is the pooled collision rate, and the pooled L2 where every waypoint is
/// present.
pub fn clip_scores(checkpoint: &Path, opts: &EvalOptions) -> Result<ClipScores> {
    let device = crate::runtime::resolve_device(opts.device, 0)?;
    let shards = (!opts.shards.is_empty()).then(|| Path::new(&opts.shards));
    let p = LoadedPlanner::load(checkpoint, device, shards)?;
    let world = world_of(&p)?;
    let painter = FramePainter::from_meta(&p.dataset.index.meta)?;
    let planned = plan_clips(&p, opts.clips, opts.batch_size)?;
    let cases = cases_of(&p, world.as_ref(), &planned, p.builder.data.waypoints, false)?;
    let one = |case: &EvalCase, pred: &[[f64; 3]], clip: u64, psnr: Option<f64>| -> Result<ClipScore> {
        let m = score(std::slice::from_ref(case), &[pred.to_vec()], &opts.scoring)?;
        let v = |h: &crate::eval::Horizons| h.avg.unwrap_or(f64::NAN);
        Ok(ClipScore { clip, l2_default: v(&m.l2_m.default), l2_uniad: v(&m.l2_m.uniad), collision_default: v(&m.collision_pct.default), collision_uniad: v(&m.collision_pct.uniad), forecast_psnr_db: psnr })
    };
    let (mut ours, mut cv) = (Vec::new(), Vec::new());
    for (c, case) in planned.iter().zip(&cases) {
        // Forecast PSNR needs the rendered ground truth: synthetic shards only.
        let forecast = match &world {
            Some(w) => forecast_frames(&p, w, &painter, std::slice::from_ref(c))?,
            None => None,
        };
        let psnr = match forecast {
            Some((pred, real, _)) => Some(crate::image_tokenizer::quality::psnr(&pred, &real, 1.0)?),
            None => None,
        };
        ours.push(one(case, &c.waypoints, c.clip, psnr)?);
        cv.push(one(case, &constant_velocity(case, true), c.clip, None)?);
    }
    let attention = attention_report(&p, &planned, opts.attention_clips)?;
    Ok(ClipScores { ours, constant_velocity: cv, attention })
}

/// Where the action queries attend on the first `clips` planned clips (None for 0).
fn attention_report(p: &LoadedPlanner, planned: &[PlannedClip], clips: usize) -> Result<Option<attention_share::AttentionReport>> {
    if clips == 0 {
        return Ok(None);
    }
    let per_clip = planned.iter().take(clips).map(|c| attention_share::clip_report(p, c.clip, &c.output)).collect::<Result<Vec<_>>>()?;
    Ok(Some(attention_share::summarise(&per_clip)))
}

/// What [`clip_scores`] measured.
pub struct ClipScores {
    /// The planner's scores, one per clip.
    pub ours: Vec<ClipScore>,
    /// Constant velocity on the same clips.
    pub constant_velocity: Vec<ClipScore>,
    /// Where the action queries attend, on the first `eval.attention_clips` clips.
    pub attention: Option<attention_share::AttentionReport>,
}

/// Everything `pwm eval --checkpoint` measured, for callers that render their own report (the demo).
pub struct Evaluation {
    pub report: EvalReport,
    pub dir: PathBuf,
    pub pictures: Vec<(PathBuf, Option<PathBuf>)>,
}

/// Evaluates a fine-tuning checkpoint (see the module docs).
pub fn evaluate_checkpoint(checkpoint: &Path, opts: &EvalOptions, out: Option<&Path>) -> Result<Evaluation> {
    let device = crate::runtime::resolve_device(opts.device, 0)?;
    let shards = (!opts.shards.is_empty()).then(|| Path::new(&opts.shards));
    let mut p = LoadedPlanner::load(checkpoint, device, shards)?;
    p.all_records = opts.all_records;
    let world = world_of(&p)?;
    let data = &p.builder.data;
    let real_style = p.builder.facts.real.as_ref().map(|r| r.style.clone());
    let with_pdm = data.style == PlanningStyle::Navsim && data.waypoints == 8 && real_style.as_deref().is_none_or(|s| s == "navsim");
    let dir = match out {
        Some(d) => { std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?; d.to_path_buf() }
        None => output_dir(&p, &opts.out, "eval")?,
    };
    let planned = plan_clips(&p, opts.clips, opts.batch_size)?;
    let cases = cases_of(&p, world.as_ref(), &planned, data.waypoints, with_pdm)?;
    let ours: Vec<Vec<[f64; 3]>> = planned.iter().map(|c| c.waypoints.clone()).collect();
    let cv: Vec<Vec<[f64; 3]>> = cases.iter().map(|c| constant_velocity(c, true)).collect();
    let mut report = EvalReport::default();
    report.methods.push(score(&cases, &ours, &opts.scoring)?.named("PWM (pwm)"));
    if !opts.compare.is_empty() {
        let mut other = LoadedPlanner::load(Path::new(&opts.compare), device, shards)?;
        other.all_records = opts.all_records;
        if other.eval_clips() != p.eval_clips() || other.builder.eval_current() != p.builder.eval_current() {
            bail!("eval.compare = {}: its held-out clips or evaluation frame differ from {}'s", opts.compare, checkpoint.display());
        }
        let theirs: Vec<Vec<[f64; 3]>> = plan_clips(&other, opts.clips, opts.batch_size)?.into_iter().map(|c| c.waypoints).collect();
        report.methods.push(score(&cases, &theirs, &opts.scoring)?.named(opts.compare_name.clone()));
    }
    if opts.mlp_scenes > 0 {
        let first_eval = p.eval_clips().start as usize;
        let scenes = first_eval.saturating_sub(opts.mlp_scenes)..first_eval;
        let train = match &world {
            Some(w) => synthetic_cases(w, scenes, data.current_range(p.builder.facts.frames).start, 2, data.waypoints, false)?,
            None => scenes.map(|i| case_of(&p, None, i as u64, p.builder.eval_current(), data.waypoints, false)).collect::<Result<_>>()?,
        };
        if !train.is_empty() {
            let mlp = EgoMlp::fit(&train, &opts.mlp)?;
            report.methods.push(score(&cases, &mlp.predict(&cases)?, &opts.scoring)?.named("ego-status MLP"));
            report.extra.insert("mlp_train_cases".into(), train.len() as f64);
        }
    }
    report.methods.push(score(&cases, &cv, &opts.scoring)?.named("constant velocity"));
    let painter = FramePainter::from_meta(&p.dataset.index.meta)?;
    if let Some(w) = &world {
        report.extra.extend(forecast_quality(&p, w, &painter, &planned, opts)?);
    }
    if let Some(a) = attention_report(&p, &planned, opts.attention_clips)? {
        report.extra.extend(a.metrics());
    }
    let secs: Vec<f64> = planned.iter().map(|c| c.seconds).collect();
    report.extra.insert("plan_latency_ms_mean".into(), 1e3 * secs.iter().sum::<f64>() / secs.len().max(1) as f64);
    report.extra.insert("plan_forward_calls".into(), planned.first().map_or(0, |c| c.output.forward_calls) as f64);
    report.extra.insert("clips".into(), planned.len() as f64);
    let what = match &real_style {
        Some(s) => format!("{s} samples (shard records {:?}, {})", p.eval_clips(), p.dataset.dir.display()),
        None => format!("synthetic clips (scenes {:?}), current frame {} of each", p.eval_clips(), p.builder.eval_current()),
    };
    report.notes.push(format!(
        "{} held-out {what}; {} style, {} waypoints at 0.5 s; forecasting {} frame(s); device {}.",
        planned.len(), format!("{:?}", data.style).to_lowercase(), data.waypoints, data.future_frames, opts.device
    ));
    if real_style.is_some() {
        report.notes.push("Forecast PSNR / SSIM / LPIPS / FVD are computed on synthetic shards only (they compare with the rendered ground truth).".into());
    }
    if with_pdm && world.is_none() {
        report.approximate = APPROXIMATE_PDMS.iter().map(|s| s.to_string()).collect();
        report.notes.push(format!(
            "PDMS without map files: the drivable area is a {} m-half-width corridor around the logged ego path (extended {} m straight at both ends), the route centre line is that path, there are no lanes or intersections (the multi-lane and intersection rules are off) and the speed limit is max({} m/s, 1.2 × the fastest logged speed); DAC, EP and hence PDMS are approximate. NC, TTC and comfort use the logged agents and the planner's trajectory only.",
            crate::eval::real_cases::CORRIDOR_HALF_WIDTH_M, crate::eval::real_cases::EXTENSION_M, crate::eval::real_cases::MIN_SPEED_LIMIT_MPS
        ));
    }
    let n = opts.pictures.min(planned.len());
    let pictures = write_pictures(&p, &painter, &planned[..n], &cases[..n], &cv[..n], &opts.bev, &dir)?;
    let preds = dir.join(crate::file_names::PREDICTIONS);
    crate::io::durable::write_atomic(&preds, &serde_json::to_vec_pretty(&predictions_json(&cases, &ours, data.style))?)?;
    if with_pdm && real_style.is_some() {
        // Real NAVSIM scenes: also the file the official NAVSIM scorer reads.
        let rows: Vec<(String, Vec<[f64; 3]>)> = cases.iter().zip(&ours).map(|(c, p)| (c.token.clone(), p.clone())).collect();
        let path = dir.join(crate::file_names::NAVSIM_SUBMISSION);
        crate::eval::navsim_submission::write(&path, &opts.submission, &rows)?;
        report.notes.push(format!("NAVSIM submission ({} scenes) for the official scorer: {} (docs/data/pwm_release.md).", rows.len(), path.display()));
    }
    report.write(&dir)?;
    Ok(Evaluation { report, dir, pictures })
}

/// `pwm eval --checkpoint DIR [--set eval.key=value]...`.
pub fn eval_checkpoint(checkpoint: &Path, sets: &[String], out: Option<&Path>) -> Result<()> {
    let opts: EvalOptions = command_options("eval", "pwm eval", sets)?;
    let ev = evaluate_checkpoint(checkpoint, &opts, out)?;
    println!("{}", ev.report.markdown());
    println!("report: {}", ev.dir.display());
    Ok(())
}
