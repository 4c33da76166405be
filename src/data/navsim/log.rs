//! One NAVSIM / OpenScene log pickle (`navsim_logs/<split>/<log name>.pkl`): a list of frame
//! dicts at 2 Hz, typed here with the fields NAVSIM reads (docs/data/navsim.md lists them and
//! the public files they were learned from). Bad or missing fields are one-line errors naming
//! the file, the frame and the key.

use crate::io::pickle::{self, Value};
use anyhow::{bail, Result};
use std::path::Path;

/// The annotated boxes of one frame (`frame["anns"]`), as OpenScene stores them.
#[derive(Debug, Clone, PartialEq)]
pub struct Annotations {
    /// `gt_boxes`: (x, y, z, length, width, height, yaw) in this frame's ego (rear-axle) frame.
    pub boxes: Vec<[f64; 7]>,
    /// `gt_names`: nuPlan category (`vehicle`, `pedestrian`, `bicycle`, `traffic_cone`, …).
    pub names: Vec<String>,
    /// `gt_velocity_3d`: velocity in this frame's lidar frame (m/s).
    pub velocity_3d: Vec<[f64; 3]>,
    /// `instance_tokens`: one per box and frame.
    pub instance_tokens: Vec<String>,
    /// `track_tokens`: one per object, stable across frames.
    pub track_tokens: Vec<String>,
}

/// One frame of a log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogFrame {
    /// `token`: the frame's (lidar point cloud's) 16-hex-digit token; a scene is named after
    /// the token of its current frame.
    pub token: String,
    /// `timestamp` (µs).
    pub timestamp_us: i64,
    /// `log_name`.
    pub log_name: String,
    /// `scene_token`.
    pub scene_token: String,
    /// `map_location` (nuPlan map name).
    pub map_location: String,
    /// `roadblock_ids`: the route; empty means no route (`has_route` filters such scenes).
    pub roadblock_ids: Vec<String>,
    /// `ego2global_translation` (m).
    pub ego_translation: [f64; 3],
    /// `ego2global_rotation` as (w, x, y, z).
    pub ego_rotation: [f64; 4],
    /// `ego_dynamic_state`: (vx, vy, ax, ay) in the ego frame.
    pub ego_dynamic_state: [f64; 4],
    /// `driving_command`: one-hot (left, forward, right, unknown).
    pub driving_command: [f64; 4],
    /// `lidar2ego_rotation` (w, x, y, z), to bring `gt_velocity_3d` into the ego frame.
    pub lidar2ego_rotation: [f64; 4],
    /// `cams["CAM_F0"]["data_path"]`, relative to `sensor_blobs/<split>/`.
    pub cam_f0: Option<String>,
    /// `anns` (absent in test logs).
    pub annotations: Option<Annotations>,
}

/// Reads a log pickle and types every frame.
pub fn load_log(path: &Path) -> Result<Vec<LogFrame>> {
    let value = pickle::load(path)?;
    let file = path.display();
    let Value::List(frames) = value else {
        bail!("{file}: a NAVSIM log pickle holds a list of frame dicts, this one holds a {}", value.type_name());
    };
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| parse_frame(f).map_err(|e| anyhow::anyhow!("{file}: frame {i}{}: {e}", token_hint(f))))
        .collect()
}

fn token_hint(frame: &Value) -> String {
    frame.get("token").and_then(Value::as_str).map(|t| format!(" (token {t})")).unwrap_or_default()
}

/// A dict key of a frame, typed; errors say which key and what it should have been.
struct Fields<'a>(&'a Value);

impl<'a> Fields<'a> {
    fn get(&self, key: &str) -> Result<&'a Value, String> {
        self.0.get(key).ok_or_else(|| format!("key `{key}` is missing"))
    }

    fn string(&self, key: &str) -> Result<String, String> {
        let v = self.get(key)?;
        v.as_str().map(str::to_string).ok_or_else(|| format!("key `{key}`: expected a str, got a {}", v.type_name()))
    }

    fn int(&self, key: &str) -> Result<i64, String> {
        let v = self.get(key)?;
        v.as_i64().ok_or_else(|| format!("key `{key}`: expected an int, got a {}", v.type_name()))
    }

    fn numbers<const N: usize>(&self, key: &str) -> Result<[f64; N], String> {
        numbers_of(self.get(key)?).map_err(|e| format!("key `{key}`: {e}"))
    }

    fn strings(&self, key: &str) -> Result<Vec<String>, String> {
        let v = self.get(key)?;
        v.to_string_vec().ok_or_else(|| format!("key `{key}`: expected a list or array of str, got a {}", v.type_name()))
    }
}

