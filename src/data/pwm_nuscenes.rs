//! Reader of the PWM release's preprocessed nuScenes layout (HF `talas/pwm_datasets`, the files
//! the paper's code reads; docs/data/planning.md, "PWM release layouts"):
//!
//! ```text
//! <root>/CAM_FRONT_<split>_imgs_path.json    sample token → {"prev": [...], "next": [...]}
//! <root>/ominidrive/plan_<split>_filter_w_ego_w_cmd_1s_to_19s.json
//!                                            [{token, id, plan, plan_mask, ego_status, plan_command}]
//! ```
//!
//! `prev` lists the frames up to and including the current one (oldest first), `next` the frames
//! after it; a missing frame is the number `-100`. `plan` is the future waypoints `[x, y]` in the
//! LiDAR-style frame of the published planners (x right, y forward), 0.5 s apart; the reader
//! turns them into pwm's ego frame (x forward, y left) and derives each waypoint's heading from
//! its step (the release gives none).
//!
//! The command numbering is settled from the data (the facts disagree: PWM's text map reads
//! `plan_command` as 0 left, 1 right, 2 forward; UniAD / VAD number 0 right, 1 left, 2 forward,
//! from the last waypoint's lateral offset, ±2 m): see [`settle_numbering`].

use crate::world::truth::{CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT, COMMAND_THRESHOLD_M};
use anyhow::{anyhow, bail, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// `[data.pwm_nuscenes]` of `pwm tokenize`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PwmNuscenesSource {
    /// Holds `CAM_FRONT_<split>_imgs_path.json` and `ominidrive/`.
    pub root: PathBuf,
    /// `train` or `val`.
    pub split: String,
    /// Folder the listed image paths are relative to (empty: `root`); absolute paths are kept.
    pub image_root: PathBuf,
    /// `auto` (settled from the data), `pwm` (0 left, 1 right, 2 forward) or `uniad` (0 right,
    /// 1 left, 2 forward).
    pub command_numbering: String,
}

impl Default for PwmNuscenesSource {
    fn default() -> Self {
        Self { root: PathBuf::from("data/pwm_datasets/nuscenes"), split: "val".into(), image_root: PathBuf::new(), command_numbering: "auto".into() }
    }
}

/// How `plan_command` numbers the commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Numbering {
    /// 0 left, 1 right, 2 forward (PWM's text map).
    Pwm,
    /// 0 right, 1 left, 2 forward (UniAD / VAD).
    Uniad,
}

impl Numbering {
    /// PWM's command (0 left, 1 right, 2 straight) of a release command id.
    pub fn to_pwm(self, id: u8) -> u8 {
        match (self, id) {
            (Numbering::Pwm, 0) | (Numbering::Uniad, 1) => CMD_LEFT,
            (Numbering::Pwm, 1) | (Numbering::Uniad, 0) => CMD_RIGHT,
            _ => CMD_STRAIGHT,
        }
    }
}

/// One planning record of the release, as read.
#[derive(Debug, Clone, Deserialize)]
pub struct PlanRecord {
    pub token: String,
    /// `[x right, y forward]` per waypoint (extra values per row are ignored).
    pub plan: Vec<Vec<f64>>,
    /// Per waypoint a number or a list of numbers; valid when all are non-zero.
    pub plan_mask: Vec<serde_json::Value>,
    pub ego_status: Vec<f64>,
    pub plan_command: u8,
}

/// One sample of the release.
#[derive(Debug, Clone)]
pub struct PwmNuscenesSample {
    pub token: String,
    /// `prev` (the last is the current frame) and `next`; `None` where padded.
    pub prev: Vec<Option<PathBuf>>,
    pub next: Vec<Option<PathBuf>>,
    /// Waypoints (x forward, y left, heading) in the current ego frame, and their validity.
    pub waypoints: Vec<[f64; 3]>,
    pub mask: Vec<bool>,
    pub ego_status: Vec<f64>,
    /// PWM command.
    pub command: u8,
}

/// The samples of a split, with what was left out.
#[derive(Debug, Clone)]
pub struct PwmNuscenes {
    pub samples: Vec<PwmNuscenesSample>,
    pub numbering: Numbering,
    /// Frame-list tokens without a planning record, and planning records without frame lists.
    pub without_plan: usize,
    pub without_frames: usize,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path, expected: &str) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|e| anyhow!("cannot read {} ({e}); expected {expected}", path.display()))?;
    let de = &mut serde_json::Deserializer::from_slice(&bytes);
    serde_path_to_error::deserialize(de).map_err(|e| anyhow!("{}: at `{}`: {} (expected {expected})", path.display(), e.path(), e.inner()))
}

