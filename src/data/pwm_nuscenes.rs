//! Reader of the PWM release's preprocessed nuScenes layout (HF `talas/pwm_datasets`, the files
//! the paper's code reads; docs/data/pwm_release.md):
//!
//! ```text
//! <root>/CAM_FRONT_<split>_imgs_path.json    sample token → {"prev": [...], "next": [...]}
//! <root>/ominidrive/plan_<split>_filter_w_ego_w_cmd_1s_to_19s.json
//! ```
//!
//! `prev` lists the frames up to and including the current one (oldest first), `next` the frames
//! after it; lists may be shorter than the window (scene start / end) and an entry that is a
//! number (the paper pads with `-100`) is a missing frame. Each plan record is, as the paper's
//! loader reads it, `[[turn, …, {plan, plan_mask, ego_status, plan_command, scene_name, id},
//! {token}]]` (`record[0][1]["a"]` the scene description); a flat object with those fields is
//! read too. `plan` / `plan_mask` are `(1, 6, 2)` (the loader takes `[0]`) or `(6, 2)`; `plan`
//! is `[x, y]` per waypoint in the LiDAR-style frame of the published planners (x right, y
//! forward). The reader turns it into pwm's ego frame (x forward, y left) and gives each
//! waypoint the heading of its step (the release has none).
//!
//! The command numbering is settled from the data (the facts disagree: PWM's text map reads
//! `plan_command` as 0 left, 1 right, 2 forward; UniAD / VAD number 0 right, 1 left, 2 forward,
//! from the last waypoint's lateral offset, ±2 m): see [`settle_numbering`].

use crate::world::truth::{command_from_offset, CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT};
use anyhow::{anyhow, bail, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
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

// The file names are the exporter's (the world sits below the readers).
pub use crate::world::pwm_nuscenes_export::{images_file, plan_file};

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
    /// The record's scene description (`record[0][1]["a"]`; empty when absent).
    pub description: String,
    /// `scene_name` of the record (empty when absent).
    pub scene: String,
}

/// The samples of a split, with what was left out.
#[derive(Debug, Clone)]
pub struct PwmNuscenes {
    pub samples: Vec<PwmNuscenesSample>,
    pub numbering: Numbering,
    /// Frame-list tokens without a planning record (skipped).
    pub without_plan: usize,
}

fn read_json(path: &Path, expected: &str) -> Result<Value> {
    let bytes = std::fs::read(path).map_err(|e| anyhow!("cannot read {} ({e}); expected {expected}", path.display()))?;
    serde_json::from_slice(&bytes).map_err(|e| anyhow!("{}: not JSON ({e}); expected {expected}", path.display()))
}

/// A list of numbers, or the list wrapped once (the release's `(1, N, …)` leading axis).
fn unwrap_batch(v: &Value) -> &Value {
    match v {
        Value::Array(a) if a.len() == 1 && a[0].as_array().is_some_and(|r| r.first().is_some_and(Value::is_array)) => &a[0],
        other => other,
    }
}

fn numbers(v: &Value) -> Option<Vec<f64>> {
    v.as_array()?.iter().map(Value::as_f64).collect()
}

/// The planning fields, token and description of one plan record (see the module docs).
fn record_parts<'a>(r: &'a Value, at: &str) -> Result<(&'a serde_json::Map<String, Value>, String, String)> {
    if let Some(o) = r.as_object().filter(|o| o.contains_key("plan")) {
        let token = o.get("token").and_then(Value::as_str).ok_or_else(|| anyhow!("{at}: field `token` is missing or not a string"))?;
        return Ok((o, token.to_string(), String::new()));
    }
    let turns = match r.as_array() {
        Some(a) => match a.as_slice() {
            [Value::Array(inner)] => inner,
            _ => a,
        },
        None => bail!("{at}: expected an object with `plan` or a list of dicts [..., {{plan, ...}}, {{token}}], got {}", kind(r)),
    };
    let plan = turns.iter().rev().find_map(|t| t.as_object().filter(|o| o.contains_key("plan"))).ok_or_else(|| anyhow!("{at}: no dict with field `plan` in the record"))?;
    let token = turns.iter().rev().find_map(|t| t.get("token").and_then(Value::as_str)).ok_or_else(|| anyhow!("{at}: no dict with a string field `token` in the record"))?;
    let description = turns.get(1).and_then(|t| t.get("a")).and_then(Value::as_str).unwrap_or_default();
    Ok((plan, token.to_string(), description.to_string()))
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a bool",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

/// The pwm-frame waypoints of a release plan: (x, y) = (forward, −right), heading of each step.
fn waypoints(plan: &Value, at: &str) -> Result<Vec<[f64; 3]>> {
    let rows = unwrap_batch(plan).as_array().ok_or_else(|| anyhow!("{at}: field `plan` is {} (expected a list of [x, y])", kind(plan)))?;
    let mut out = Vec::with_capacity(rows.len());
    let (mut px, mut py, mut heading) = (0.0, 0.0, 0.0);
    for (k, p) in rows.iter().enumerate() {
        let xy = numbers(p).filter(|v| v.len() >= 2).ok_or_else(|| anyhow!("{at}: field `plan[{k}]` is {p} (expected [x, y] numbers)"))?;
        let (x, y) = (xy[1], -xy[0]);
        // A step shorter than 5 cm keeps the previous heading (a stopped car has none of its own).
        if (x - px).hypot(y - py) > 0.05 {
            heading = (y - py).atan2(x - px);
        }
        out.push([x, y, heading]);
        (px, py) = (x, y);
    }
    Ok(out)
}

/// A mask entry: a number, a bool or a list of numbers; valid when all are non-zero.
fn mask_of(m: &Value) -> Option<bool> {
    match m {
        Value::Array(v) => numbers(m).map(|v2| !v.is_empty() && v2.iter().all(|&x| x != 0.0)),
        x => x.as_f64().map(|x| x != 0.0).or_else(|| x.as_bool()),
    }
}

/// The command the last valid waypoint's lateral offset implies (PWM encoding; `None` when no
/// waypoint is valid): ≥ 2 m left ⇒ left, ≥ 2 m right ⇒ right, else straight.
pub fn implied_command(wps: &[[f64; 3]], mask: &[bool]) -> Option<u8> {
    let k = (0..wps.len()).rev().find(|&k| mask[k])?;
    Some(command_from_offset(wps[k][1]))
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
            "{file}: cannot settle the plan_command numbering (ambiguous): of {} turning records, {} agree with 0 left/1 right (pwm) and {} with 0 right/1 left (uniad), neither reaches 80 %; set data.pwm_nuscenes.command_numbering = \"pwm\" or \"uniad\"",
            counts[2], counts[0], counts[1]
        ),
    }
}

