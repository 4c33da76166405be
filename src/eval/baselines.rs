//! The two baselines every planning report compares against (docs/METRICS.md §2 lists NAVSIM's
//! numbers for both): constant velocity and the ego-status MLP. Both read only
//! [`EvalCase::ego_status`], so they run on any source.
//!
//! - [`constant_velocity`]: the current velocity (vx, vy) and yaw rate held for the whole
//!   horizon (a constant turn rate and velocity model); with `use_yaw_rate = false` it is
//!   NAVSIM's straight-ahead baseline at the current speed.
//! - [`EgoMlp`]: 13 → 256 SiLU → 256 SiLU → W·2 (or W·3 with headings), fitted full batch by
//!   Adam on the masked L1 between its outputs and the ground truth. Inputs are standardised
//!   with the training set's statistics (the raw features span 0.01 … 10). The weights are
//!   drawn from a ChaCha stream of the seed rather than from libtorch's global generator, so
//!   the fit is deterministic even while other threads use libtorch.

use super::cases::EvalCase;
use crate::data::ego::EGO_STATUS_13;
use anyhow::{bail, Result};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// Waypoint spacing (s).
const WAYPOINT_DT: f64 = 0.5;
/// Integration steps per waypoint of the constant-turn-rate model.
const SUBSTEPS: usize = 20;

/// Constant-velocity trajectory of `case`: as many waypoints as its ground truth, each with
/// the heading the turn rate gives (0 without it).
pub fn constant_velocity(case: &EvalCase, use_yaw_rate: bool) -> Vec<[f64; 3]> {
    let s = &case.ego_status;
    let (vx, vy) = (s[0] as f64, s[1] as f64);
    let w = if use_yaw_rate { s[4] as f64 } else { 0.0 };
    let (speed, slip) = if use_yaw_rate { (vx.hypot(vy), vy.atan2(vx)) } else { (vx.hypot(vy), 0.0) };
    let dt = WAYPOINT_DT / SUBSTEPS as f64;
    let (mut x, mut y, mut t) = (0.0, 0.0, 0.0);
    (0..case.gt.len())
        .map(|_| {
            for _ in 0..SUBSTEPS {
                // midpoint rule: exact for constant turn rate to second order in dt
                let dir = w * (t + 0.5 * dt) + slip;
                x += speed * dir.cos() * dt;
                y += speed * dir.sin() * dt;
                t += dt;
            }
            [x, y, w * t]
        })
        .collect()
}

/// How the ego-status MLP is built and fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EgoMlpConfig {
    /// Width of both hidden layers.
    pub hidden: i64,
    /// Full-batch Adam steps.
    pub steps: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Seed of the weight initialisation.
    pub seed: u64,
    /// Also predict each waypoint's heading (W·3 outputs instead of W·2).
    pub with_heading: bool,
}

impl Default for EgoMlpConfig {
    fn default() -> Self {
        Self { hidden: 256, steps: 300, lr: 3e-3, seed: 0, with_heading: true }
    }
}

/// A fitted ego-status MLP.
pub struct EgoMlp {
    /// Owns the weights (kept alive for `net`).
    _vs: nn::VarStore,
    net: nn::Sequential,
    mean: Tensor,
    std: Tensor,
    waypoints: usize,
    with_heading: bool,
    /// Training loss (masked L1, metres) after the last step.
    pub final_loss: f64,
}

/// Ego statuses of `cases` as a [N, 13] float tensor.
fn features(cases: &[EvalCase]) -> Result<Tensor> {
    let mut flat = Vec::with_capacity(cases.len() * EGO_STATUS_13);
    for c in cases {
        if c.ego_status.len() != EGO_STATUS_13 {
            bail!("ego MLP: case {} has {} ego-status values, expected {EGO_STATUS_13}", c.token, c.ego_status.len());
        }
        flat.extend_from_slice(&c.ego_status);
    }
    Ok(Tensor::from_slice(&flat).view([cases.len() as i64, EGO_STATUS_13 as i64]))
}

/// Overwrites every weight with a uniform(±1/√fan_in) draw from a seeded ChaCha stream (the
/// PyTorch default range for linear layers).
fn seeded_init(vs: &nn::VarStore, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    tch::no_grad(|| {
        for (name, mut t) in vars {
            let size = t.size();
            // weights are [out, in]; a bias takes the fan-in of its layer's weight
            let fan_in = if size.len() == 2 { size[1] } else { vs.variables()[&name.replace("bias", "weight")].size()[1] };
            let bound = 1.0 / (fan_in as f64).sqrt();
            let vals: Vec<f32> = (0..t.numel()).map(|_| rng.gen_range(-bound..bound) as f32).collect();
            t.copy_(&Tensor::from_slice(&vals).view(size.as_slice()));
        }
    });
}

