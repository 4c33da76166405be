//! Evaluation metrics, defined exactly as docs/METRICS.md, each protocol a switch named in reports.

pub mod frechet;
pub mod pdms;
pub mod planning;
