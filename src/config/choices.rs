//! The closed sets of values a config key may take (`run.schedule`, `run.precision`,
//! `optim.decay`, …), as enums: the compiler checks every `match` on them, and a value outside
//! the set is a one-line error that names the key and lists the allowed spellings:
//!
//! ```text
//! config run.toml: key `optim.decay`: unknown variant `cosin`, expected one of `constant`, `cosine`, `linear`
//! ```
//!
//! The TOML spelling of every value is fixed (configs and run directories in the wild use it);
//! `Display` prints that spelling, so messages and the resolved `config.toml` show what a user
//! would write.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Declares a config choice: the enum, its TOML spellings, `Default` and `Display`.
/// A macro rather than nine hand-written copies: one list per setting keeps each variant and
/// its spelling side by side.
macro_rules! choice {
    ($(#[$meta:meta])* $name:ident, default $default:ident { $($(#[$vmeta:meta])* $variant:ident = $text:literal,)+ }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        pub enum $name {
            $($(#[$vmeta])* #[serde(rename = $text)] $variant,)+
        }

        impl $name {
            /// Every value, in declaration order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            /// The TOML spelling.
            pub fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text,)+
                }
            }
        }

        impl Default for $name {
            fn default() -> Self {
                $name::$default
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        /// Parses the TOML spelling (for command-line flags that take the same values).
        impl std::str::FromStr for $name {
            type Err = anyhow::Error;
            fn from_str(text: &str) -> anyhow::Result<Self> {
                $name::ALL.iter().copied().find(|v| v.as_str() == text).ok_or_else(|| {
                    let allowed: Vec<String> = $name::ALL.iter().map(|v| format!("`{v}`")).collect();
                    anyhow::anyhow!("unknown value `{text}`, expected one of {}", allowed.join(", "))
                })
            }
        }
    };
}

choice! {
    /// `run.schedule`: what `pwm train` trains.
    Schedule, default TestLm {
        /// The engine's own test language model on generated text (spelled `engine` in configs).
        TestLm = "engine",
        /// The context-guided image tokenizer (VQ-GAN), either stage.
        Tokenizer = "tokenizer",
        /// PWM pretraining on token shards (video, captioning, text).
        Pretrain = "pretrain",
        /// Planning fine-tuning.
        Finetune = "finetune",
    }
}

choice! {
    /// `run.precision`: the parameter dtype.
    Precision, default Auto {
        /// bf16 on CUDA, fp32 on CPU.
        Auto = "auto",
        Fp32 = "fp32",
        /// bf16 parameters with fp32 master weights and moments.
        Bf16 = "bf16",
        /// fp16 parameters with a dynamic loss scaler.
        Fp16 = "fp16",
    }
}

choice! {
    /// `optim.decay`: the learning-rate shape after warm-up.
    Decay, default Constant {
        Constant = "constant",
        /// Cosine from the peak to `optim.min_lr` at `train.steps`.
        Cosine = "cosine",
        /// Linear from the peak to `optim.min_lr` at `train.steps`.
        Linear = "linear",
    }
}

choice! {
    /// `optim.nonfinite`: what a non-finite loss or gradient norm does.
    NonFinite, default Stop {
        /// Stop the run with a clear message.
        Stop = "stop",
        /// Skip the step, at most `optim.max_skips` times in a run.
        Skip = "skip",
    }
}

choice! {
    /// `checkpoint.resume`: whether a run directory with checkpoints is resumed.
    ResumePolicy, default Auto {
        /// Resume from the newest valid checkpoint when there is one.
        Auto = "auto",
        /// Refuse to start when the run directory already holds checkpoints.
        Never = "never",
    }
}

choice! {
    /// `checkpoint.on_corrupt`: what a damaged checkpoint does to a resume.
    OnCorrupt, default Fallback {
        /// Fall back to the previous valid checkpoint with a warning.
        Fallback = "fallback",
        /// Refuse to start.
        Refuse = "refuse",
    }
}

choice! {
    /// `model.attention`: how attention applies the PWM mask (docs/ATTENTION.md). The same
    /// maths either way, so it may change on resume.
    AttentionKernel, default Bounded {
        /// SDPA with the additive block mask (every backend, every layout).
        Mask = "mask",
        /// Causal flash attention plus each frame span's lookahead, merged by logsumexp, where
        /// the batch is prefix-shaped and the build has the shim; the mask elsewhere (decoding).
        Prefix = "prefix",
        /// The flash kernel with a per-row key bound (`csrc/bounded_attention.cu`), where the
        /// batch is prefix-shaped and the activations are CUDA bf16 with head dim 32 or 64; the
        /// mask elsewhere (decoding, the CPU). The default: on one H100 it makes the paper-size
        /// fine-tuning step 1.06× faster than the mask (benches/RESULTS.md, round 8).
        Bounded = "bounded",
    }
}

choice! {
    /// `logging.format`: the form of log lines on stderr.
    LogFormat, default Human {
        Human = "human",
        /// One JSON object per line.
        Json = "json",
    }
}

choice! {
    /// `dist.backend`: how ranks communicate.
    Backend, default Auto {
        /// MPI when launched by mpirun, NCCL for CUDA tensors, else a single process.
        Auto = "auto",
        /// A single process, whatever the launcher says.
        Single = "none",
        /// MPI collectives (CPU tensors).
        Mpi = "mpi",
        /// NCCL collectives (CUDA tensors).
        Nccl = "nccl",
    }
}

/// `run.device`: `cpu`, `cuda` (one GPU per process, chosen by local rank) or `cuda:N` (GPU N,
/// for a single process per node). Spelled as a string in TOML, hence the hand-written
/// (de)serialisation through `String`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSetting {
    #[default]
    Cpu,
    /// The GPU of this process's local rank.
    Cuda,
    /// GPU `N`.
    CudaOrdinal(usize),
}