impl EgoMlp {
    /// Fits the MLP on `train` (all with the same number of waypoints), on the CPU.
    pub fn fit(train: &[EvalCase], cfg: &EgoMlpConfig) -> Result<EgoMlp> {
        let Some(first) = train.first() else { bail!("ego MLP: no training cases") };
        let w = first.gt.len();
        if let Some(c) = train.iter().find(|c| c.gt.len() != w || c.mask.len() != w) {
            bail!("ego MLP: case {} has {} waypoints, the first case {w}", c.token, c.gt.len());
        }
        if cfg.hidden <= 0 || cfg.steps == 0 || cfg.lr <= 0.0 {
            bail!("ego MLP: hidden, steps and lr must be positive, got {cfg:?}");
        }
        let dims = if cfg.with_heading { 3 } else { 2 };
        let x = features(train)?;
        let mean = x.mean_dim(0i64, true, Kind::Float);
        let std = x.std_dim(0i64, false, true).clamp_min(1e-3);
        let x = (&x - &mean) / &std;
        let target: Vec<f32> = train.iter().flat_map(|c| c.gt.iter().flat_map(|g| g[..dims].iter().map(|&v| v as f32))).collect();
        let mask: Vec<f32> =
            train.iter().flat_map(|c| c.mask.iter().flat_map(|&m| std::iter::repeat_n(if m { 1.0f32 } else { 0.0 }, dims))).collect();
        let n = train.len() as i64;
        let out = (w * dims) as i64;
        let target = Tensor::from_slice(&target).view([n, out]);
        let mask = Tensor::from_slice(&mask).view([n, out]);
        let valid = mask.sum(Kind::Float).clamp_min(1.0);

        let vs = nn::VarStore::new(Device::Cpu);
        let root = vs.root();
        let h = cfg.hidden;
        let net = nn::seq()
            .add(nn::linear(&root / "fc1", EGO_STATUS_13 as i64, h, Default::default()))
            .add_fn(|t| t.silu())
            .add(nn::linear(&root / "fc2", h, h, Default::default()))
            .add_fn(|t| t.silu())
            .add(nn::linear(&root / "out", h, out, Default::default()));
        seeded_init(&vs, cfg.seed);
        let mut opt = nn::Adam::default().build(&vs, cfg.lr)?;
        let mut final_loss = f64::NAN;
        for _ in 0..cfg.steps {
            let loss = ((net.forward(&x) - &target).abs() * &mask).sum(Kind::Float) / &valid;
            opt.backward_step(&loss);
            final_loss = loss.double_value(&[]);
        }
        Ok(EgoMlp { _vs: vs, net, mean, std, waypoints: w, with_heading: cfg.with_heading, final_loss })
    }

