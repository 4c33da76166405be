//! A progress bar with ETA for long work, drawn only on a terminal (indicatif hides itself
//! otherwise, so logs and CI output stay clean).

use indicatif::{ProgressBar, ProgressStyle};

/// Thin wrapper so callers need not know indicatif.
pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    /// A bar of `total` units labelled `label`; hidden when `enabled` is false.
    pub fn new(label: &str, total: u64, enabled: bool) -> Self {
        let bar = if enabled { ProgressBar::new(total) } else { ProgressBar::hidden() };
        bar.set_style(
            ProgressStyle::with_template("{prefix:>24} [{bar:30}] {pos}/{len} {msg} (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_prefix(label.to_string());
        Self { bar }
    }

    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
    }

    pub fn set_message(&self, msg: String) {
        self.bar.set_message(msg);
    }

    /// Prints a line above the bar without tearing it.
    pub fn println(&self, line: &str) {
        self.bar.println(line);
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