/// One frame list (`prev` or `next`) of a token: paths joined to `image_root`, `None` for padding.
fn frame_list(entry: &Value, key: &str, token: &str, image_root: &Path, file: &Path) -> Result<Vec<Option<PathBuf>>> {
    let list = entry.get(key).ok_or_else(|| anyhow!("{}: token {token}: field `{key}` is missing (expected a list of image paths)", file.display()))?;
    let items = list.as_array().ok_or_else(|| anyhow!("{}: token {token}: field `{key}` is {} (expected a list of image paths)", file.display(), kind(list)))?;
    items
        .iter()
        .enumerate()
        .map(|(k, p)| match p {
            Value::String(s) => Ok(Some(image_root.join(s))),
            Value::Number(_) => Ok(None),
            other => bail!("{}: token {token}: field `{key}[{k}]` is {} (expected an image path or the -100 padding)", file.display(), kind(other)),
        })
        .collect()
}

impl PwmNuscenes {
    /// Reads a split of the release (see the module docs).
    pub fn load(src: &PwmNuscenesSource) -> Result<PwmNuscenes> {
        let images_path = src.root.join(images_file(&src.split));
        let plan_path = src.root.join(plan_file(&src.split));
        let lists = read_json(&images_path, "an object of sample token → {\"prev\": [paths], \"next\": [paths]}")?;
        let lists = lists.as_object().ok_or_else(|| anyhow!("{}: top level is {} (expected an object of sample token → frame lists)", images_path.display(), kind(&lists)))?;
        let plans = read_json(&plan_path, "a list of plan records")?;
        let plans = plans.as_array().ok_or_else(|| anyhow!("{}: top level is {} (expected a list of plan records)", plan_path.display(), kind(&plans)))?;
        let plan_file = plan_path.display().to_string();
        let image_root = if src.image_root.as_os_str().is_empty() { &src.root } else { &src.image_root };
        let mut samples = Vec::new();
        let mut pairs = Vec::new();
        let mut planned = std::collections::HashSet::new();
        for (i, r) in plans.iter().enumerate() {
            let (fields, token, description) = record_parts(r, &format!("{plan_file}: record {i}"))?;
            let at = format!("{plan_file}: record {i} (token {token})");
            let field = |name: &str| fields.get(name).ok_or_else(|| anyhow!("{at}: field `{name}` is missing"));
            let wps = waypoints(field("plan")?, &at)?;
            let mask_v = field("plan_mask")?;
            let mask_rows = unwrap_batch(mask_v).as_array().ok_or_else(|| anyhow!("{at}: field `plan_mask` is {} (expected a list)", kind(mask_v)))?;
            if mask_rows.len() != wps.len() {
                bail!("{at}: field `plan_mask` has {} entries for {} waypoints", mask_rows.len(), wps.len());
            }
            let mask = mask_rows.iter().enumerate().map(|(k, m)| mask_of(m).ok_or_else(|| anyhow!("{at}: field `plan_mask[{k}]` = {m} is not a number or list of numbers"))).collect::<Result<Vec<_>>>()?;
            let ego_v = field("ego_status")?;
            let ego_status = numbers(unwrap_batch(ego_v)).ok_or_else(|| anyhow!("{at}: field `ego_status` = {ego_v} (expected a list of numbers)"))?;
            let cmd_v = field("plan_command")?;
            let command = cmd_v.as_u64().filter(|&c| c <= 2).ok_or_else(|| anyhow!("{at}: field `plan_command` = {cmd_v} (expected 0, 1 or 2)"))? as u8;
            if let Some(implied) = implied_command(&wps, &mask) {
                pairs.push((command, implied));
            }
            // The paper's loader indexes the frame lists by the record's token: a plan without
            // one is a broken release, not a gap.
            let entry = lists.get(&token).ok_or_else(|| anyhow!("{}: no frame lists for token {token} (of {at})", images_path.display()))?;
            let (prev, next) = (frame_list(entry, "prev", &token, image_root, &images_path)?, frame_list(entry, "next", &token, image_root, &images_path)?);
            let scene = fields.get("scene_name").and_then(Value::as_str).unwrap_or_default().to_string();
            planned.insert(token.clone());
            samples.push(PwmNuscenesSample { token, prev, next, waypoints: wps, mask, ego_status, command, description, scene });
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
        let without_plan = lists.keys().filter(|t| !planned.contains(t.as_str())).count();
        if without_plan > 0 {
            tracing::warn!("pwm-nuscenes: {without_plan} frame-list tokens without a plan record skipped");
        }
        Ok(PwmNuscenes { samples, numbering, without_plan })
    }
}

/// Entry `index` of a frame list, or `None` when padded or past the listed frames.
pub fn pick(list: &[Option<PathBuf>], index: Option<usize>) -> Option<PathBuf> {
    index.and_then(|i| list.get(i)).cloned().flatten()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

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
            // 4 of 20 wrong is still 80 %; 5 is not.
            assert_eq!(settle_numbering(&pairs(n, 4), "p").unwrap().0, n);
            assert!(settle_numbering(&pairs(n, 5), "p").is_err());
        }
        let e = settle_numbering(&pairs(Numbering::Pwm, 10), "plan.json").unwrap_err().to_string();
        assert!(e.contains("plan.json") && e.contains("ambiguous") && e.contains("command_numbering") && !e.contains('\n'), "{e}");
        // Straight-only data decides nothing.
        assert!(settle_numbering(&[(2, CMD_STRAIGHT); 5], "p").is_err());
    }

    #[test]
    fn plans_turn_into_the_ego_frame() {
        let w = waypoints(&json!([[0.0, 2.0], [-1.0, 4.0], [-1.0, 4.0]]), "p").unwrap();
        assert_eq!(w[0], [2.0, 0.0, 0.0]);
        assert!((w[1][1] - 1.0).abs() < 1e-12 && (w[1][2] - (1.0f64).atan2(2.0)).abs() < 1e-12);
        assert_eq!(w[2][2], w[1][2], "a standing step keeps the heading");
        // The release's (1, N, 2) layout reads the same.
        assert_eq!(waypoints(&json!([[[0.0, 2.0], [-1.0, 4.0], [-1.0, 4.0]]]), "p").unwrap(), w);
        assert_eq!(implied_command(&w, &[true, true, true]), Some(CMD_STRAIGHT));
        let left = waypoints(&json!([[-2.5, 9.0]]), "p").unwrap();
        assert_eq!(implied_command(&left, &[true]), Some(CMD_LEFT));
        assert_eq!(implied_command(&left, &[false]), None);
        assert!(waypoints(&json!([[1.0]]), "p").unwrap_err().to_string().contains("plan[0]"));
        assert!(waypoints(&json!("x"), "p").unwrap_err().to_string().contains("`plan` is a string"));
        assert_eq!((mask_of(&json!([1, 1])), mask_of(&json!([1, 0])), mask_of(&json!(0)), mask_of(&json!("1"))), (Some(true), Some(false), Some(false), None));
    }

    #[test]
    fn records_are_read_flat_or_as_the_papers_loader_nests_them() {
        let plan = json!({"plan": [[[0.0, 1.0]]], "plan_mask": [[[1, 1]]], "ego_status": [0.0], "plan_command": 2, "id": 0});
        let nested = json!([[{"q": "a", "a": "x"}, {"q": "desc", "a": "A wet road."}, {"q": "act", "a": "go"}, plan, {"token": "t1"}]]);
        let (fields, token, desc) = record_parts(&nested, "r").unwrap();
        assert_eq!((token.as_str(), desc.as_str(), fields.contains_key("plan_mask")), ("t1", "A wet road.", true));
        let mut flat = plan.clone();
        flat["token"] = json!("t2");
        assert_eq!(record_parts(&flat, "r").unwrap().1, "t2");
        let e = record_parts(&json!([[{"q": "a"}, plan]]), "plan.json: record 3").unwrap_err().to_string();
        assert!(e.contains("record 3") && e.contains("`token`"), "{e}");
        assert!(record_parts(&json!(5), "r").unwrap_err().to_string().contains("got a number"));
    }
}
