//! nuScenes open-loop planning metrics (docs/METRICS.md §1): L2 and box collision, with every
//! protocol switch, all named in the report.
//!
//! Frame: the ego frame of the sample, x forward, y left, metres; waypoints at 0.5 s, so the
//! horizons 1/2/3 s are waypoints 2/4/6.

use serde::{Deserialize, Serialize};

/// How L2@T is aggregated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum L2Protocol {
    /// ST-P3 / VAD (default): mean of L2_1 … L2_2T.
    Stp3,
    /// UniAD: L2_2T.
    Uniad,
}

/// How per-step collisions are aggregated over a horizon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CollisionAggregation {
    /// ST-P3 / VAD (default): mean over steps 1..2T of the per-step rate.
    Mean,
    /// UniAD: the rate at step 2T.
    Last,
    /// OmniDrive: any collision up to 2T.
    Max,
}

/// Collision-check settings (defaults: ST-P3/VAD).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollisionConfig {
    /// BEV cell size in metres (0.5 default; OmniDrive/PWM use 0.1).
    pub cell: f64,
    /// Half extent of the BEV grid in metres (the grid spans [−extent, extent]²).
    pub extent: f64,
    pub ego_length: f64,
    pub ego_width: f64,
    /// The ego box centre lies this far ahead of the trajectory point.
    pub ego_offset: f64,
    /// Rotate the ego box by the heading of each step (OmniDrive/PWM) instead of translating it.
    pub rotate: bool,
    pub aggregation: CollisionAggregation,
    /// Object classes that occupy (name prefixes; empty = all classes, as PWM).
    pub classes: Vec<String>,
}

impl Default for CollisionConfig {
    fn default() -> Self {
        Self {
            cell: 0.5,
            extent: 50.0,
            ego_length: 4.084,
            ego_width: 1.85,
            ego_offset: 0.5,
            rotate: false,
            aggregation: CollisionAggregation::Mean,
            classes: vec!["vehicle".into(), "human.pedestrian".into()],
        }
    }
}

/// An oriented box in the ego frame of the sample at one future step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Box2 {
    pub x: f64,
    pub y: f64,
    pub length: f64,
    pub width: f64,
    pub yaw: f64,
    pub class: String,
}

impl Box2 {
    fn contains(&self, px: f64, py: f64) -> bool {
        let (dx, dy) = (px - self.x, py - self.y);
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
        lx.abs() <= self.length / 2.0 && ly.abs() <= self.width / 2.0
    }
}

/// One evaluated sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanningSample {
    pub pred: Vec<[f64; 2]>,
    pub gt: Vec<[f64; 2]>,
    /// Valid ground-truth waypoints (missing at the end of a scene).
    pub mask: Vec<bool>,
    /// Other objects' boxes at each future step (index k-1 for waypoint k).
    pub objects: Vec<Vec<Box2>>,
}

/// L2 at 1/2/3 s and their average.
pub fn l2(samples: &[PlanningSample], protocol: L2Protocol, require_full: bool) -> [f64; 4] {
    let mut out = [0.0; 4];
    for (h, t) in [1usize, 2, 3].iter().enumerate() {
        let last = 2 * t;
        let (mut sum, mut n) = (0.0, 0usize);
        for s in samples {
            if require_full && !s.mask.iter().take(6).all(|&m| m) {
                continue;
            }
            let ks: Vec<usize> = match protocol {
                L2Protocol::Stp3 => (0..last).collect(),
                L2Protocol::Uniad => vec![last - 1],
            };
            for k in ks {
                if k < s.mask.len() && s.mask[k] {
                    sum += ((s.pred[k][0] - s.gt[k][0]).powi(2) + (s.pred[k][1] - s.gt[k][1]).powi(2)).sqrt();
                    n += 1;
                }
            }
        }
        out[h] = if n > 0 { sum / n as f64 } else { f64::NAN };
    }
    out[3] = (out[0] + out[1] + out[2]) / 3.0;
    out
}

/// Heading of step k from the displacement since the previous point (the origin before k = 0).
fn heading(traj: &[[f64; 2]], k: usize) -> f64 {
    let prev = if k == 0 { [0.0, 0.0] } else { traj[k - 1] };
    let (dx, dy) = (traj[k][0] - prev[0], traj[k][1] - prev[1]);
    if dx.abs() + dy.abs() < 1e-6 {
        if k > 0 { heading(traj, k - 1) } else { 0.0 }
    } else {
        dy.atan2(dx)
    }
}

