//! The scene tokens of a NAVSIM metric cache, the folder `run_metric_caching.py` writes:
//!
//! ```text
//! <cache>/<log name>/<scenario type>/<token>/metric_cache.pkl
//! <cache>/metadata/<name>.csv          one header line, then one metric_cache.pkl path per line
//! ```
//!
//! The PWM release selects its NAVSIM samples this way (its `navtrain_cache` / `navtest_cache`),
//! so a run that should score the paper's exact samples names the cache (`data.navsim.metric_cache`).
//! Only the folder structure is read: the pickles themselves hold nuPlan map objects, which the
//! PDM score needs and pwm's approximate PDMS does not use.
//!
//! Two readings exist in NAVSIM's versions: older ones walk the three folder levels; newer ones read
//! the metadata CSV (the paths it lists may be absolute paths of the machine that built the
//! cache, so only their last components are used). pwm reads the CSV when there is one and walks
//! the folders otherwise; a token is the name of the folder that holds `metric_cache.pkl`, its log
//! the name three levels up.

use anyhow::{bail, Context, Result};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The file a metric-cache token folder holds.
pub const METRIC_CACHE_FILE: &str = "metric_cache.pkl";

/// The tokens and logs a metric cache covers.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MetricCacheIndex {
    /// Scene tokens (the current frame's token).
    pub tokens: BTreeSet<String>,
    /// Log names (without `.pkl`).
    pub logs: BTreeSet<String>,
}

impl MetricCacheIndex {
    /// Reads the index of the cache at `dir`.
    pub fn load(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            bail!("navsim.metric_cache = {}: no such folder (expected <cache>/<log>/<scenario type>/<token>/{METRIC_CACHE_FILE})", dir.display());
        }
        let index = match metadata_csv(dir)? {
            Some(csv) => from_csv(&csv)?,
            None => from_folders(dir)?,
        };
        if index.tokens.is_empty() {
            bail!("navsim.metric_cache = {}: no {METRIC_CACHE_FILE} found (expected <cache>/<log>/<scenario type>/<token>/{METRIC_CACHE_FILE} or metadata/*.csv)", dir.display());
        }
        Ok(index)
    }

    fn add(&mut self, pkl: &Path, origin: &dyn std::fmt::Display) -> Result<()> {
        let names: Vec<&str> = pkl.iter().rev().take(4).filter_map(|s| s.to_str()).collect();
        match names.as_slice() {
            [file, token, _scenario_type, log] if *file == METRIC_CACHE_FILE => {
                self.tokens.insert(token.to_string());
                self.logs.insert(log.to_string());
                Ok(())
            }
            _ => bail!("{origin}: `{}` is not a <log>/<scenario type>/<token>/{METRIC_CACHE_FILE} path", pkl.display()),
        }
    }
}

/// The first `metadata/*.csv` in name order (NAVSIM reads the first it lists), if any.
fn metadata_csv(dir: &Path) -> Result<Option<PathBuf>> {
    let meta = dir.join("metadata");
    if !meta.is_dir() {
        return Ok(None);
    }
    let mut csvs: Vec<PathBuf> = sorted_entries(&meta)?.into_iter().filter(|p| p.extension().is_some_and(|x| x == "csv")).collect();
    csvs.truncate(1);
    Ok(csvs.pop())
}

fn from_csv(csv: &Path) -> Result<MetricCacheIndex> {
    let text = std::fs::read_to_string(csv).with_context(|| format!("cannot read metric-cache index {}", csv.display()))?;
    let mut index = MetricCacheIndex::default();
    for (i, line) in text.lines().enumerate().skip(1) {
        let path = line.trim().trim_matches('"');
        if !path.is_empty() {
            index.add(Path::new(path), &format_args!("{} line {}", csv.display(), i + 1))?;
        }
    }
    Ok(index)
}

fn from_folders(dir: &Path) -> Result<MetricCacheIndex> {
    let mut index = MetricCacheIndex::default();
    for log in sorted_entries(dir)?.into_iter().filter(|p| p.is_dir()) {
        for scenario in sorted_entries(&log)?.into_iter().filter(|p| p.is_dir()) {
            for token in sorted_entries(&scenario)?.into_iter().filter(|p| p.is_dir()) {
                let pkl = token.join(METRIC_CACHE_FILE);
                if !pkl.is_file() {
                    bail!("metric cache {}: {} has no {METRIC_CACHE_FILE}", dir.display(), token.display());
                }
                index.add(&pkl, &dir.display())?;
            }
        }
    }
    Ok(index)
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    v.sort();
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cache_with(tokens: &[(&str, &str)]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for (log, token) in tokens {
            let t = dir.path().join(log).join("unknown").join(token);
            std::fs::create_dir_all(&t).unwrap();
            std::fs::write(t.join(METRIC_CACHE_FILE), b"lzma").unwrap();
        }
        dir
    }

    #[test]
    fn tokens_come_from_the_folders_or_from_the_metadata_csv() {
        let dir = cache_with(&[("log-a", "t1"), ("log-a", "t2"), ("log-b", "t3")]);
        let walked = MetricCacheIndex::load(dir.path()).unwrap();
        assert_eq!(walked.tokens.iter().map(String::as_str).collect::<Vec<_>>(), ["t1", "t2", "t3"]);
        assert_eq!(walked.logs.len(), 2);

        // The CSV wins over the folders when present, with another machine's absolute paths.
        std::fs::create_dir_all(dir.path().join("metadata")).unwrap();
        std::fs::write(
            dir.path().join("metadata/metric_cache_metadata_node_0.csv"),
            "file_name\n/data/exp/metric_cache/log-b/starting_left_turn/t3/metric_cache.pkl\n\n",
        )
        .unwrap();
        let listed = MetricCacheIndex::load(dir.path()).unwrap();
        assert_eq!(listed.tokens.into_iter().collect::<Vec<_>>(), ["t3"]);
        assert_eq!(listed.logs.into_iter().collect::<Vec<_>>(), ["log-b"]);
    }

    #[test]
    fn bad_caches_are_one_line_errors_naming_the_place() {
        let dir = cache_with(&[("log-a", "t1")]);
        std::fs::create_dir_all(dir.path().join("log-a/unknown/t2")).unwrap();
        let e = MetricCacheIndex::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("log-a/unknown/t2 has no metric_cache.pkl"), "{e}");

        std::fs::create_dir_all(dir.path().join("metadata")).unwrap();
        std::fs::write(dir.path().join("metadata/m.csv"), "file_name\nt1/metric_cache.pkl\n").unwrap();
        let e = format!("{:#}", MetricCacheIndex::load(dir.path()).unwrap_err());
        assert!(e.contains("m.csv line 2") && e.contains("is not a <log>/<scenario type>/<token>/metric_cache.pkl path"), "{e}");

        let empty = tempfile::tempdir().unwrap();
        let e = MetricCacheIndex::load(empty.path()).unwrap_err().to_string();
        assert!(e.contains("no metric_cache.pkl found"), "{e}");
        let e = MetricCacheIndex::load(&empty.path().join("nowhere")).unwrap_err().to_string();
        assert!(e.contains("nowhere: no such folder"), "{e}");
    }
}
