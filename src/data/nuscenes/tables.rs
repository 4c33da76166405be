//! The 13 nuScenes v1.0 tables as typed records, and table loading with errors that name the
//! file, the record index and its token. Only fields pwm uses are typed; unknown fields (e.g.
//! lidarseg additions) are ignored so real releases load unchanged.

use anyhow::{bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::Deserialize;
use std::path::Path;

/// `category.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Category {
    /// Token.
    pub token: String,
    /// Name, e.g. `vehicle.car`.
    pub name: String,
}

/// `attribute.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Attribute {
    /// Token.
    pub token: String,
    /// Name, e.g. `vehicle.moving`.
    pub name: String,
}

/// `visibility.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Visibility {
    /// Token (`"1"` … `"4"`).
    pub token: String,
    /// Level, e.g. `v80-100`.
    pub level: String,
}

/// `instance.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Instance {
    /// Token.
    pub token: String,
    /// Category.
    pub category_token: String,
    /// Number of annotations.
    pub nbr_annotations: usize,
    /// First annotation.
    pub first_annotation_token: String,
    /// Last annotation.
    pub last_annotation_token: String,
}

/// `sensor.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Sensor {
    /// Token.
    pub token: String,
    /// Channel, e.g. `CAM_FRONT`.
    pub channel: String,
    /// Modality: `camera`, `lidar` or `radar`.
    pub modality: String,
}

/// `calibrated_sensor.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct CalibratedSensor {
    /// Token.
    pub token: String,
    /// Sensor.
    pub sensor_token: String,
    /// Position in the ego frame (m).
    pub translation: [f64; 3],
    /// Rotation sensor → ego (w, x, y, z).
    pub rotation: [f64; 4],
    /// 3 × 3 intrinsics (empty for non-cameras).
    #[serde(default)]
    pub camera_intrinsic: Vec<Vec<f64>>,
}

/// `ego_pose.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct EgoPose {
    /// Token.
    pub token: String,
    /// Timestamp (µs).
    pub timestamp: u64,
    /// Global position (m).
    pub translation: [f64; 3],
    /// Rotation ego → global (w, x, y, z).
    pub rotation: [f64; 4],
}

/// `log.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Log {
    /// Token.
    pub token: String,
    /// Log file name.
    pub logfile: String,
    /// Location, e.g. `singapore-onenorth`.
    pub location: String,
}

/// `scene.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Scene {
    /// Token.
    pub token: String,
    /// Log.
    pub log_token: String,
    /// Number of samples.
    pub nbr_samples: usize,
    /// First sample.
    pub first_sample_token: String,
    /// Last sample.
    pub last_sample_token: String,
    /// Name, e.g. `scene-0061`.
    pub name: String,
    /// Free-text description.
    #[serde(default)]
    pub description: String,
}

/// `sample.json` (a 2 Hz keyframe).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Sample {
    /// Token.
    pub token: String,
    /// Timestamp (µs).
    pub timestamp: u64,
    /// Previous sample in the scene (`""` at the start).
    pub prev: String,
    /// Next sample (`""` at the end).
    pub next: String,
    /// Scene.
    pub scene_token: String,
}

/// `sample_data.json` (one sensor reading).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct SampleData {
    /// Token.
    pub token: String,
    /// Associated sample.
    pub sample_token: String,
    /// Ego pose at capture time.
    pub ego_pose_token: String,
    /// Calibration.
    pub calibrated_sensor_token: String,
    /// Timestamp (µs).
    pub timestamp: u64,
    /// Whether this reading is a keyframe of its sample.
    pub is_key_frame: bool,
    /// File relative to the dataroot.
    pub filename: String,
    /// Previous reading of the same sensor (`""` at the start).
    pub prev: String,
    /// Next reading of the same sensor (`""` at the end).
    pub next: String,
}

/// `sample_annotation.json` (one box at one keyframe).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct SampleAnnotation {
    /// Token.
    pub token: String,
    /// Sample.
    pub sample_token: String,
    /// Instance (object track).
    pub instance_token: String,
    /// Visibility level token.
    #[serde(default)]
    pub visibility_token: String,
    /// Attributes.
    #[serde(default)]
    pub attribute_tokens: Vec<String>,
    /// Global box centre (m).
    pub translation: [f64; 3],
    /// Width, length, height (m).
    pub size: [f64; 3],
    /// Rotation box → global (w, x, y, z).
    pub rotation: [f64; 4],
    /// Previous annotation of the instance.
    #[serde(default)]
    pub prev: String,
    /// Next annotation of the instance.
    #[serde(default)]
    pub next: String,
}

/// `map.json`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Map {
    /// Token.
    pub token: String,
    /// Logs recorded on this map.
    pub log_tokens: Vec<String>,
    /// Mask file relative to the dataroot.
    pub filename: String,
}

/// Loads `<dir>/<name>.json` as a list of `T`. Errors name the file; a record that does not
/// match names its index and token.
pub fn load_table<T: DeserializeOwned>(dir: &Path, name: &str) -> Result<Vec<T>> {
    let path = dir.join(format!("{name}.json"));
    if !path.is_file() {
        bail!("nuScenes table {} is missing (a dataroot version folder needs all 13 tables)", path.display());
    }
    let bytes = std::fs::read(&path).with_context(|| format!("reading nuScenes table {}", path.display()))?;
    match serde_json::from_slice::<Vec<T>>(&bytes) {
        Ok(rows) => Ok(rows),
        Err(fast_err) => {
            // Re-parse loosely to point at the offending record.
            let value: serde_json::Value = serde_json::from_slice(&bytes)
                .with_context(|| format!("nuScenes table {} is not valid JSON", path.display()))?;
            let rows = value.as_array().with_context(|| format!("nuScenes table {} is not a JSON array", path.display()))?;
            for (i, row) in rows.iter().enumerate() {
                if let Err(e) = serde_path_to_error::deserialize::<_, T>(row) {
                    let tok = row.get("token").and_then(|t| t.as_str()).unwrap_or("<no token>");
                    let field = match e.path().to_string() {
                        p if p == "." => String::new(),
                        p => format!("field `{p}`: "),
                    };
                    bail!("nuScenes table {}: record {i} (token {tok}): {field}{}", path.display(), e.inner());
                }
            }
            Err(fast_err).with_context(|| format!("parsing nuScenes table {}", path.display()))
        }
    }
}