/// Whether the ego box at waypoint k of `traj` covers an occupied BEV cell.
pub fn collides(traj: &[[f64; 2]], k: usize, objects: &[Box2], cfg: &CollisionConfig) -> bool {
    let yaw = if cfg.rotate { heading(traj, k) } else { 0.0 };
    let (c, s) = (yaw.cos(), yaw.sin());
    let ego = Box2 {
        x: traj[k][0] + cfg.ego_offset * c,
        y: traj[k][1] + cfg.ego_offset * s,
        length: cfg.ego_length,
        width: cfg.ego_width,
        yaw,
        class: "ego".into(),
    };
    let occupying: Vec<&Box2> = objects.iter().filter(|b| cfg.classes.is_empty() || cfg.classes.iter().any(|p| b.class.starts_with(p.as_str()))).collect();
    if occupying.is_empty() {
        return false;
    }
    // Cells are tested at their centres, as a rasterised occupancy grid would be.
    let r = 0.5 * (cfg.ego_length.hypot(cfg.ego_width)) + cfg.cell;
    let to_cell = |v: f64| ((v + cfg.extent) / cfg.cell).floor() as i64;
    let n = (2.0 * cfg.extent / cfg.cell).round() as i64;
    for i in to_cell(ego.x - r).max(0)..=to_cell(ego.x + r).min(n - 1) {
        for j in to_cell(ego.y - r).max(0)..=to_cell(ego.y + r).min(n - 1) {
            let (cx, cy) = (-cfg.extent + (i as f64 + 0.5) * cfg.cell, -cfg.extent + (j as f64 + 0.5) * cfg.cell);
            if ego.contains(cx, cy) && occupying.iter().any(|b| b.contains(cx, cy)) {
                return true;
            }
        }
    }
    false
}

/// Collision rate (in %) at 1/2/3 s and the average. Steps where the ground truth itself collides
/// are excluded from the numerator; the denominator stays the sample count.
pub fn collision(samples: &[PlanningSample], cfg: &CollisionConfig) -> [f64; 4] {
    let n = samples.len().max(1) as f64;
    // per_step[k] = number of samples whose prediction collides at step k (GT-clean steps only).
    let mut hits = vec![vec![false; 6]; samples.len()];
    for (si, s) in samples.iter().enumerate() {
        for k in 0..6.min(s.pred.len()).min(s.objects.len()) {
            if k < s.mask.len() && !s.mask[k] {
                continue;
            }
            let gt_hits = k < s.gt.len() && collides(&s.gt, k, &s.objects[k], cfg);
            hits[si][k] = !gt_hits && collides(&s.pred, k, &s.objects[k], cfg);
        }
    }
    let rate = |k: usize| hits.iter().filter(|h| h[k]).count() as f64 / n;
    let mut out = [0.0; 4];
    for (h, t) in [1usize, 2, 3].iter().enumerate() {
        let last = 2 * t;
        out[h] = 100.0
            * match cfg.aggregation {
                CollisionAggregation::Mean => (0..last).map(rate).sum::<f64>() / last as f64,
                CollisionAggregation::Last => rate(last - 1),
                CollisionAggregation::Max => hits.iter().filter(|h| h[..last].iter().any(|&x| x)).count() as f64 / n,
            };
    }
    out[3] = (out[0] + out[1] + out[2]) / 3.0;
    out
}

