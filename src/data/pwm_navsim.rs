//! Reader of the PWM release's 10 Hz NAVSIM frame lists (HF `talas/pwm_datasets`; the official
//! NAVSIM layout ships CAM_F0 at 2 Hz only; docs/data/pwm_release.md):
//!
//! ```text
//! <frame_logs>/<frame split>/<scene token>.pkl     {"past_frame_info": {CAM: [{"filename_jpg": …}, …]},
//!                                                    "future_frame_info": {CAM: [...]}}
//! <blobs>/<blob split>/<filename_jpg>              the images (10hz_train, 10hz_val, 10hz_test)
//! ```
//!
//! As the paper's loader reads them: `past_frame_info[CAM]` ends with the current frame (it
//! appends `prev[-1]` as "the current observation"), oldest first; `future_frame_info[CAM]` the
//! frames after it. Frame splits and blob splits are each searched in order (the paper looks
//! for a navtrain token in `train` then `val`). Everything else of a scene (ego status,
//! waypoints, command, agents) comes from the official NAVSIM logs, as in the paper's loader.

use crate::io::pickle::{self, Value};
use anyhow::{anyhow, bail, Result};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// `[data.pwm_navsim]` of `pwm tokenize` (the logs and the scene filter are `[data.navsim]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PwmNavsimSource {
    /// The release's `nuplan_img_logs/`: frame lists `<split>/<token>.pkl`.
    pub frame_logs: PathBuf,
    /// Split folders of `frame_logs`, searched in order (navtest: `["test"]`, navtrain:
    /// `["train", "val"]`).
    pub frame_splits: Vec<String>,
    /// The release's `nuplan_scene_blobs/`: images at `<blob split>/<filename_jpg>`.
    pub blobs: PathBuf,
    /// Split folders of `blobs`, searched in order (`["10hz_test"]`, `["10hz_train", "10hz_val"]`).
    pub blob_splits: Vec<String>,
    /// Camera key of the frame lists.
    pub camera: String,
}

impl Default for PwmNavsimSource {
    fn default() -> Self {
        Self {
            frame_logs: PathBuf::from("data/pwm_datasets/navsim/nuplan_img_logs"),
            frame_splits: vec!["test".into()],
            blobs: PathBuf::from("data/navsim/nuplan_scene_blobs"),
            blob_splits: vec!["10hz_test".into()],
            camera: "CAM_F0".into(),
        }
    }
}

/// A scene token's frames: `None` where no blob split has the listed image.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameLists {
    /// Oldest first, the current frame last.
    pub past: Vec<Option<PathBuf>>,
    pub future: Vec<Option<PathBuf>>,
}

impl PwmNavsimSource {
    /// The frame-list pickle of `token`: the first frame split that has it.
    pub fn frame_list_path(&self, token: &str) -> Result<PathBuf> {
        if self.frame_splits.is_empty() {
            bail!("data.pwm_navsim.frame_splits is empty (expected the split folders of {}, e.g. [\"test\"])", self.frame_logs.display());
        }
        let name = format!("{token}.pkl");
        self.frame_splits.iter().map(|s| self.frame_logs.join(s).join(&name)).find(|p| p.is_file()).ok_or_else(|| {
            anyhow!("no frame list {name} for scene token {token} under {} (searched {:?}; expected nuplan_img_logs/<split>/<token>.pkl)", self.frame_logs.display(), self.frame_splits)
        })
    }

    /// The first blob split holding `name`.
    fn image(&self, name: &str) -> Option<PathBuf> {
        self.blob_splits.iter().map(|s| self.blobs.join(s).join(name)).find(|p| p.is_file())
    }

    /// Reads the frame lists of `token` (errors name the pickle and the field).
    pub fn load(&self, token: &str) -> Result<FrameLists> {
        let path = self.frame_list_path(token)?;
        let v = pickle::load(&path)?;
        let list = |key: &str| -> Result<Vec<Option<PathBuf>>> {
            let views = v.get(key).ok_or_else(|| anyhow!("{}: field `{key}` is missing (expected a dict of camera → list of {{filename_jpg}}; top level is a {})", path.display(), v.type_name()))?;
            let frames = views.get(&self.camera).ok_or_else(|| anyhow!("{}: field `{key}[{:?}]` is missing (expected the camera's frame list)", path.display(), self.camera))?;
            let items = frames.as_seq().ok_or_else(|| anyhow!("{}: field `{key}[{:?}]` is a {} (expected a list of {{filename_jpg}})", path.display(), self.camera, frames.type_name()))?;
            items
                .iter()
                .enumerate()
                .map(|(k, f)| {
                    let name = f.get("filename_jpg").and_then(Value::as_str).ok_or_else(|| {
                        anyhow!("{}: field `{key}[{:?}][{k}][\"filename_jpg\"]` is missing or not a str (entry is a {})", path.display(), self.camera, f.type_name())
                    })?;
                    Ok(self.image(name))
                })
                .collect()
        };
        Ok(FrameLists { past: list("past_frame_info")?, future: list("future_frame_info")? })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::pwm_navsim_export::save_frame_lists;

    #[test]
    fn frame_lists_resolve_over_splits_and_name_bad_fields() {
        let d = tempfile::tempdir().unwrap();
        let src = PwmNavsimSource {
            frame_logs: d.path().join("logs"),
            frame_splits: vec!["train".into(), "val".into()],
            blobs: d.path().join("blobs"),
            blob_splits: vec!["10hz_train".into(), "10hz_val".into()],
            camera: "CAM_F0".into(),
        };
        for dir in ["logs/val", "blobs/10hz_train/log", "blobs/10hz_val/log"] {
            std::fs::create_dir_all(d.path().join(dir)).unwrap();
        }
        std::fs::write(d.path().join("blobs/10hz_train/log/a.jpg"), b"x").unwrap();
        std::fs::write(d.path().join("blobs/10hz_val/log/b.jpg"), b"x").unwrap();
        save_frame_lists(&d.path().join("logs/val/tok.pkl"), "CAM_F0", &["log/a.jpg".into(), "log/b.jpg".into()], &["log/gone.jpg".into()]).unwrap();
        let f = src.load("tok").unwrap();
        assert_eq!(f.past, vec![Some(d.path().join("blobs/10hz_train/log/a.jpg")), Some(d.path().join("blobs/10hz_val/log/b.jpg"))]);
        assert_eq!(f.future, vec![None]);
        let e = src.load("other").unwrap_err().to_string();
        assert!(e.contains("other.pkl") && e.contains("nuplan_img_logs"), "{e}");
        let e = PwmNavsimSource { camera: "CAM_L0".into(), ..src.clone() }.load("tok").unwrap_err().to_string();
        assert!(e.contains("tok.pkl") && e.contains("past_frame_info[\"CAM_L0\"]"), "{e}");
        pickle::save(&d.path().join("logs/val/tok.pkl"), &Value::dict([("past_frame_info", Value::dict([("CAM_F0", Value::List(vec![Value::Int(3)]))]))])).unwrap();
        let e = src.load("tok").unwrap_err().to_string();
        assert!(e.contains("filename_jpg") && e.contains("int") && !e.contains('\n'), "{e}");
        pickle::save(&d.path().join("logs/val/tok.pkl"), &Value::List(vec![])).unwrap();
        assert!(src.load("tok").unwrap_err().to_string().contains("`past_frame_info` is missing"));
    }
}
