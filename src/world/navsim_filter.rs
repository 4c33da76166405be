//! NAVSIM scene filters: the Hydra YAML files (`navtrain.yaml`, `navtest.yaml`, …) that say how
//! scenes are cut from the logs and which ones to keep. Same fields and defaults as NAVSIM's
//! `SceneFilter` dataclass; Hydra's `_target_` / `_convert_` keys are ignored, and so (with a
//! warning) are keys newer NAVSIM versions add.

use anyhow::{anyhow, bail, Context, Result};
use std::path::Path;
use yaml_rust2::{Yaml, YamlLoader};

/// Which scenes to cut from the logs, and which to keep.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneFilter {
    /// Frames up to and including the current one (NAVSIM: 4, i.e. 1.5 s of past at 2 Hz).
    pub num_history_frames: usize,
    /// Frames after the current one (NAVSIM: 10 = 5 s; the agents' trajectory uses 8).
    pub num_future_frames: usize,
    /// Frames between the starts of consecutive scenes (`None`: one scene length).
    pub frame_interval: Option<usize>,
    /// Drop scenes whose current frame has no route (`roadblock_ids` empty).
    pub has_route: bool,
    /// Stop after this many scenes.
    pub max_scenes: Option<usize>,
    /// Only these logs (file names without `.pkl`).
    pub log_names: Option<Vec<String>>,
    /// Only scenes whose current-frame token is listed.
    pub tokens: Option<Vec<String>>,
}

impl Default for SceneFilter {
    fn default() -> Self {
        SceneFilter { num_history_frames: 4, num_future_frames: 10, frame_interval: None, has_route: true, max_scenes: None, log_names: None, tokens: None }
    }
}

impl SceneFilter {
    /// Frames per scene.
    pub fn num_frames(&self) -> usize {
        self.num_history_frames + self.num_future_frames
    }

    /// Scene start spacing (the frame interval, or one scene length).
    pub fn interval(&self) -> usize {
        self.frame_interval.unwrap_or(self.num_frames())
    }

    /// Reads a scene-filter YAML file.
    pub fn from_yaml_file(path: &Path) -> Result<SceneFilter> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read scene filter {}", path.display()))?;
        Self::from_yaml_str(&text).map_err(|e| anyhow!("scene filter {}: {e}", path.display()))
    }

    /// Parses scene-filter YAML text.
    pub fn from_yaml_str(text: &str) -> Result<SceneFilter> {
        let docs = YamlLoader::load_from_str(text).map_err(|e| anyhow!("not valid YAML: {e}"))?;
        let Some(Yaml::Hash(map)) = docs.into_iter().next() else {
            bail!("expected a mapping of SceneFilter fields");
        };
        let mut f = SceneFilter::default();
        let mut ignored = Vec::new();
        for (k, v) in &map {
            let Some(key) = k.as_str() else { bail!("a key is not a string: {k:?}") };
            match key {
                "num_history_frames" => f.num_history_frames = count(key, v)?,
                "num_future_frames" => f.num_future_frames = count(key, v)?,
                "frame_interval" => f.frame_interval = optional(v, |v| count(key, v))?,
                "has_route" => f.has_route = v.as_bool().ok_or_else(|| anyhow!("`has_route` must be true or false, not {v:?}"))?,
                "max_scenes" => f.max_scenes = optional(v, |v| count(key, v))?,
                "log_names" => f.log_names = optional(v, |v| names(key, v))?,
                "tokens" => f.tokens = optional(v, |v| names(key, v))?,
                k if k.starts_with('_') => {}
                other => ignored.push(other.to_string()),
            }
        }
        if !ignored.is_empty() {
            tracing::warn!("scene filter: ignoring keys pwm does not use: {}", ignored.join(", "));
        }
        if f.num_history_frames < 1 {
            bail!("`num_history_frames` must be at least 1 (it includes the current frame)");
        }
        if f.frame_interval == Some(0) {
            bail!("`frame_interval` must be at least 1");
        }
        Ok(f)
    }

    /// The filter as NAVSIM-compatible YAML (what the synthetic export writes).
    pub fn to_yaml(&self) -> String {
        let opt = |v: Option<usize>| v.map_or("null".to_string(), |n| n.to_string());
        let list = |name: &str, items: &Option<Vec<String>>| match items {
            None => format!("{name}: null\n"),
            Some(items) => {
                let mut s = format!("{name}:\n");
                for i in items {
                    s.push_str(&format!("  - '{}'\n", i.replace('\'', "''")));
                }
                s
            }
        };
        format!(
            "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\n\nnum_history_frames: {}\nnum_future_frames: {}\nframe_interval: {}\nhas_route: {}\n\nmax_scenes: {}\n{}\n{}",
            self.num_history_frames,
            self.num_future_frames,
            opt(self.frame_interval),
            self.has_route,
            opt(self.max_scenes),
            list("log_names", &self.log_names),
            list("tokens", &self.tokens),
        )
    }
}