impl DeviceSetting {
    /// Parses `cpu`, `cuda` or `cuda:N`.
    pub fn parse(text: &str) -> Result<Self, String> {
        match text {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::CudaOrdinal)
                .ok_or_else(|| format!("expected one of `cpu`, `cuda`, `cuda:N` (N a GPU index), got {other:?}")),
        }
    }

    pub fn is_cuda(self) -> bool {
        self != Self::Cpu
    }
}

impl TryFrom<String> for DeviceSetting {
    type Error = String;
    fn try_from(text: String) -> Result<Self, String> {
        Self::parse(&text)
    }
}

impl From<DeviceSetting> for String {
    fn from(d: DeviceSetting) -> String {
        d.to_string()
    }
}

impl fmt::Display for DeviceSetting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda => f.write_str("cuda"),
            Self::CudaOrdinal(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl std::str::FromStr for DeviceSetting {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        Self::parse(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spellings_round_trip_through_toml() {
        #[derive(Serialize, Deserialize, PartialEq, Debug)]
        struct T {
            s: Schedule,
            b: Backend,
            d: DeviceSetting,
        }
        for (s, b, d) in [(Schedule::TestLm, Backend::Single, DeviceSetting::CudaOrdinal(3)), (Schedule::Finetune, Backend::Nccl, DeviceSetting::Cuda)] {
            let t = T { s, b, d };
            let text = toml::to_string(&t).unwrap();
            assert_eq!(toml::from_str::<T>(&text).unwrap(), t, "{text}");
        }
        assert_eq!(toml::to_string(&T { s: Schedule::TestLm, b: Backend::Single, d: DeviceSetting::CudaOrdinal(3) }).unwrap(), "s = \"engine\"\nb = \"none\"\nd = \"cuda:3\"\n");
        assert_eq!(Schedule::ALL.iter().map(|s| s.to_string()).collect::<Vec<_>>(), ["engine", "tokenizer", "pretrain", "finetune"]);
    }

    #[test]
    fn bad_devices_name_the_allowed_forms() {
        for bad in ["tpu", "cuda:", "cuda:x", "CUDA"] {
            let e = DeviceSetting::parse(bad).unwrap_err();
            assert!(e.contains("`cuda:N`") && e.contains(bad), "{e}");
        }
    }
}
