//! [`EvalCase`]: one planning evaluation sample, whatever its source — the synthetic world
//! ([`synthetic_case`], with an optional NAVSIM PDM scene) or a nuScenes-layout dataroot
//! ([`nuscenes_cases`](super::nuscenes::nuscenes_cases), no PDM scene: nuScenes has no
//! drivable-area polygons in its 13 tables).
//!
//! Frame of everything in a case: the ego's rear axle at the sample's time, x forward, y left,
//! metres, heading counter-clockwise (docs/METRICS.md §1). Waypoint k (1-based) lies k·0.5 s ahead.

use crate::data::ego::{ego_status_13, EGO_STATUS_13};
use super::pdm_scene::synthetic_pdm_scene;
use crate::metrics::pdms::PdmScene;
use crate::metrics::planning::Box2;
use crate::world::geom::{wrap_angle, Pose2};
use crate::world::nuscenes_export;
use crate::world::sim::ObjectState as WorldObject;
use crate::world::{SceneSim, SynthConfig};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// One planning evaluation sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalCase {
    /// Sample token: the nuScenes sample token where the sample is a keyframe of the nuScenes
    /// export (so predictions for the export and for the world match), else
    /// `synth-<seed>-s<scene>-f<frame>`.
    pub token: String,
    /// Scene index (synthetic) or position in `scene.json` (nuScenes).
    pub scene: usize,
    /// Frame index in the scene (synthetic) or keyframe index in the scene (nuScenes).
    pub frame: usize,
    /// Ground-truth waypoints (x, y, heading), one per 0.5 s, in the current ego frame; zeros
    /// where masked.
    pub gt: Vec<[f64; 3]>,
    /// Which waypoints exist (false past the end of a scene).
    pub mask: Vec<bool>,
    /// Other objects' boxes at each future waypoint time in the current ego frame (index k−1
    /// for waypoint k; empty where masked): the collision metric's occupancy.
    pub objects: Vec<Vec<Box2>>,
    /// Other objects' boxes now (for BEV plots).
    pub current_objects: Vec<Box2>,
    /// The 13-value ego status of [`ego_status_13`].
    pub ego_status: Vec<f32>,
    /// PWM command: 0 left, 1 right, 2 straight.
    pub command: u8,
    /// The NAVSIM PDM scene, where the source has a map (the synthetic world).
    pub pdm: Option<PdmScene>,
}

impl EvalCase {
    /// Number of waypoints.
    pub fn num_waypoints(&self) -> usize {
        self.gt.len()
    }

    /// Whether every waypoint exists (VAD keeps only such samples).
    pub fn is_full(&self) -> bool {
        self.mask.iter().all(|&m| m)
    }
}

fn box2(o: &WorldObject, ego: &Pose2) -> Box2 {
    let r = ego.relative(&o.pose);
    Box2 { x: r.x, y: r.y, length: o.size[0], width: o.size[1], yaw: r.yaw, class: o.class.nuscenes_name().to_string() }
}

/// The token of a synthetic sample (see [`EvalCase::token`]).
pub fn synthetic_token(cfg: &SynthConfig, scene: usize, frame: usize) -> String {
    let every = (cfg.fps / cfg.nuscenes.keyframe_hz.max(1)) as usize;
    if every > 0 && frame.is_multiple_of(every) && frame < cfg.frames_per_scene {
        nuscenes_export::token(cfg.seed, &format!("sample {scene} {}", frame / every))
    } else {
        format!("synth-{}-s{scene:04}-f{frame:04}", cfg.seed)
    }
}

/// The case of frame `frame` of the simulated scene `sim` (index `scene`): `num_waypoints`
/// future waypoints at 0.5 s from the simulation (masked past its end), the boxes of every
/// object at those times, the ego status, and with `with_pdm` the PDM scene (which needs 4 s of
/// simulated future; an error otherwise).
pub fn synthetic_case(cfg: &SynthConfig, sim: &SceneSim, scene: usize, frame: usize, num_waypoints: usize, with_pdm: bool) -> Result<EvalCase> {
    if sim.index != scene {
        bail!("synthetic_case: the simulation is scene {}, not scene {scene}", sim.index);
    }
    let truth = sim.truth(cfg, frame)?;
    let step = cfg.frames_per_waypoint();
    let prev = match frame.checked_sub(step) {
        Some(p) => Some(sim.truth(cfg, p)?),
        None => None,
    };
    let s = &sim.sim;
    let ego = s.ego[frame].pose;
    let (mut gt, mut mask, mut objects) = (Vec::new(), Vec::new(), Vec::new());
    for k in 1..=num_waypoints {
        match s.ego.get(frame + k * step) {
            Some(later) => {
                let r = ego.relative(&later.pose);
                gt.push([r.x, r.y, r.yaw]);
                mask.push(true);
                objects.push(s.objects[frame + k * step].iter().map(|o| box2(o, &ego)).collect());
            }
            None => {
                gt.push([0.0; 3]);
                mask.push(false);
                objects.push(Vec::new());
            }
        }
    }
    let pdm = if with_pdm {
        Some(synthetic_pdm_scene(cfg, sim, frame).with_context(|| format!("PDM scene of scene {scene} frame {frame}"))?)
    } else {
        None
    };
    Ok(EvalCase {
        token: synthetic_token(cfg, scene, frame),
        scene,
        frame,
        gt,
        mask,
        current_objects: s.objects[frame].iter().map(|o| box2(o, &ego)).collect(),
        objects,
        ego_status: ego_status_13(&truth, prev.as_ref()).to_vec(),
        command: truth.command,
        pdm,
    })
}