    /// Predicted trajectories of `cases` (heading 0 when fitted without headings).
    pub fn predict(&self, cases: &[EvalCase]) -> Result<Vec<Vec<[f64; 3]>>> {
        if let Some(c) = cases.iter().find(|c| c.gt.len() != self.waypoints) {
            bail!("ego MLP: case {} has {} waypoints, the MLP predicts {}", c.token, c.gt.len(), self.waypoints);
        }
        if cases.is_empty() {
            return Ok(Vec::new());
        }
        let x = (features(cases)? - &self.mean) / &self.std;
        let y = tch::no_grad(|| self.net.forward(&x)).to_kind(Kind::Double);
        let flat: Vec<f64> = Vec::<f64>::try_from(y.flatten(0, -1))?;
        let dims = if self.with_heading { 3 } else { 2 };
        Ok(flat
            .chunks(self.waypoints * dims)
            .map(|row| row.chunks(dims).map(|p| [p[0], p[1], if dims == 3 { p[2] } else { 0.0 }]).collect())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::cases::synthetic_cases;
    use crate::eval::score::{score, EvalConfig};
    use crate::world::SynthConfig;

    #[test]
    fn constant_velocity_is_exact_on_a_circle() {
        let mut c = EvalCase {
            token: "t".into(),
            scene: 0,
            frame: 0,
            gt: vec![[0.0; 3]; 6],
            mask: vec![true; 6],
            objects: vec![Vec::new(); 6],
            current_objects: Vec::new(),
            ego_status: vec![0.0; 13],
            command: 2,
            pdm: None,
        };
        c.ego_status[0] = 10.0;
        c.ego_status[4] = 0.2;
        let t = constant_velocity(&c, true);
        let w = c.ego_status[4] as f64;
        let (r, phi): (f64, f64) = (10.0 / w, w * 3.0);
        assert!((t[5][0] - r * phi.sin()).abs() < 1e-3 && (t[5][1] - r * (1.0 - phi.cos())).abs() < 1e-3, "{:?}", t[5]);
        assert!((t[5][2] - phi).abs() < 1e-12);
        let straight = constant_velocity(&c, false);
        assert!((straight[5][0] - 30.0).abs() < 1e-9 && straight[5][1] == 0.0);
    }

    #[test]
    fn constant_velocity_tracks_a_steady_synthetic_drive() {
        // Straight, constant-speed driving (no junctions, lane changes, traffic or events), so
        // the future is the present extrapolated: CV must be accurate to a few centimetres.
        let cfg = SynthConfig {
            scenes: 1,
            frames_per_scene: 13,
            intersection_prob: 0.0,
            vehicle_density: 0.0,
            crossing_prob: 0.0,
            static_density: 0.0,
            ego_lane_change_rate: 0.0,
            cut_in_prob: 0.0,
            hard_brake_prob: 0.0,
            ego_speed_min: 8.0,
            ego_speed_max: 8.0,
            ..Default::default()
        };
        // map generation still draws arcs: find a case on a straight piece
        let mut found = false;
        for scene in 0..10 {
            let cases = synthetic_cases(&cfg, scene..scene + 1, 12, 12, 6, false).unwrap();
            let c = &cases[0];
            if c.gt.iter().any(|w| w[1].abs() > 0.05) || (c.ego_status[5] - 8.0).abs() > 0.05 {
                continue;
            }
            let pred = constant_velocity(c, true);
            let s = score(std::slice::from_ref(c), &[pred], &EvalConfig::default()).unwrap();
            let avg = s.l2_m.default.avg.unwrap();
            assert!(avg < 0.05, "scene {scene}: CV L2 {avg} m on a straight steady drive");
            // and it is a real test: a slightly wrong speed is far worse
            let mut slow = c.clone();
            slow.ego_status[0] *= 0.9;
            let s = score(std::slice::from_ref(c), &[constant_velocity(&slow, true)], &EvalConfig::default()).unwrap();
            assert!(s.l2_m.default.avg.unwrap() > 0.5);
            found = true;
            break;
        }
        assert!(found, "no straight steady case in 10 scenes");
    }

    #[test]
    fn ego_mlp_beats_a_zero_predictor_on_held_out_cases_and_is_deterministic() {
        let cfg = SynthConfig { scenes: 24, frames_per_scene: 36, ..Default::default() };
        let train = synthetic_cases(&cfg, 0..20, 0, 3, 6, false).unwrap();
        let test = synthetic_cases(&cfg, 20..24, 0, 3, 6, false).unwrap();
        assert!(train.len() >= 200 && test.len() >= 40, "{} / {} cases", train.len(), test.len());
        let mcfg = EgoMlpConfig { hidden: 64, steps: 150, ..Default::default() };
        let mlp = EgoMlp::fit(&train, &mcfg).unwrap();
        let pred = mlp.predict(&test).unwrap();
        let e = EvalConfig::default();
        let l2 = |p: &[Vec<[f64; 3]>]| score(&test, p, &e).unwrap().l2_m.default.avg.unwrap();
        let zeros: Vec<Vec<[f64; 3]>> = test.iter().map(|c| vec![[0.0; 3]; c.gt.len()]).collect();
        // the best input-blind predictor: the training set's mean trajectory
        let mut mean = vec![[0.0; 3]; 6];
        for c in &train {
            for (m, g) in mean.iter_mut().zip(&c.gt) {
                for i in 0..3 {
                    m[i] += g[i] / train.len() as f64;
                }
            }
        }
        let means = vec![mean; test.len()];
        let (mlp_l2, zero_l2, mean_l2) = (l2(&pred), l2(&zeros), l2(&means));
        assert!(mlp_l2 < 0.25 * zero_l2 && mlp_l2 < mean_l2, "MLP {mlp_l2} m vs zero {zero_l2} m, mean {mean_l2} m");
        let again = EgoMlp::fit(&train, &mcfg).unwrap().predict(&test).unwrap();
        assert_eq!(pred, again, "same seed, same fit");
        let other = EgoMlp::fit(&train, &EgoMlpConfig { seed: 1, ..mcfg }).unwrap().predict(&test).unwrap();
        assert_ne!(pred, other);
        assert!(EgoMlp::fit(&[], &EgoMlpConfig::default()).is_err());
    }
}
