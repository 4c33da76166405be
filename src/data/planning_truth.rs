//! The scoring truth of one real-data planning sample, as `pwm tokenize` stores it in the
//! `truth` text field of planning shards (JSON, one per record) so that `pwm eval --checkpoint`
//! can score a planner on nuScenes or NAVSIM shards without the dataroot: the ground-truth
//! waypoints with their mask, the other objects' boxes at the current and each future waypoint
//! time (collision, BEV plots, the PDM score's agents), the nuScenes-style 13-value ego status
//! (what the ego-status MLP baseline reads) and, for NAVSIM, the logged ego path the PDM
//! score's map stand-ins are built from (docs/data/planning.md).
//!
//! Frame of everything: the ego's rear axle at the sample's time, x forward, y left, metres,
//! yaw counter-clockwise (docs/METRICS.md §1).

use anyhow::{anyhow, bail, Result};
use serde::{Deserialize, Serialize};

/// An object's box in the current ego frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthBox {
    /// Track id, stable across the sample's frames (nuScenes instance, NAVSIM track token).
    pub id: String,
    /// Category name as the dataset spells it (`vehicle.car`, NAVSIM's `vehicle`, …).
    pub class: String,
    pub x: f64,
    pub y: f64,
    pub length: f64,
    pub width: f64,
    pub yaw: f64,
    /// Velocity in the current ego frame (m/s); 0 where the dataset gives none.
    #[serde(default)]
    pub vx: f64,
    #[serde(default)]
    pub vy: f64,
}

/// The scoring truth of one sample (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanningTruth {
    /// nuScenes sample token or NAVSIM scene token.
    pub token: String,
    /// Scene name (nuScenes) or log name (NAVSIM).
    pub scene: String,
    /// Ground-truth waypoints (x, y, heading) 0.5 s apart; zeros where masked.
    pub gt: Vec<[f64; 3]>,
    pub mask: Vec<bool>,
    /// Boxes now (`boxes[0]`) and at each waypoint's time (`boxes[k]` for waypoint k).
    pub boxes: Vec<Vec<TruthBox>>,
    /// The nuScenes-style 13-value ego status (`data::ego::ego_status_13` layout).
    pub ego_status_13: Vec<f32>,
    /// PWM command: 0 left, 1 right, 2 straight.
    pub command: u8,
    /// Ego speed now (m/s), and the logged ego poses before now (oldest first, in the current
    /// frame; NAVSIM only, else empty).
    pub speed: f64,
    #[serde(default)]
    pub history_poses: Vec<[f64; 3]>,
}

impl PlanningTruth {
    /// Parses the `truth` field of a record; `at` names the record for the error.
    pub fn from_json(text: &str, at: &str) -> Result<Self> {
        let t: PlanningTruth = serde_json::from_str(text).map_err(|e| anyhow!("{at}: field `truth` is not a planning truth: {e}"))?;
        if t.mask.len() != t.gt.len() || t.boxes.len() != t.gt.len() + 1 {
            bail!("{at}: field `truth` of {}: {} waypoints, {} mask entries and {} box lists (expected waypoints + 1)", t.token, t.gt.len(), t.mask.len(), t.boxes.len());
        }
        Ok(t)
    }
}

/// The answer text of a real sample: `"<scene text>; the ego vehicle <move>."`, where the move
/// comes from the future motion because neither dataset captions its samples (the rule of
/// docs/data/planning.md): the speed change over the horizon ("speeds up" above +1 m/s, "slows
/// down" below −1 m/s, "stops" when it ends below 0.5 m/s, else "keeps its speed") and the
/// command ("turns left", "turns right", "keeps straight").
pub fn motion_caption(scene_text: &str, speed_now: f64, gt: &[[f64; 3]], mask: &[bool], command: u8) -> String {
    let last = (0..gt.len()).rev().find(|&k| mask[k]);
    let speed = match last {
        None => "keeps its speed",
        Some(k) => {
            // Mean speed over the last 0.5 s step of the horizon.
            let prev = if k == 0 { [0.0; 3] } else { gt[k - 1] };
            let end = (gt[k][0] - prev[0]).hypot(gt[k][1] - prev[1]) / 0.5;
            if end < 0.5 {
                "stops"
            } else if end > speed_now + 1.0 {
                "speeds up"
            } else if end < speed_now - 1.0 {
                "slows down"
            } else {
                "keeps its speed"
            }
        }
    };
    let turn = match command {
        crate::world::truth::CMD_LEFT => "turns left",
        crate::world::truth::CMD_RIGHT => "turns right",
        _ => "keeps straight",
    };
    let scene = scene_text.trim().trim_end_matches('.');
    let scene = if scene.is_empty() { "A road scene" } else { scene };
    format!("{scene}; the ego vehicle {speed} and {turn}.")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn captions_follow_the_future_motion() {
        let straight: Vec<[f64; 3]> = (1..=6).map(|k| [5.0 * k as f64 * 0.5, 0.0, 0.0]).collect();
        let mask = vec![true; 6];
        assert_eq!(motion_caption("Night, rain.", 5.0, &straight, &mask, 2), "Night, rain; the ego vehicle keeps its speed and keeps straight.");
        assert!(motion_caption("", 9.0, &straight, &mask, 0).contains("slows down and turns left"));
        assert!(motion_caption("x", 1.0, &straight, &mask, 1).contains("speeds up and turns right"));
        let stopped = vec![[1.0, 0.0, 0.0]; 6];
        assert!(motion_caption("x", 3.0, &stopped, &mask, 2).contains("stops"));
    }

    #[test]
    fn bad_truth_is_named() {
        let e = PlanningTruth::from_json("{}", "shard s record 3").unwrap_err().to_string();
        assert!(e.contains("shard s record 3") && e.contains("`truth`"), "{e}");
        let t = PlanningTruth { token: "t".into(), scene: "s".into(), gt: vec![[0.0; 3]; 2], mask: vec![true; 2], boxes: vec![vec![]; 2], ego_status_13: vec![0.0; 13], command: 2, speed: 0.0, history_poses: vec![] };
        let e = PlanningTruth::from_json(&serde_json::to_string(&t).unwrap(), "r").unwrap_err().to_string();
        assert!(e.contains("expected waypoints + 1"), "{e}");
    }
}
