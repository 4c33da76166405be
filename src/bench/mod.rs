//! `pwm bench …`: benchmarks that print one JSON object per line (never timed tests).
//!
//! Every line carries `bench`, `impl` = "pwm", `device`, `date` and `commit`, so results can go
//! straight into `benches/results.jsonl` next to the PyTorch reference's lines
//! (`benches/reference/pwm_reference.py` prints the same fields with `impl` = "torch").
//!
//! | bench | what one measured step is |
//! |---|---|
//! | `data` | synthetic frames/s, loader batches/s ([`data`]) |
//! | `tokenizer` | encode (image → codes) and decode (codes → image) of Q_l at 128×224 and Q_h at 256×448 ([`models`]) |
//! | `comm` | all-reduce bandwidth ([`models`]) |
//! | `pretrain` | forward + DFL + backward + AdamW step on the video pretraining sequence ([`training`]) |
//! | `train` | the same on the nuScenes planning sequence with the planning heads and losses ([`training`]) |
//! | `forecast` | KV-cached frame-at-a-time forecasting at batch 1 ([`inference`]) |
//! | `plan` | KV-cached planning (prefill, answer, frames, action queries) at batch 1, then the batched planner's samples/s over a sweep of batches ([`inference`]) |
//! | `attention` | attention for the PWM mask, masked SDPA against prefix attention, on the `train` batch: differences and fwd+bwd time ([`attention`]) |
//! | `fused` | each fused CUDA kernel against the composition it replaces: differences and fwd+bwd time ([`fused`]) |
//! | `checkpoint` | the training stall of one save, synchronous vs asynchronous, of the engine's state for the model of `--size` ([`checkpoint`]) |
//!
//! The model benchmarks use random, seeded weights and random codes: speed and memory do not
//! depend on the values. `--size` picks the paper's transformer (1.49 B parameters, vocabulary
//! 66690) or a tiny one with a small vocabulary and the SAME sequence layouts (for CPU checks).

pub mod attention;
mod checkpoint;
mod corpora;
mod cuda_mem;
mod data;
pub mod flops;
pub mod fused;
mod inference;
mod models;
mod training;

use anyhow::{bail, Result};
use serde_json::{json, Value};
use std::io::Write;
use std::time::Instant;
use tch::{Device, Kind};

/// Command-line options of `pwm bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// data, tokenizer, pretrain, train, forecast, plan, comm, checkpoint, fused, attention
    pub which: String,
    /// cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Model size of tokenizer / pretrain / train / forecast / plan: tiny or paper (default: paper on cuda,
    /// tiny on cpu).
    #[arg(long)]
    pub size: Option<String>,
    /// Measured steps (iterations) after the warm-up (default 10 on cuda, 3 on cpu).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Warm-up steps, not measured (default 3 on cuda, 1 on cpu).
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Batch of pretrain / train (default 4; 1 for the paper size on cpu), tokenizer (default 8;
    /// 1 for the paper size on cpu) and plan's batched planner (default: a sweep, 4 to 64 on cuda,
    /// 2 to 8 on cpu; batch 1 is always timed first).
    #[arg(long)]
    pub batch: Option<i64>,
    /// Frames of the pretraining clip / forecasting history (default 24, the paper's).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Parameter dtype: fp32 or bf16 (default bf16 on cuda and for the paper size on cpu,
    /// fp32 for tiny on cpu).
    #[arg(long)]
    pub dtype: Option<String>,
    /// libtorch intra-op CPU threads (default: libtorch's choice).
    #[arg(long)]
    pub threads: Option<i32>,
    /// tokenizer only: write the config, weights, inputs and outputs to this directory (what
    /// `benches/reference/tokenizer_reference.py selfcheck` compares the PyTorch network with).
    #[arg(long)]
    pub dump: Option<std::path::PathBuf>,
    /// Model benchmarks: after the measured steps, run up to 3 more under libtorch's profiler,
    /// write their Chrome trace to DIR/<bench>-<part>.trace.json and print a JSON line with the
    /// device time per kernel category and the top kernels (the measured steps stay unprofiled).
    #[arg(long, value_name = "DIR")]
    pub profile: Option<std::path::PathBuf>,
    /// pretrain / train: the gradient reduction of a data-parallel step, over a one-rank
    /// communicator (NCCL on CUDA): `none` (default), `after` (all-reduce the flat gradient in
    /// 25 MiB buckets after backward, as the engine does by default) or `overlap` (buckets
    /// all-reduced from the gradient hooks during backward, `dist.overlap_grad_reduce`), to
    /// measure what each costs on one card.
    #[arg(long, default_value = "none")]
    pub grad_reduce: String,
    /// Model benchmarks: run the unfused qk-LayerNorm + rotary and residual ops even where the
    /// fused CUDA kernels are compiled in (`model.fused_kernels = false`), for an A/B.
    #[arg(long)]
    pub unfused: bool,
    /// pretrain / train: the AdamW step as the composition of libtorch ops instead of the one
    /// fused kernel (`optim.fused = false`), for an A/B.
    #[arg(long)]
    pub unfused_adamw: bool,
    /// pretrain / train: `model.attention` of the model, `bounded` (default: training's default),
    /// `mask` or `prefix` (docs/ATTENTION.md), for an A/B of the whole step.
    #[arg(long, default_value = crate::config::AttentionKernel::default().as_str())]
    pub attention: String,
}