/// Navigation command from the last future waypoint's lateral offset (y left): ≥ 2 m to the
/// right → right, ≥ 2 m to the left → left, else straight. PWM encoding 0 left / 1 right /
/// 2 straight.
pub fn command_from_waypoint(last: [f64; 2]) -> usize {
    let right_offset = -last[1];
    if right_offset >= 2.0 {
        1
    } else if right_offset <= -2.0 {
        0
    } else {
        2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(speed: f64) -> Vec<[f64; 2]> {
        (1..=6).map(|k| [speed * 0.5 * k as f64, 0.0]).collect()
    }

    fn sample(pred: Vec<[f64; 2]>, gt: Vec<[f64; 2]>, objects: Vec<Vec<Box2>>) -> PlanningSample {
        PlanningSample { pred, gt, mask: vec![true; 6], objects }
    }

    fn car(x: f64, y: f64) -> Box2 {
        Box2 { x, y, length: 4.0, width: 2.0, yaw: 0.0, class: "vehicle.car".into() }
    }

    #[test]
    fn l2_protocols_by_hand() {
        // Prediction off by 1 m laterally at every waypoint, 2 m at the last.
        let mut pred = straight(10.0);
        for p in pred.iter_mut() {
            p[1] = 1.0;
        }
        pred[5][1] = 2.0;
        let s = vec![sample(pred, straight(10.0), vec![vec![]; 6])];
        let stp3 = l2(&s, L2Protocol::Stp3, false);
        assert!((stp3[0] - 1.0).abs() < 1e-12 && (stp3[2] - 7.0 / 6.0).abs() < 1e-12);
        let uniad = l2(&s, L2Protocol::Uniad, false);
        assert!((uniad[2] - 2.0).abs() < 1e-12 && (uniad[1] - 1.0).abs() < 1e-12);
        assert!((stp3[3] - (1.0 + 1.0 + 7.0 / 6.0) / 3.0).abs() < 1e-12);
    }

    #[test]
    fn l2_masks_missing_waypoints() {
        let mut pred = straight(10.0);
        pred[5] = [100.0, 100.0];
        let mut s = sample(pred, straight(10.0), vec![vec![]; 6]);
        s.mask[5] = false;
        assert!(l2(&[s.clone()], L2Protocol::Stp3, false)[2].abs() < 1e-12);
        assert!(l2(&[s], L2Protocol::Stp3, true)[2].is_nan(), "VAD keeps only full samples");
    }

    #[test]
    fn waypoint_inside_a_box_collides_beside_it_does_not() {
        let cfg = CollisionConfig::default();
        let traj = vec![[10.0, 0.0]];
        assert!(collides(&traj, 0, &[car(10.5, 0.0)], &cfg));
        assert!(!collides(&traj, 0, &[car(10.5, 4.0)], &cfg), "a car one lane over");
        assert!(!collides(&traj, 0, &[Box2 { class: "movable_object.barrier".into(), ..car(10.5, 0.0) }], &cfg), "class filtered");
        let all = CollisionConfig { classes: vec![], ..cfg };
        assert!(collides(&traj, 0, &[Box2 { class: "movable_object.barrier".into(), ..car(10.5, 0.0) }], &all));
    }

    #[test]
    fn rotation_switch_matters_for_turning_ego() {
        // Ego heading +90° (driving left); an object 2.2 m to its side along x.
        let traj = vec![[0.0, 5.0]];
        let obj = vec![Box2 { x: 1.9, y: 5.5, length: 0.6, width: 0.6, yaw: 0.0, class: "vehicle.car".into() }];
        let translate = CollisionConfig::default();
        let rotate = CollisionConfig { rotate: true, ..CollisionConfig::default() };
        assert!(collides(&traj, 0, &obj, &translate), "un-rotated 4.084 m box reaches x = 2.5");
        assert!(!collides(&traj, 0, &obj, &rotate), "rotated box is only 0.925 m wide in x");
    }

    #[test]
    fn gt_colliding_steps_are_excluded_and_aggregations_differ() {
        let obj_at = |k: usize| if k == 5 { vec![car(15.0, 0.0)] } else { vec![] };
        let objects: Vec<Vec<Box2>> = (0..6).map(obj_at).collect();
        // Prediction drives into the car at the last step; the ground truth stops short.
        let gt: Vec<[f64; 2]> = (1..=6).map(|k| [k as f64, 0.0]).collect();
        let hit = sample(straight(5.0), gt.clone(), objects.clone());
        let cfg = CollisionConfig::default();
        let mean = collision(&[hit.clone()], &cfg);
        assert!((mean[2] - 100.0 / 6.0).abs() < 1e-9 && mean[0] == 0.0);
        let last = collision(&[hit.clone()], &CollisionConfig { aggregation: CollisionAggregation::Last, ..cfg.clone() });
        assert_eq!(last[2], 100.0);
        // When the ground truth collides at that step too, it does not count.
        let both = sample(straight(5.0), straight(5.0), objects);
        assert_eq!(collision(&[both], &cfg)[2], 0.0);
    }

    #[test]
    fn commands_from_lateral_offset() {
        assert_eq!(command_from_waypoint([20.0, 3.0]), 0);
        assert_eq!(command_from_waypoint([20.0, -2.5]), 1);
        assert_eq!(command_from_waypoint([20.0, 1.0]), 2);
    }
}
