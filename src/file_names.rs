//! The names of pwm's files and directories, in one place: the run directory, a checkpoint,
//! token shards, and the reports the commands write. docs/FORMATS.md describes each format.
//! (The names of formats pwm only reads, such as a Hugging Face model directory's, live with
//! their readers.)

/// Default parent of run directories (`checkpoints/<run.name>/`), relative to the working
/// directory.
pub const RUNS_HOME: &str = "checkpoints";

// The run directory.

/// The resolved config of a run (every default filled in).
pub const RUN_CONFIG: &str = "config.toml";
/// One JSON object per logged step.
pub const METRICS_LOG: &str = "metrics.jsonl";
/// One JSON object per evaluation.
pub const EVAL_LOG: &str = "eval.jsonl";
/// TensorBoard event files and profiler traces.
pub const TENSORBOARD_DIR: &str = "tb";
/// The committed checkpoints of a run (`step-<8 digits>/`).
pub const CHECKPOINTS_DIR: &str = "checkpoints";

// A checkpoint.

/// The file that makes a directory a checkpoint.
pub const MANIFEST: &str = "manifest.json";
/// Model weights (Hugging Face key names for the transformer).
pub const MODEL_FILE: &str = "model.safetensors";
/// Tensors a schedule adds to its checkpoints (a discriminator, a frozen Q_h).
pub const EXTRA_FILE: &str = "extra.safetensors";

/// The optimizer shard rank `rank` writes.
pub fn optimizer_shard(rank: usize) -> String {
    format!("optim-rank{rank:05}.safetensors")
}

// Token shards.

/// The index of a shard directory.
pub const SHARD_INDEX: &str = "index.json";
/// The text tokenizer of a shard directory (Hugging Face `tokenizers` format).
pub const TEXT_TOKENIZER: &str = "tokenizer.json";

// Reports.

/// `pwm eval`: every metric as JSON.
pub const EVAL_REPORT_JSON: &str = "metrics.json";
/// `pwm eval` and `pwm demo`: the Markdown report.
pub const REPORT_MD: &str = "report.md";
/// `pwm eval`: the trajectories each method predicted.
pub const PREDICTIONS: &str = "predictions.json";
/// `pwm eval` on real NAVSIM shards: the predictions for NAVSIM's official scorer.
pub const NAVSIM_SUBMISSION: &str = "submission.pkl";
/// `pwm plan`: waypoints, answers and forecasts per clip.
pub const PLANS: &str = "plan.json";