/// The pwm-frame waypoints of a release plan: (x, y) = (forward, −right), heading of each step.
fn waypoints(plan: &[Vec<f64>], at: &str) -> Result<Vec<[f64; 3]>> {
    let mut out = Vec::with_capacity(plan.len());
    let (mut px, mut py, mut heading) = (0.0, 0.0, 0.0);
    for (k, p) in plan.iter().enumerate() {
        let [right, fwd] = p.get(..2).and_then(|s| <[f64; 2]>::try_from(s).ok()).ok_or_else(|| anyhow!("{at}: plan[{k}] has {} values (expected [x, y])", p.len()))?;
        let (x, y) = (fwd, -right);
        // A step shorter than 5 cm keeps the previous heading (a stopped car has none of its own).
        if (x - px).hypot(y - py) > 0.05 {
            heading = (y - py).atan2(x - px);
        }
        out.push([x, y, heading]);
        (px, py) = (x, y);
    }
    Ok(out)
}

fn mask_of(m: &serde_json::Value) -> Option<bool> {
    match m {
        serde_json::Value::Array(v) => v.iter().map(|x| x.as_f64().map(|x| x != 0.0)).collect::<Option<Vec<_>>>().map(|v| !v.is_empty() && v.iter().all(|&b| b)),
        x => x.as_f64().map(|x| x != 0.0).or_else(|| x.as_bool()),
    }
}

/// The command the last valid waypoint's lateral offset implies (PWM encoding; `None` when no
/// waypoint is valid): beyond +2 m to the right ⇒ right, 2 m to the left ⇒ left.
pub fn implied_command(wps: &[[f64; 3]], mask: &[bool]) -> Option<u8> {
    let k = (0..wps.len()).rev().find(|&k| mask[k])?;
    let y_left = wps[k][1];
    Some(if y_left >= COMMAND_THRESHOLD_M {
        CMD_LEFT
    } else if y_left <= -COMMAND_THRESHOLD_M {
        CMD_RIGHT
    } else {
        CMD_STRAIGHT
    })
}

/// Settles the numbering from `(plan_command, implied command)` pairs: among the records whose
/// id is 0 or 1 and whose plan turns (the only ones that tell the numberings apart), the
/// numbering that agrees with at least 80 % of them wins. Returns it with the agreement counts
/// (pwm, uniad, deciding records); an error when neither clearly agrees.
pub fn settle_numbering(pairs: &[(u8, u8)], file: &str) -> Result<(Numbering, [usize; 3])> {
    let deciding: Vec<&(u8, u8)> = pairs.iter().filter(|(id, implied)| *id < 2 && *implied != CMD_STRAIGHT).collect();
    let agree = |n: Numbering| deciding.iter().filter(|(id, implied)| n.to_pwm(*id) == *implied).count();
    let counts = [agree(Numbering::Pwm), agree(Numbering::Uniad), deciding.len()];
    let clear = |a: usize| !deciding.is_empty() && a * 5 >= deciding.len() * 4;
    match (clear(counts[0]), clear(counts[1])) {
        (true, false) => Ok((Numbering::Pwm, counts)),
        (false, true) => Ok((Numbering::Uniad, counts)),
        _ => bail!(
            "{file}: cannot settle the plan_command numbering: of {} turning records, {} agree with 0 left/1 right (pwm) and {} with 0 right/1 left (uniad); set data.pwm_nuscenes.command_numbering = \"pwm\" or \"uniad\"",
            counts[2], counts[0], counts[1]
        ),
    }
}

