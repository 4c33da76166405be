//! Reader of the NAVSIM / OpenScene layout, without NAVSIM or Python:
//!
//! ```text
//! <root>/navsim_logs/<split>/<log name>.pkl          one pickle per log: a list of frame dicts (2 Hz)
//! <root>/sensor_blobs/<split>/<log name>/CAM_F0/<token>.jpg
//! a scene filter YAML (navtrain.yaml, navtest.yaml, … from the NAVSIM devkit)
//! ```
//!
//! Logs are read with pwm's own pickle reader ([`crate::io::pickle`]), typed frame by frame
//! ([`log`]), cut into scenes the way NAVSIM's `filter_scenes` does ([`SceneFilter`], which
//! lives in [`crate::world::navsim_filter`] because the synthetic world's NAVSIM export writes
//! one too) and turned into what a planner needs ([`scene`]). The schema and the facts behind it: docs/data/navsim.md.

pub mod log;
pub mod metric_cache;
pub mod scene;

pub use crate::world::navsim_filter::SceneFilter;
pub use log::{load_log, Annotations, LogFrame};
pub use metric_cache::MetricCacheIndex;
pub use scene::{build_scene, AgentBox, NavsimScene, COMMANDS, EGO_VECTOR_DIM};

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// Where a NAVSIM dataset is and which scenes to take.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NavsimConfig {
    /// Dataset root (NAVSIM's `OPENSCENE_DATA_ROOT`): holds `navsim_logs/` and `sensor_blobs/`.
    pub root: PathBuf,
    /// Log split folder under `navsim_logs/` (`mini`, `trainval`, `test`, …).
    pub split: String,
    /// Sensor split folder under `sensor_blobs/` (empty: the same as `split`).
    pub sensor_split: String,
    /// Scene filter YAML (empty: every scene, with NAVSIM's default filter).
    pub scene_filter: PathBuf,
    /// Future waypoints per scene, 0.5 s apart (NAVSIM agents: 8 = 4 s).
    pub future_waypoints: usize,
    /// Skip (and count) scenes whose history or current CAM_F0 image is missing.
    pub verify_images: bool,
    /// A NAVSIM metric cache whose tokens select the scenes (empty: the scene filter alone), as
    /// the PWM release selects its samples; combined with the filter's own lists when it has them.
    pub metric_cache: PathBuf,
}

impl Default for NavsimConfig {
    fn default() -> Self {
        NavsimConfig {
            root: PathBuf::from("data/navsim"),
            split: "mini".into(),
            sensor_split: String::new(),
            scene_filter: PathBuf::new(),
            future_waypoints: 8,
            verify_images: true,
            metric_cache: PathBuf::new(),
        }
    }
}

/// The scenes of a NAVSIM split.
#[derive(Debug, Clone)]
pub struct NavsimDataset {
    /// Scenes in log order (logs sorted by name), then window order.
    pub scenes: Vec<NavsimScene>,
    /// Log pickles read.
    pub logs: usize,
    /// Scenes dropped because a history or current CAM_F0 image is missing.
    pub missing_images: usize,
}

impl NavsimConfig {
    /// `<root>/navsim_logs/<split>`.
    pub fn logs_dir(&self) -> PathBuf {
        self.root.join("navsim_logs").join(&self.split)
    }

    /// `<root>/sensor_blobs/<sensor split>`.
    pub fn blobs_dir(&self) -> PathBuf {
        let split = if self.sensor_split.is_empty() { &self.split } else { &self.sensor_split };
        self.root.join("sensor_blobs").join(split)
    }

    /// The scene filter (NAVSIM's defaults when none is configured), narrowed to the metric
    /// cache's logs and tokens when one is configured.
    pub fn filter(&self) -> Result<SceneFilter> {
        let mut filter = if self.scene_filter.as_os_str().is_empty() { SceneFilter::default() } else { SceneFilter::from_yaml_file(&self.scene_filter)? };
        if !self.metric_cache.as_os_str().is_empty() {
            let cache = MetricCacheIndex::load(&self.metric_cache)?;
            filter.log_names = Some(narrowed(filter.log_names.take(), cache.logs));
            filter.tokens = Some(narrowed(filter.tokens.take(), cache.tokens));
        }
        Ok(filter)
    }
}