impl BenchArgs {
    /// Arguments for `which` on `device` with every other option at its default.
    pub fn new(which: &str, device: &str) -> Self {
        Self { which: which.into(), device: device.into(), size: None, steps: None, warmup: None, batch: None, frames: None, dtype: None, threads: None, dump: None, profile: None, grad_reduce: "none".into(), unfused: false, unfused_adamw: false, attention: crate::config::AttentionKernel::default().as_str().into() }
    }
}

/// Model size of the model benchmarks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Size {
    Tiny,
    Paper,
}

impl Size {
    pub fn name(self) -> &'static str {
        match self {
            Size::Tiny => "tiny",
            Size::Paper => "paper",
        }
    }
}

/// Resolved options shared by the model benchmarks.
#[derive(Debug, Clone)]
pub struct Ctx {
    pub device: Device,
    /// The name printed in `device`: the CUDA device's name or "cpu".
    pub device_name: String,
    pub size: Size,
    pub kind: Kind,
    pub steps: usize,
    pub warmup: usize,
    pub batch: Option<i64>,
    pub frames: Option<usize>,
    /// The benchmark's name, for the profile lines and trace files.
    pub which: String,
    /// Where `--profile` writes traces (None: no profiling).
    pub profile: Option<std::path::PathBuf>,
    /// `--grad-reduce`.
    pub grad_reduce: training::GradReduce,
    /// `--unfused`.
    pub unfused: bool,
    /// `--unfused-adamw`.
    pub unfused_adamw: bool,
    /// `--attention`.
    pub attention: crate::config::AttentionKernel,
}

impl Ctx {
    fn new(a: &BenchArgs) -> Result<Self> {
        let device = models::device_of(&a.device)?;
        let cuda = device.is_cuda();
        let size = match a.size.as_deref() {
            None if cuda => Size::Paper,
            None => Size::Tiny,
            Some("tiny") => Size::Tiny,
            Some("paper") => Size::Paper,
            Some(other) => bail!("--size {other:?}: expected tiny or paper"),
        };
        let kind = match a.dtype.as_deref() {
            None if cuda || size == Size::Paper => Kind::BFloat16,
            None => Kind::Float,
            Some("bf16") => Kind::BFloat16,
            Some("fp32") => Kind::Float,
            Some(other) => bail!("--dtype {other:?}: expected fp32 or bf16"),
        };
        let steps = a.steps.unwrap_or(if cuda { 10 } else { 3 }).max(1);
        let warmup = a.warmup.unwrap_or(if cuda { 3 } else { 1 });
        if let Some(t) = a.threads {
            if t < 1 {
                bail!("--threads must be at least 1");
            }
            tch::set_num_threads(t);
        }
        if a.batch.is_some_and(|b| b < 1) || a.frames == Some(0) {
            bail!("--batch and --frames must be at least 1");
        }
        if let Some(dir) = &a.profile {
            if !crate::observe::profiler::Profiler::available() {
                bail!("--profile: this build has no profiler (csrc/profiler.cpp did not compile; see the build warnings)");
            }
            std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("--profile {}: cannot create the directory: {e}", dir.display()))?;
        }
        Ok(Self {
            device,
            device_name: device_name(device),
            size,
            kind,
            steps,
            warmup,
            batch: a.batch,
            frames: a.frames,
            which: a.which.clone(),
            profile: a.profile.clone(),
            grad_reduce: a.grad_reduce.parse()?,
            unfused: a.unfused,
            unfused_adamw: a.unfused_adamw,
            attention: a.attention.parse().map_err(|e| anyhow::anyhow!("--attention: {e}"))?,
        })
    }

    /// The model of `--size`, with the fused kernels off under `--unfused` and `--attention`.
    pub fn model_config(&self) -> crate::model::PhiConfig {
        crate::model::PhiConfig { fused_kernels: !self.unfused, attention: self.attention, ..flops::model_config(self.size) }
    }

    /// Short dtype name for the JSON lines.
    pub fn dtype(&self) -> &'static str {
        dtype_name(self.kind)
    }

    /// Peak bf16 TFLOP/s of the device (None on the CPU and for devices not in the table).
    pub fn peak_tflops(&self) -> Option<f64> {
        if self.device.is_cuda() {
            crate::observe::peak_tflops(&self.device_name)
        } else {
            None
        }
    }

    /// Fields every model-benchmark line starts with.
    pub fn base_fields(&self) -> Value {
        json!({
            "size": self.size.name(),
            "dtype": self.dtype(),
            "threads": tch::get_num_threads(),
            "weights": "random (seeded)",
        })
    }

    /// [`Self::base_fields`] of the transformer benches, which also say whether the fused
    /// kernels ran (the tokenizer bench has no such kernels, and its line must keep the
    /// PyTorch reference's fields).
    pub fn transformer_fields(&self) -> Value {
        merge(self.base_fields(), json!({ "fused_kernels": crate::runtime::fused_ops::fused_available(self.device) && !self.unfused, "attention": self.attention.as_str() }))
    }

    /// Waits for the device's queued work (CUDA); a no-op on the CPU.
    pub fn sync(&self) {
        if let Device::Cuda(i) = self.device {
            tch::Cuda::synchronize(i as i64);
        }
    }
}

