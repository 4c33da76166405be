//! Log set-up: one `tracing` subscriber on stderr, human-readable or JSON lines.

use crate::config::{LogFormat, LoggingConfig};
use tracing_subscriber::EnvFilter;

/// Installs the global subscriber. Ranks other than 0 log only warnings and errors unless
/// `logging.all_ranks` is set; `RUST_LOG` overrides the level. Safe to call more than once.
pub fn init_logging(cfg: &LoggingConfig, rank: usize) {
    let level = if rank == 0 || cfg.all_ranks { cfg.level.as_str() } else { "warn" };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(level));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false);
    let _ = if cfg.format == LogFormat::Json { builder.json().try_init() } else { builder.try_init() };
}