fn count(key: &str, v: &Yaml) -> Result<usize> {
    match v {
        Yaml::Integer(i) if *i >= 0 => Ok(*i as usize),
        other => bail!("`{key}` must be a non-negative integer, not {other:?}"),
    }
}

fn optional<T>(v: &Yaml, parse: impl Fn(&Yaml) -> Result<T>) -> Result<Option<T>> {
    match v {
        Yaml::Null => Ok(None),
        v => parse(v).map(Some),
    }
}

/// A list of names; unquoted entries that YAML reads as numbers keep their text.
fn names(key: &str, v: &Yaml) -> Result<Vec<String>> {
    let Yaml::Array(items) = v else { bail!("`{key}` must be a list of strings or null, not {v:?}") };
    items
        .iter()
        .enumerate()
        .map(|(i, item)| match item {
            Yaml::String(s) | Yaml::Real(s) => Ok(s.clone()),
            Yaml::Integer(n) => Ok(n.to_string()),
            other => bail!("`{key}` entry {i} must be a string, not {other:?}"),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAVTEST_HEAD: &str = "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\n\nnum_history_frames: 4\nnum_future_frames: 10\nframe_interval: 1\nhas_route: true\n\nmax_scenes: null\nlog_names:\n  - '2021.06.03.12.02.06_veh-35_01100_01227'\n  - 2021.09.09.17.18.51_veh-48_01462_01552\n\ntokens:\n  - '5798a6e25f2553e4'\n  - 1234\n";

    #[test]
    fn navsim_filter_yaml_is_read() {
        let f = SceneFilter::from_yaml_str(NAVTEST_HEAD).unwrap();
        assert_eq!((f.num_history_frames, f.num_future_frames, f.interval(), f.has_route, f.max_scenes), (4, 10, 1, true, None));
        assert_eq!(f.log_names.as_ref().unwrap()[1], "2021.09.09.17.18.51_veh-48_01462_01552");
        assert_eq!(f.tokens.as_deref().unwrap(), ["5798a6e25f2553e4", "1234"]);
        assert_eq!(SceneFilter::from_yaml_str(&f.to_yaml()).unwrap(), f);
    }

    #[test]
    fn defaults_follow_navsim() {
        let f = SceneFilter::from_yaml_str("has_route: false\n").unwrap();
        assert_eq!((f.num_frames(), f.interval(), f.has_route, f.tokens), (14, 14, false, None));
    }

    #[test]
    fn bad_fields_are_named() {
        for (yaml, needle) in [
            ("num_history_frames: -1\n", "num_history_frames"),
            ("num_history_frames: 0\n", "at least 1"),
            ("frame_interval: 0\n", "frame_interval"),
            ("tokens: abc\n", "`tokens` must be a list"),
            ("has_route: maybe\n", "has_route"),
            ("- a\n- b\n", "mapping"),
            ("tokens: [a, [b]]\n", "entry 1"),
            ("key: [unclosed\n", "not valid YAML"),
        ] {
            let e = SceneFilter::from_yaml_str(yaml).unwrap_err().to_string();
            assert!(e.contains(needle) && !e.contains('\n'), "{yaml:?}: {e}");
        }
    }
}