pub fn dtype_name(kind: Kind) -> &'static str {
    match kind {
        Kind::BFloat16 => "bf16",
        Kind::Half => "fp16",
        Kind::Float => "fp32",
        _ => "other",
    }
}

/// "cpu", or the CUDA device's name (as `nvidia-smi` gives it; the MFU table keys on it).
pub fn device_name(device: Device) -> String {
    match device {
        Device::Cuda(_) => crate::runtime::cuda_device_name().unwrap_or_else(|| "cuda".into()),
        _ => "cpu".into(),
    }
}

/// Fields every result line carries.
pub fn header(bench: &str, device: &str) -> Value {
    json!({
        "bench": bench,
        "impl": "pwm",
        "device": device,
        "date": today(),
        "commit": crate::code_version(),
    })
}

/// Merges `fields` into the header and prints the line.
pub fn emit(bench: &str, device: &str, fields: Value) -> Value {
    let mut line = header(bench, device);
    if let (Some(l), Some(f)) = (line.as_object_mut(), fields.as_object()) {
        for (k, v) in f {
            l.insert(k.clone(), v.clone());
        }
    }
    print_line(&line.to_string());
    line
}

/// Writes one line to stdout and flushes it. A closed pipe (`pwm bench data | head -1`) ends
/// the process quietly with status 0, as Unix filters do, instead of panicking like `println!`.
pub fn print_line(line: &str) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = writeln!(out, "{line}").and_then(|_| out.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("pwm bench: cannot write to stdout: {e}");
        std::process::exit(1);
    }
}