fn numbers_of<const N: usize>(v: &Value) -> Result<[f64; N], String> {
    let got = v.to_f64_vec().ok_or_else(|| format!("expected {N} numbers, got a {}", v.type_name()))?;
    got.as_slice().try_into().map_err(|_| format!("expected {N} numbers, got {}", got.len()))
}

/// Rows of an (n, N) numeric array (or list of lists).
fn rows_of<const N: usize>(v: &Value, key: &str) -> Result<Vec<[f64; N]>, String> {
    let flat = v.to_f64_vec().ok_or_else(|| format!("key `{key}`: expected an (n, {N}) array, got a {}", v.type_name()))?;
    if let Value::Array(a) = v {
        let is_rows = (a.shape.len() == 2 && a.shape[1] == N) || a.is_empty();
        if !is_rows {
            return Err(format!("key `{key}`: expected an (n, {N}) array, got shape {:?}", a.shape));
        }
    }
    if flat.len() % N != 0 {
        return Err(format!("key `{key}`: {} numbers do not form rows of {N}", flat.len()));
    }
    Ok(flat.chunks_exact(N).map(|c| c.try_into().expect("chunk of N")).collect())
}

fn parse_frame(frame: &Value) -> Result<LogFrame, String> {
    if !matches!(frame, Value::Dict(_)) {
        return Err(format!("expected a frame dict, got a {}", frame.type_name()));
    }
    let f = Fields(frame);
    let driving_command = f.numbers::<4>("driving_command")?;
    if driving_command.iter().filter(|&&c| c == 1.0).count() != 1 || driving_command.iter().any(|&c| c != 0.0 && c != 1.0) {
        return Err(format!("key `driving_command`: expected a one-hot vector of 4, got {driving_command:?}"));
    }
    let cam_f0 = match frame.get("cams") {
        None | Some(Value::None) => None,
        Some(cams @ Value::Dict(_)) => match cams.get("CAM_F0") {
            None => None,
            Some(cam) => Some(Fields(cam).string("data_path").map_err(|e| format!("key `cams.CAM_F0`: {e}"))?),
        },
        Some(other) => return Err(format!("key `cams`: expected a dict, got a {}", other.type_name())),
    };
    let annotations = match frame.get("anns") {
        None | Some(Value::None) => None,
        Some(anns) => Some(parse_annotations(anns).map_err(|e| format!("key `anns`: {e}"))?),
    };
    let lidar2ego_rotation = match frame.get("lidar2ego_rotation") {
        None => [1.0, 0.0, 0.0, 0.0],
        Some(v) => numbers_of::<4>(v).map_err(|e| format!("key `lidar2ego_rotation`: {e}"))?,
    };
    Ok(LogFrame {
        token: f.string("token")?,
        timestamp_us: f.int("timestamp")?,
        log_name: f.string("log_name")?,
        scene_token: f.string("scene_token")?,
        map_location: f.string("map_location")?,
        roadblock_ids: f.strings("roadblock_ids")?,
        ego_translation: f.numbers::<3>("ego2global_translation")?,
        ego_rotation: f.numbers::<4>("ego2global_rotation")?,
        ego_dynamic_state: f.numbers::<4>("ego_dynamic_state")?,
        driving_command,
        lidar2ego_rotation,
        cam_f0,
        annotations,
    })
}

fn parse_annotations(anns: &Value) -> Result<Annotations, String> {
    if !matches!(anns, Value::Dict(_)) {
        return Err(format!("expected a dict, got a {}", anns.type_name()));
    }
    let f = Fields(anns);
    let a = Annotations {
        boxes: rows_of::<7>(f.get("gt_boxes")?, "gt_boxes")?,
        names: f.strings("gt_names")?,
        velocity_3d: rows_of::<3>(f.get("gt_velocity_3d")?, "gt_velocity_3d")?,
        instance_tokens: f.strings("instance_tokens")?,
        track_tokens: f.strings("track_tokens")?,
    };
    let n = a.boxes.len();
    let lens = [a.names.len(), a.velocity_3d.len(), a.instance_tokens.len(), a.track_tokens.len()];
    if lens.iter().any(|&l| l != n) {
        return Err(format!(
            "gt_boxes has {n} rows but gt_names / gt_velocity_3d / instance_tokens / track_tokens have {lens:?} (all must match)"
        ));
    }
    Ok(a)
}