impl PwmNuscenes {
    /// Reads a split of the release (see the module docs).
    pub fn load(src: &PwmNuscenesSource) -> Result<PwmNuscenes> {
        let images_path = src.root.join(format!("CAM_FRONT_{}_imgs_path.json", src.split));
        let plan_path = src.root.join(format!("ominidrive/plan_{}_filter_w_ego_w_cmd_1s_to_19s.json", src.split));
        let lists: HashMap<String, HashMap<String, Vec<serde_json::Value>>> = read_json(&images_path, "an object of sample token → {\"prev\": [paths], \"next\": [paths]}")?;
        let plans: Vec<PlanRecord> = read_json(&plan_path, "a list of {token, plan, plan_mask, ego_status, plan_command}")?;
        let plan_file = plan_path.display().to_string();
        let image_root = if src.image_root.as_os_str().is_empty() { &src.root } else { &src.image_root };
        let frames = |token: &str, key: &str| -> Result<Vec<Option<PathBuf>>> {
            let v = lists[token].get(key).ok_or_else(|| anyhow!("{}: token {token} has no `{key}` frame list", images_path.display()))?;
            v.iter()
                .map(|p| match p {
                    serde_json::Value::String(s) => Ok(Some(image_root.join(s))),
                    serde_json::Value::Number(_) => Ok(None),
                    other => bail!("{}: token {token}: `{key}` entry {other} is neither a path nor the -100 padding", images_path.display()),
                })
                .collect()
        };
        let mut samples = Vec::new();
        let mut pairs = Vec::new();
        let mut without_frames = 0;
        for (i, r) in plans.iter().enumerate() {
            let at = format!("{plan_file}: record {i} (token {})", r.token);
            if r.plan_mask.len() != r.plan.len() {
                bail!("{at}: {} plan_mask entries for {} waypoints", r.plan_mask.len(), r.plan.len());
            }
            if r.plan_command > 2 {
                bail!("{at}: plan_command = {} (expected 0, 1 or 2)", r.plan_command);
            }
            let wps = waypoints(&r.plan, &at)?;
            let mask = r.plan_mask.iter().enumerate().map(|(k, m)| mask_of(m).ok_or_else(|| anyhow!("{at}: plan_mask[{k}] = {m} is not a number or list of numbers"))).collect::<Result<Vec<_>>>()?;
            if let Some(implied) = implied_command(&wps, &mask) {
                pairs.push((r.plan_command, implied));
            }
            if !lists.contains_key(&r.token) {
                without_frames += 1;
                continue;
            }
            let (prev, next) = (frames(&r.token, "prev")?, frames(&r.token, "next")?);
            samples.push(PwmNuscenesSample { token: r.token.clone(), prev, next, waypoints: wps, mask, ego_status: r.ego_status.clone(), command: r.plan_command });
        }
        let numbering = match src.command_numbering.as_str() {
            "pwm" => Numbering::Pwm,
            "uniad" => Numbering::Uniad,
            "auto" => {
                let (n, [p, u, d]) = settle_numbering(&pairs, &plan_file)?;
                tracing::info!("pwm-nuscenes: plan_command numbering {n:?}: of {d} turning records {p} agree with pwm's, {u} with uniad's");
                n
            }
            other => bail!("data.pwm_nuscenes.command_numbering = {other:?} (expected \"auto\", \"pwm\" or \"uniad\")"),
        };
        for s in &mut samples {
            s.command = numbering.to_pwm(s.command);
        }
        let planned: std::collections::HashSet<&str> = plans.iter().map(|r| r.token.as_str()).collect();
        let without_plan = lists.keys().filter(|t| !planned.contains(t.as_str())).count();
        if without_plan > 0 || without_frames > 0 {
            tracing::warn!("pwm-nuscenes: {without_plan} frame-list tokens without a plan and {without_frames} plans without frame lists skipped");
        }
        Ok(PwmNuscenes { samples, numbering, without_plan, without_frames })
    }
}

/// Entry `index` of a frame list, or `None` when padded or past the listed frames.
pub fn pick(list: &[Option<PathBuf>], index: Option<usize>) -> Option<PathBuf> {
    index.and_then(|i| list.get(i)).cloned().flatten()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `(release id, implied PWM command)` pairs of a release numbered `n`, with `noise` wrong ids.
    fn pairs(n: Numbering, noise: usize) -> Vec<(u8, u8)> {
        let id_of = |cmd: u8| (0..3).find(|&id| n.to_pwm(id) == cmd).unwrap();
        let mut p: Vec<(u8, u8)> = [CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT].iter().cycle().take(30).map(|&c| (id_of(c), c)).collect();
        for (id, _) in p.iter_mut().filter(|(id, _)| *id < 2).take(noise) {
            *id = 1 - *id;
        }
        p
    }

    #[test]
    fn both_numberings_are_recognised_and_a_mix_is_refused() {
        for n in [Numbering::Pwm, Numbering::Uniad] {
            let (got, [p, u, d]) = settle_numbering(&pairs(n, 2), "plan.json").unwrap();
            assert_eq!(got, n);
            assert_eq!(d, 20);
            assert_eq!(if n == Numbering::Pwm { (p, u) } else { (u, p) }, (18, 2));
        }
        let e = settle_numbering(&pairs(Numbering::Pwm, 10), "plan.json").unwrap_err().to_string();
        assert!(e.contains("plan.json") && e.contains("command_numbering") && !e.contains('\n'), "{e}");
        // Straight-only data decides nothing.
        assert!(settle_numbering(&[(2, CMD_STRAIGHT); 5], "p").is_err());
    }

    #[test]
    fn plans_turn_into_the_ego_frame() {
        let w = waypoints(&[vec![0.0, 2.0], vec![-1.0, 4.0], vec![-1.0, 4.0]], "p").unwrap();
        assert_eq!(w[0], [2.0, 0.0, 0.0]);
        assert!((w[1][1] - 1.0).abs() < 1e-12 && (w[1][2] - (1.0f64).atan2(2.0)).abs() < 1e-12);
        assert_eq!(w[2][2], w[1][2], "a standing step keeps the heading");
        assert_eq!(implied_command(&w, &[true, true, true]), Some(CMD_STRAIGHT));
        let left = waypoints(&[vec![-2.5, 9.0]], "p").unwrap();
        assert_eq!(implied_command(&left, &[true]), Some(CMD_LEFT));
        assert_eq!(implied_command(&left, &[false]), None);
        assert!(waypoints(&[vec![1.0]], "p").unwrap_err().to_string().contains("plan[0]"));
        assert_eq!((mask_of(&serde_json::json!([1, 1])), mask_of(&serde_json::json!([1, 0])), mask_of(&serde_json::json!(0))), (Some(true), Some(false), Some(false)));
    }
}
