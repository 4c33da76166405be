//! The nuScenes CAN bus expansion (`<dataroot>/can_bus/`), as far as the ego status needs it:
//! the `pose` messages, and the rule that picks one per keyframe and expresses it in the
//! keyframe's ego frame (docs/data/planning.md, "Ego status source").
//!
//! Layout (facts of the devkit's `nuscenes/can_bus/can_bus_api.py` and its README): one JSON file
//! per scene and message, `can_bus/<scene name>_<message>.json` (e.g. `scene-0061_pose.json`),
//! a list of messages in time order. A `pose` message (50 Hz) holds `utime` (µs, the measurement
//! time, the clock of the 13 tables' timestamps), `pos` [3] (global, as `ego_pose.translation`),
//! `orientation` [4] (quaternion w, x, y, z), `vel` [3] (m/s), `accel` [3] (m/s²) and
//! `rotation_rate` [3] (rad/s), the last three in the ego vehicle frame (x forward, y left,
//! z up). The other messages (`ms_imu`, `steeranglefeedback`, `vehicle_monitor`,
//! `zoe_veh_info`, `zoesensors`, and the derived `meta` and `route`) are not read. The devkit
//! lists the scenes recorded without CAN data ([`CAN_BLACKLIST`]); pwm treats them as having
//! no file even if one is present, as the devkit refuses them.
//!
//! Rule ([`motion_at`]): the message taken for a keyframe at time `t` is the latest one with
//! `utime <= t`, provided `t - utime <= MAX_LAG_US` (50 ms: at 50 Hz the latest message is
//! at most 20 ms old, so the tolerance allows two dropped messages, while a gap in the log
//! longer than that is not bridged with a stale reading). Values are taken as measured, not
//! extrapolated to `t`. The message's ego frame is turned into the keyframe's by the heading
//! change over the lag, `rotation_rate.z · (t − utime)` (at most about 0.05 rad at 1 rad/s over
//! 50 ms); the yaw rate, not `orientation`, gives that angle because the README does not say in
//! which frame `orientation` is given, and the rate is an ego-frame quantity by definition.

use super::planning::EgoMotion;
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Folder of the expansion under a dataroot.
pub const CAN_BUS_DIR: &str = "can_bus";
/// Scene numbers (`scene-NNNN`) the devkit lists as having no CAN bus data.
pub const CAN_BLACKLIST: [u32; 21] = [161, 162, 163, 164, 165, 166, 167, 168, 170, 171, 172, 173, 174, 175, 176, 309, 310, 311, 312, 313, 314];
/// Largest age (µs) of the message taken for a keyframe (see the module docs).
pub const MAX_LAG_US: u64 = 50_000;

/// One `pose` message. Other keys of a message are ignored.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
pub struct PoseMessage {
    /// Measurement time (µs).
    pub utime: u64,
    /// Global position (m).
    pub pos: [f64; 3],
    /// Orientation quaternion (w, x, y, z).
    pub orientation: [f64; 4],
    /// Velocity in the ego frame (m/s).
    pub vel: [f64; 3],
    /// Acceleration in the ego frame (m/s²).
    pub accel: [f64; 3],
    /// Angular velocity in the ego frame (rad/s).
    pub rotation_rate: [f64; 3],
}

/// The path of a scene's message file under `dataroot`.
pub fn message_path(dataroot: &Path, scene: &str, message: &str) -> PathBuf {
    dataroot.join(CAN_BUS_DIR).join(format!("{scene}_{message}.json"))
}

/// Whether the devkit lists `scene` (e.g. `scene-0161`) as having no CAN bus data.
pub fn blacklisted(scene: &str) -> bool {
    scene.strip_prefix("scene-").and_then(|n| n.parse::<u32>().ok()).is_some_and(|n| CAN_BLACKLIST.contains(&n))
}

/// The `pose` messages of `scene`, or `None` where the dataroot has no `can_bus/` folder, the
/// scene has no pose file, or the devkit lists the scene as having no CAN data. A file that is
/// not a list of pose messages in time order is an error naming the file, the message and the
/// field.
pub fn load_pose(dataroot: &Path, scene: &str) -> Result<Option<Vec<PoseMessage>>> {
    let path = message_path(dataroot, scene, "pose");
    if blacklisted(scene) || !path.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path).with_context(|| format!("reading CAN bus file {}", path.display()))?;
    let value: serde_json::Value = serde_json::from_slice(&bytes).with_context(|| format!("CAN bus file {} is not valid JSON", path.display()))?;
    let rows = value.as_array().with_context(|| format!("CAN bus file {}: expected a JSON list of pose messages", path.display()))?;
    let mut out = Vec::with_capacity(rows.len());
    for (i, row) in rows.iter().enumerate() {
        let m: PoseMessage = serde_path_to_error::deserialize(row).map_err(|e| {
            let field = match e.path().to_string() {
                p if p == "." => String::new(),
                p => format!("field `{p}`: "),
            };
            anyhow::anyhow!("CAN bus file {}: message {i}: {field}{}", path.display(), e.inner())
        })?;
        if let Some(prev) = out.last().map(|p: &PoseMessage| p.utime) {
            if m.utime < prev {
                bail!("CAN bus file {}: message {i}: field `utime` = {} is earlier than the previous message's {prev} (expected messages in time order)", path.display(), m.utime);
            }
        }
        out.push(m);
    }
    Ok(Some(out))
}

/// The message the rule takes for time `t_us` (see the module docs): the latest at or before
/// it, if it is at most [`MAX_LAG_US`] old. `messages` are in time order.
pub fn latest_at_or_before(messages: &[PoseMessage], t_us: u64) -> Option<&PoseMessage> {
    let after = messages.partition_point(|m| m.utime <= t_us);
    let m = messages[..after].last()?;
    (t_us - m.utime <= MAX_LAG_US).then_some(m)
}