impl NavsimDataset {
    /// Reads the logs of `cfg.split` and cuts them into the scenes the filter keeps.
    pub fn load(cfg: &NavsimConfig) -> Result<NavsimDataset> {
        let filter = cfg.filter()?;
        if cfg.future_waypoints > filter.num_future_frames {
            bail!(
                "navsim.future_waypoints = {} exceeds the scene filter's num_future_frames = {}",
                cfg.future_waypoints,
                filter.num_future_frames
            );
        }
        let logs = log_files(&cfg.logs_dir(), filter.log_names.as_deref())?;
        let tokens: Option<HashSet<&str>> = filter.tokens.as_ref().map(|t| t.iter().map(String::as_str).collect());
        let blobs = cfg.blobs_dir();
        let per_log: Vec<(Vec<NavsimScene>, usize)> = logs
            .par_iter()
            .map(|path| -> Result<_> {
                let frames = load_log(path)?;
                Ok(cut_scenes(&frames, &filter, tokens.as_ref(), cfg, &blobs))
            })
            .collect::<Result<_>>()?;
        let mut scenes = Vec::new();
        let mut missing_images = 0;
        for (s, missing) in per_log {
            scenes.extend(s);
            missing_images += missing;
        }
        if let Some(wanted) = filter.tokens.as_ref().filter(|_| !cfg.metric_cache.as_os_str().is_empty()) {
            tracing::info!("navsim: {} of the {} tokens of the metric cache {} (and scene filter) are scenes of {}", scenes.len(), wanted.len(), cfg.metric_cache.display(), cfg.logs_dir().display());
        }
        if let Some(max) = filter.max_scenes {
            scenes.truncate(max);
        }
        if missing_images > 0 {
            tracing::warn!("navsim: skipped {missing_images} scenes whose CAM_F0 history images are missing under {}", blobs.display());
        }
        Ok(NavsimDataset { scenes, logs: logs.len(), missing_images })
    }
}

/// The names of `cache` that `listed` also has (all of them when nothing is listed).
fn narrowed(listed: Option<Vec<String>>, cache: std::collections::BTreeSet<String>) -> Vec<String> {
    match listed {
        Some(l) => l.into_iter().filter(|n| cache.contains(n)).collect(),
        None => cache.into_iter().collect(),
    }
}

/// The log pickles of a split, sorted by name, restricted to `only` (names without `.pkl`).
fn log_files(dir: &Path, only: Option<&[String]>) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        bail!("NAVSIM log folder {} does not exist (expected <root>/navsim_logs/<split>/*.pkl)", dir.display());
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "pkl"))
        .collect();
    files.sort();
    if let Some(names) = only {
        let wanted: HashSet<&str> = names.iter().map(String::as_str).collect();
        files.retain(|p| p.file_stem().and_then(|s| s.to_str()).is_some_and(|s| wanted.contains(s)));
    }
    if files.is_empty() {
        bail!("no log pickles in {} {}", dir.display(), if only.is_some() { "match the scene filter's log_names" } else { "(expected *.pkl)" });
    }
    Ok(files)
}

/// NAVSIM's windowing of one log: windows of `num_frames` every `frame_interval` frames,
/// dropping short windows, route-less current frames and tokens the filter does not list.
/// Returns the scenes and how many were dropped for missing images.
fn cut_scenes(
    frames: &[LogFrame],
    filter: &SceneFilter,
    tokens: Option<&HashSet<&str>>,
    cfg: &NavsimConfig,
    blobs: &Path,
) -> (Vec<NavsimScene>, usize) {
    let (n, h) = (filter.num_frames(), filter.num_history_frames);
    let mut scenes = Vec::new();
    let mut missing = 0;
    for start in (0..frames.len()).step_by(filter.interval()) {
        let Some(window) = frames.get(start..start + n) else { continue };
        let current = &window[h - 1];
        if filter.has_route && current.roadblock_ids.is_empty() {
            continue;
        }
        if tokens.is_some_and(|t| !t.contains(current.token.as_str())) {
            continue;
        }
        let scene = build_scene(window, h, cfg.future_waypoints, blobs);
        if cfg.verify_images && scene.history_images.iter().any(|p| !p.as_ref().is_some_and(|p| p.is_file())) {
            missing += 1;
            continue;
        }
        scenes.push(scene);
    }
    (scenes, missing)
}
