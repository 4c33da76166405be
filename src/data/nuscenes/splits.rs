//! The official nuScenes scene splits, as data (`splits.json` beside this file): the scene-name
//! lists the nuscenes-devkit publishes in `nuscenes/utils/splits.py`, keyed by version folder
//! and split name: `v1.0-trainval` → `train` (700 scenes) and `val` (150), `v1.0-test` → `test`
//! (150), `v1.0-mini` → `mini_train` (8) and `mini_val` (2).

use anyhow::{anyhow, Result};
use std::collections::BTreeMap;
use std::sync::OnceLock;

const SPLITS_JSON: &str = include_str!("splits.json");

type Splits = BTreeMap<String, BTreeMap<String, Vec<String>>>;

fn splits() -> &'static Splits {
    static SPLITS: OnceLock<Splits> = OnceLock::new();
    SPLITS.get_or_init(|| serde_json::from_str(SPLITS_JSON).expect("the embedded splits.json is valid"))
}

/// The scene names of `split` in nuScenes `version`.
pub fn scene_names(version: &str, split: &str) -> Result<&'static [String]> {
    let all = splits();
    let per_version = all.get(version).ok_or_else(|| {
        anyhow!("nuScenes version `{version}` has no official split (known: {})", all.keys().cloned().collect::<Vec<_>>().join(", "))
    })?;
    per_version.get(split).map(Vec::as_slice).ok_or_else(|| {
        anyhow!("nuScenes {version} has no split `{split}` (expected {})", per_version.keys().cloned().collect::<Vec<_>>().join(" or "))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn splits_have_the_published_sizes() {
        let size = |v, s| scene_names(v, s).unwrap().len();
        assert_eq!(size("v1.0-trainval", "train"), 700);
        assert_eq!(size("v1.0-trainval", "val"), 150);
        assert_eq!(size("v1.0-test", "test"), 150);
        assert_eq!(size("v1.0-mini", "mini_train"), 8);
        assert_eq!(size("v1.0-mini", "mini_val"), 2);
        let set = |v, s| scene_names(v, s).unwrap().iter().cloned().collect::<HashSet<_>>();
        let (train, val, test) = (set("v1.0-trainval", "train"), set("v1.0-trainval", "val"), set("v1.0-test", "test"));
        assert!(train.is_disjoint(&val) && train.is_disjoint(&test) && val.is_disjoint(&test));
        assert_eq!(train.len() + val.len() + test.len(), 1000);
        // The mini scenes are trainval scenes (two of mini_train are val scenes, as published).
        let trainval: HashSet<_> = train.union(&val).cloned().collect();
        assert!(set("v1.0-mini", "mini_train").is_subset(&trainval) && set("v1.0-mini", "mini_val").is_subset(&val));
        assert!(scene_names("v1.0-trainval", "train").unwrap().iter().all(|n| n.len() == 10 && n.starts_with("scene-")));
    }

    #[test]
    fn unknown_versions_and_splits_are_named() {
        let e = scene_names("v2.0", "train").unwrap_err().to_string();
        assert!(e.contains("v2.0") && e.contains("v1.0-mini"), "{e}");
        let e = scene_names("v1.0-mini", "train").unwrap_err().to_string();
        assert!(e.contains("`train`") && e.contains("mini_train or mini_val"), "{e}");
    }
}