/// Cases of scenes `scenes` of the world `cfg`, every `frame_stride` rendered frames from
/// frame `first_frame`, keeping only frames with all `num_waypoints` waypoints simulated (and,
/// with `with_pdm`, the 4 s the PDM scene needs).
pub fn synthetic_cases(
    cfg: &SynthConfig,
    scenes: std::ops::Range<usize>,
    first_frame: usize,
    frame_stride: usize,
    num_waypoints: usize,
    with_pdm: bool,
) -> Result<Vec<EvalCase>> {
    if frame_stride == 0 {
        bail!("synthetic_cases: frame_stride must be at least 1");
    }
    let mut out = Vec::new();
    for scene in scenes {
        let sim = SceneSim::new(cfg, scene)?;
        let horizon = num_waypoints.max(if with_pdm { 8 } else { 0 }) * cfg.frames_per_waypoint();
        for frame in (first_frame..cfg.frames_per_scene).step_by(frame_stride) {
            if frame + horizon >= sim.len() {
                break;
            }
            out.push(synthetic_case(cfg, &sim, scene, frame, num_waypoints, with_pdm)?);
        }
    }
    Ok(out)
}

/// Headings of a 2-D trajectory from the direction of travel (the origin precedes the first
/// point; a step shorter than 1 cm keeps the previous heading).
pub fn headings_of(points: &[[f64; 2]]) -> Vec<[f64; 3]> {
    let mut prev = [0.0, 0.0];
    let mut heading = 0.0;
    points
        .iter()
        .map(|p| {
            let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
            if dx.hypot(dy) >= 0.01 {
                heading = wrap_angle(dy.atan2(dx));
            }
            prev = *p;
            [p[0], p[1], heading]
        })
        .collect()
}

/// Checks a case's internal sizes (what [`score`](super::score::score) relies on).
pub fn check_case(c: &EvalCase) -> Result<()> {
    let n = c.gt.len();
    if c.mask.len() != n || c.objects.len() != n {
        bail!("case {}: {} waypoints but {} mask entries and {} future box lists", c.token, n, c.mask.len(), c.objects.len());
    }
    if c.ego_status.len() != EGO_STATUS_13 {
        bail!("case {}: ego_status has {} values, expected {EGO_STATUS_13}", c.token, c.ego_status.len());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> SynthConfig {
        SynthConfig { scenes: 4, frames_per_scene: 24, tail_seconds: 5.0, ..Default::default() }
    }

    #[test]
    fn synthetic_case_matches_the_truth() {
        let c = cfg();
        let sim = SceneSim::new(&c, 1).unwrap();
        let case = synthetic_case(&c, &sim, 1, 6, 8, false).unwrap();
        let t = sim.truth(&c, 6).unwrap();
        assert_eq!(case.gt.len(), 8);
        for k in 0..8 {
            assert!(case.mask[k]);
            for i in 0..3 {
                assert!((case.gt[k][i] - t.waypoints[k][i]).abs() < 1e-9);
            }
        }
        assert_eq!(case.command, t.command);
        assert_eq!(case.current_objects.len(), t.objects.len());
        let b = &case.current_objects[0];
        assert!((b.x - t.objects[0].ego[0]).abs() < 1e-9 && (b.yaw - t.objects[0].ego[6]).abs() < 1e-9);
        check_case(&case).unwrap();
        // a keyframe of the nuScenes export carries its sample token
        assert_eq!(case.token, nuscenes_export::token(c.seed, "sample 1 1"));
        assert!(synthetic_case(&c, &sim, 1, 7, 8, false).unwrap().token.starts_with("synth-"));
        assert!(synthetic_case(&c, &sim, 2, 6, 8, false).is_err(), "scene index must match the simulation");
        // past the end of the simulation, waypoints are masked; the PDM scene refuses
        let late = synthetic_case(&c, &sim, 1, sim.len() - 7, 8, false).unwrap();
        assert!(late.mask[0] && !late.mask[1] && late.objects[1].is_empty());
        let err = synthetic_case(&c, &sim, 1, sim.len() - 7, 8, true).unwrap_err();
        assert!(format!("{err:#}").contains("4 s"), "{err:#}");
    }

    #[test]
    fn headings_follow_the_direction_of_travel() {
        let h = headings_of(&[[1.0, 0.0], [1.0, 1.0], [1.0, 1.0]]);
        assert_eq!(h[0][2], 0.0);
        assert!((h[1][2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(h[2][2], h[1][2], "standing still keeps the heading");
    }
}
