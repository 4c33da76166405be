//! Evaluation cases from any nuScenes-layout dataroot (the real dataset or the synthetic export),
//! through the reader of `data::nuscenes`. No PDM scene: the 13 tables carry no map polygons.
//!
//! The reader gives waypoint positions only; the ground-truth heading of each waypoint is the
//! yaw of the future keyframe's ego pose relative to the current one, read from the same tables
//! here (a heading inferred from the displacement would be wrong for a car that slides or
//! stops).

use super::cases::EvalCase;
use crate::data::nuscenes::{NuScenes, PlanningConfig};
use crate::metrics::planning::Box2;
use crate::world::geom::wrap_angle;
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::Path;

/// The version folder (`v1.0-*` holding `sample.json`) of a dataroot: the only one, or an
/// error naming the candidates.
pub fn find_nuscenes_version(dataroot: &Path) -> Result<String> {
    let entries = std::fs::read_dir(dataroot).with_context(|| format!("cannot read the dataset folder {}", dataroot.display()))?;
    let mut found: Vec<String> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("sample.json").is_file())
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .filter(|n| n.starts_with("v1.0-"))
        .collect();
    found.sort();
    match found.len() {
        0 => bail!("{} is not a nuScenes dataroot: no v1.0-*/sample.json inside", dataroot.display()),
        1 => Ok(found.remove(0)),
        _ => bail!("{} holds several nuScenes versions ({}); pick one with --version", dataroot.display(), found.join(", ")),
    }
}

/// Every planning sample of `<dataroot>/<version>` as an [`EvalCase`] (`planning` says how many
/// waypoints; image files are not needed and not checked).
pub fn nuscenes_cases(dataroot: &Path, version: &str, planning: &PlanningConfig) -> Result<Vec<EvalCase>> {
    let db = NuScenes::load(dataroot, version)?;
    let cfg = PlanningConfig { verify_files: false, ..planning.clone() };
    let samples = db.planning_samples(&cfg)?;
    let scene_index: HashMap<&str, usize> = db.scene.iter().enumerate().map(|(i, s)| (s.name.as_str(), i)).collect();
    let mut frame_in_scene: HashMap<usize, usize> = HashMap::new();
    let yaw_of = |sample: usize| -> Result<f64> {
        let key = db.sample_keyframes[sample]
            .get(&cfg.channel)
            .with_context(|| format!("sample {} has no {} keyframe", db.sample[sample].token, cfg.channel))?;
        Ok(db.ego_pose_of(*key)?.0.yaw)
    };
    let to_box = |b: &crate::data::nuscenes::EgoBox| Box2 {
        x: b.center[0],
        y: b.center[1],
        length: b.size[0],
        width: b.size[1],
        yaw: b.yaw,
        class: b.category.clone(),
    };
    let mut out = Vec::with_capacity(samples.len());
    for s in &samples {
        let scene = *scene_index.get(s.scene.as_str()).with_context(|| format!("sample {}: unknown scene {}", s.token, s.scene))?;
        let frame = frame_in_scene.entry(scene).or_insert(0);
        let now = db.find("sample", &s.token, "planning sample")?;
        let yaw_now = yaw_of(now)?;
        let mut gt = Vec::with_capacity(s.waypoints.len());
        let mut cur = now;
        for (k, w) in s.waypoints.iter().enumerate() {
            let heading = if s.waypoint_mask[k] {
                cur = db.find("sample", &db.sample[cur].next, &format!("sample {}", db.sample[cur].token))?;
                wrap_angle(yaw_of(cur)? - yaw_now)
            } else {
                0.0
            };
            gt.push([w[0], w[1], heading]);
        }
        out.push(EvalCase {
            token: s.token.clone(),
            scene,
            frame: *frame,
            gt,
            mask: s.waypoint_mask.clone(),
            objects: s.future_boxes.iter().map(|v| v.iter().map(to_box).collect()).collect(),
            current_objects: s.boxes.iter().map(to_box).collect(),
            ego_status: s.ego_status.iter().map(|&v| v as f32).collect(),
            command: s.command,
            pdm: None,
        });
        *frame += 1;
    }
    Ok(out)
}