/// Rotates a planar vector from a frame into one turned by `angle` (rad, counter-clockwise).
fn into_turned_frame(v: [f64; 3], angle: f64) -> [f64; 2] {
    let (c, s) = (angle.cos(), angle.sin());
    [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
}

/// The ego motion at time `t_us` in the ego frame at `t_us`, from the message the rule takes
/// (`None` when no message qualifies).
pub fn motion_at(messages: &[PoseMessage], t_us: u64) -> Option<EgoMotion> {
    let m = latest_at_or_before(messages, t_us)?;
    let yaw_rate = m.rotation_rate[2];
    let turn = yaw_rate * (t_us - m.utime) as f64 * 1e-6;
    Some(EgoMotion { velocity: into_turned_frame(m.vel, turn), acceleration: into_turned_frame(m.accel, turn), yaw_rate })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(utime: u64, vel: [f64; 3], yaw_rate: f64) -> PoseMessage {
        PoseMessage { utime, pos: [0.0; 3], orientation: [1.0, 0.0, 0.0, 0.0], vel, accel: [0.5, 0.0, 9.8], rotation_rate: [0.0, 0.0, yaw_rate] }
    }

    #[test]
    fn the_latest_message_at_or_before_within_the_tolerance_is_taken() {
        let ms: Vec<PoseMessage> = (0..5).map(|k| msg(1_000_000 + k * 20_000, [k as f64, 0.0, 0.0], 0.0)).collect();
        // Exactly on a message, between two (the earlier one, not the nearer later one), before all.
        assert_eq!(latest_at_or_before(&ms, 1_040_000).map(|m| m.utime), Some(1_040_000));
        assert_eq!(latest_at_or_before(&ms, 1_059_000).map(|m| m.utime), Some(1_040_000));
        assert_eq!(latest_at_or_before(&ms, 999_999), None);
        // After the last message: taken up to MAX_LAG_US, refused beyond.
        assert_eq!(latest_at_or_before(&ms, 1_080_000 + MAX_LAG_US).map(|m| m.utime), Some(1_080_000));
        assert_eq!(latest_at_or_before(&ms, 1_080_001 + MAX_LAG_US), None);
        assert!(motion_at(&[], 5).is_none());
    }

    #[test]
    fn a_lagging_message_is_turned_into_the_keyframe_frame() {
        // 10 m/s forward while turning left at 1 rad/s, measured 40 ms before the keyframe: in
        // the keyframe's frame (turned 0.04 rad further left) the velocity points slightly right.
        let m = msg(1_000_000, [10.0, 0.0, 0.0], 1.0);
        let now = motion_at(&[m], 1_000_000).unwrap();
        assert_eq!((now.velocity, now.yaw_rate), ([10.0, 0.0], 1.0));
        let later = motion_at(&[m], 1_040_000).unwrap();
        let a = 0.04f64;
        assert!((later.velocity[0] - 10.0 * a.cos()).abs() < 1e-12 && (later.velocity[1] + 10.0 * a.sin()).abs() < 1e-12, "{:?}", later.velocity);
        assert!((later.acceleration[0] - 0.5 * a.cos()).abs() < 1e-12 && (later.acceleration[1] + 0.5 * a.sin()).abs() < 1e-12);
        assert!((later.velocity[0].hypot(later.velocity[1]) - 10.0).abs() < 1e-12, "a rotation keeps the speed");
    }

    #[test]
    fn files_are_read_and_bad_ones_named_with_their_field() {
        let d = tempfile::tempdir().unwrap();
        assert!(load_pose(d.path(), "scene-0001").unwrap().is_none(), "no can_bus folder");
        std::fs::create_dir(d.path().join(CAN_BUS_DIR)).unwrap();
        let good = r#"[{"utime": 5, "pos": [1, 2, 0], "orientation": [1, 0, 0, 0], "vel": [3, 0, 0], "accel": [0, 0, 9.8], "rotation_rate": [0, 0, 0.1], "extra": 1}]"#;
        std::fs::write(message_path(d.path(), "scene-0001", "pose"), good).unwrap();
        let ms = load_pose(d.path(), "scene-0001").unwrap().unwrap();
        assert_eq!((ms.len(), ms[0].utime, ms[0].vel[0], ms[0].rotation_rate[2]), (1, 5, 3.0, 0.1));
        // The devkit's scenes without CAN data have none, whatever lies on disk.
        std::fs::write(message_path(d.path(), "scene-0161", "pose"), good).unwrap();
        assert!(blacklisted("scene-0161") && !blacklisted("scene-0169") && !blacklisted("scene-x"));
        assert!(load_pose(d.path(), "scene-0161").unwrap().is_none());
        let bad = |body: &str, want: &[&str]| {
            std::fs::write(message_path(d.path(), "scene-0002", "pose"), body).unwrap();
            let e = format!("{:#}", load_pose(d.path(), "scene-0002").unwrap_err());
            assert!(want.iter().all(|w| e.contains(w)) && e.contains("scene-0002_pose.json") && !e.contains('\n'), "{e}");
        };
        bad(&good.replace("\"vel\": [3, 0, 0]", "\"vel\": [3]"), &["message 0", "field `vel`"]);
        bad(&good.replace("\"utime\": 5, ", ""), &["message 0", "utime"]);
        bad("{\"utime\": 5}", &["expected a JSON list"]);
        bad("[1,", &["not valid JSON"]);
        let two = format!("[{},{}]", &good[1..good.len() - 1], &good[1..good.len() - 1].replace("\"utime\": 5", "\"utime\": 4"));
        bad(&two, &["message 1", "`utime` = 4", "time order"]);
    }
}