fn today() -> String {
    std::process::Command::new("date")
        .args(["-u", "+%Y-%m-%d"])
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

/// Wall-clock times of the measured steps, in milliseconds.
#[derive(Debug, Clone)]
pub struct Timing {
    pub ms: Vec<f64>,
}

impl Timing {
    pub fn median(&self) -> f64 {
        median(&self.ms)
    }
    pub fn min(&self) -> f64 {
        self.ms.iter().copied().fold(f64::INFINITY, f64::min)
    }
    pub fn max(&self) -> f64 {
        self.ms.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    }
}

pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

/// Runs `f` `ctx.warmup` times unmeasured, then `ctx.steps` times, each timed from a
/// synchronised device to a synchronised device. `probe` (if any) is told when the warm-up
/// ends. With `--profile`, up to 3 more runs follow under the profiler ([`profile_steps`]);
/// `part` names them.
pub fn time_steps(ctx: &Ctx, part: &str, probe: Option<&mut cuda_mem::MemProbe>, mut f: impl FnMut() -> Result<()>) -> Result<Timing> {
    for _ in 0..ctx.warmup {
        f()?;
    }
    ctx.sync();
    if let Some(p) = probe {
        p.after_warmup();
    }
    let mut ms = Vec::with_capacity(ctx.steps);
    for _ in 0..ctx.steps {
        ctx.sync();
        let t0 = Instant::now();
        f()?;
        ctx.sync();
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    if ctx.profile.is_some() {
        // A profiler that fails (e.g. CUPTI missing on a GPU machine) costs the profile only,
        // not the measurement.
        if let Err(e) = profile_steps(ctx, part, ctx.steps.min(3), f) {
            tracing::warn!("--profile: {part} was not profiled: {e:#}");
            emit(&ctx.which, &ctx.device_name, merge(ctx.base_fields(), json!({ "profile": part, "profile_error": format!("{e:#}") })));
        }
    }
    Ok(Timing { ms })
}

/// The mean time of `ctx.steps` runs of `f` back to back, from one synchronised device to the
/// next (after `f`'s warm-up in [`time_steps`]): what a step costs in a run, where work one
/// step leaves in flight (the optimizer beside the next forward, `optim::PipelinedStep`)
/// overlaps the next; [`time_steps`]' per-step synchronisation hides that.
pub fn time_back_to_back(ctx: &Ctx, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    ctx.sync();
    let t0 = Instant::now();
    for _ in 0..ctx.steps {
        f()?;
    }
    ctx.sync();
    Ok(t0.elapsed().as_secs_f64() * 1e3 / ctx.steps.max(1) as f64)
}

/// Runs `f` `n` times under libtorch's profiler, saves the Chrome trace to
/// `<profile dir>/<bench>-<part>.trace.json` and prints the summary line (`profile` = part).
fn profile_steps(ctx: &Ctx, part: &str, n: usize, mut f: impl FnMut() -> Result<()>) -> Result<()> {
    let Some(dir) = &ctx.profile else { return Ok(()) };
    let trace = dir.join(format!("{}-{part}.trace.json", ctx.which));
    ctx.sync();
    let profiler = crate::observe::profiler::Profiler::start(ctx.device.is_cuda())?;
    for _ in 0..n {
        f()?;
    }
    ctx.sync();
    let profile = profiler.stop(Some(&trace))?;
    let fields = merge(ctx.base_fields(), json!({ "profile": part, "trace": trace.display().to_string() }));
    emit(&ctx.which, &ctx.device_name, merge(fields, profile.summary(n, 15)));
    Ok(())
}

/// `a` with the fields of `b` added (b wins).
pub fn merge(mut a: Value, b: Value) -> Value {
    if let (Some(a), Some(b)) = (a.as_object_mut(), b.as_object()) {
        for (k, v) in b {
            a.insert(k.clone(), v.clone());
        }
    }
    a
}

/// Rounds to `digits` decimals for readable JSON.
pub fn round(x: f64, digits: i32) -> f64 {
    let p = 10f64.powi(digits);
    (x * p).round() / p
}

/// Runs the named benchmark.
pub fn run(args: &BenchArgs) -> Result<()> {
    let device = args.device.as_str();
    if args.dump.is_some() && args.which != "tokenizer" {
        bail!("--dump is an option of `pwm bench tokenizer` only");
    }
    match args.which.as_str() {
        "data" => data::run(device),
        "tokenizer" => models::tokenizer(&Ctx::new(args)?, args.dump.as_deref()),
        "comm" => models::comm(device),
        "pretrain" => training::pretrain(&Ctx::new(args)?),
        "train" => training::train(&Ctx::new(args)?),
        "forecast" => inference::forecast(&Ctx::new(args)?),
        "plan" => inference::plan(&Ctx::new(args)?),
        "checkpoint" => checkpoint::run(&Ctx::new(args)?),
        "fused" => fused::run(&Ctx::new(args)?),
        "attention" => attention::run(&Ctx::new(args)?),
        other => bail!("benchmark {other:?} is not available (have: data, tokenizer, pretrain, train, forecast, plan, comm, checkpoint, fused, attention)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_the_device_and_size() {
        let c = Ctx::new(&BenchArgs::new("train", "cpu")).unwrap();
        assert_eq!((c.size, c.kind, c.steps, c.warmup), (Size::Tiny, Kind::Float, 3, 1));
        assert_eq!(c.device_name, "cpu");
        assert!(c.peak_tflops().is_none());
        let paper = Ctx::new(&BenchArgs { size: Some("paper".into()), ..BenchArgs::new("pretrain", "cpu") }).unwrap();
        assert_eq!((paper.size, paper.kind), (Size::Paper, Kind::BFloat16), "bf16 so that the paper size fits in RAM");
        assert!(!training::with_optimizer(&paper), "paper size on the CPU: forward + backward only");
        assert!(training::with_optimizer(&c));
        assert!(Ctx::new(&BenchArgs { dtype: Some("fp8".into()), ..BenchArgs::new("train", "cpu") }).is_err());
        let e = Ctx::new(&BenchArgs { attention: "flex".into(), ..BenchArgs::new("train", "cpu") }).unwrap_err().to_string();
        assert!(e.contains("--attention") && e.contains("`prefix`"), "{e}");
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
    }
}
