//! Scoring one method's predictions on a set of [`EvalCase`]s: L2 and collision at 1/2/3 s under
//! both published protocols (docs/METRICS.md §1) and, where every case carries a PDM scene and the
//! predictions are NAVSIM's 8 poses, the PDM score with all its sub-scores (docs/METRICS.md §2).
//!
//! Both protocols are always computed, because papers disagree on them and a reader must be
//! able to compare with either; `--protocol` only picks the headline.
//! - L2 default = ST-P3/VAD (mean of L2_1 … L2_2T), UniAD = L2_2T.
//! - Collision default = ST-P3/VAD (mean over steps 1..2T, vehicles and pedestrians, 0.5 m
//!   cells, un-rotated ego box); UniAD = the rate at step 2T with vehicles only, same grid.

use super::cases::{check_case, EvalCase};
use crate::metrics::pdms::{mean_scores, pdm_score, PdmConfig};
use crate::metrics::planning::{collision, l2, CollisionAggregation, CollisionConfig, L2Protocol, PlanningSample};
use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Waypoints the nuScenes horizons need (3 s at 0.5 s).
const L2_WAYPOINTS: usize = 6;
/// Poses of a NAVSIM trajectory (4 s at 0.5 s).
const PDM_WAYPOINTS: usize = 8;

/// What [`score`] computes and how.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Collision settings of the default (ST-P3/VAD) protocol.
    pub collision: CollisionConfig,
    /// Collision settings of the UniAD protocol.
    pub collision_uniad: CollisionConfig,
    /// Keep only cases with every waypoint present (VAD's 5119 of 6019 validation samples);
    /// otherwise masked waypoints are skipped.
    pub require_full: bool,
    /// PDM score constants (NAVSIM v1.1 defaults).
    pub pdm: PdmConfig,
}

impl Default for EvalConfig {
    fn default() -> Self {
        let collision = CollisionConfig::default();
        let collision_uniad =
            CollisionConfig { aggregation: CollisionAggregation::Last, classes: vec!["vehicle".into()], ..collision.clone() };
        Self { collision, collision_uniad, require_full: false, pdm: PdmConfig::default() }
    }
}

/// A metric at 1/2/3 s and the average of the three; `None` where no case had a valid waypoint
/// (serialised as `null`, since JSON has no NaN).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Horizons {
    #[serde(rename = "1s")]
    pub s1: Option<f64>,
    #[serde(rename = "2s")]
    pub s2: Option<f64>,
    #[serde(rename = "3s")]
    pub s3: Option<f64>,
    pub avg: Option<f64>,
}

impl Horizons {
    fn from_array(v: [f64; 4]) -> Self {
        let f = |x: f64| x.is_finite().then_some(x);
        Horizons { s1: f(v[0]), s2: f(v[1]), s3: f(v[2]), avg: f(v[3]) }
    }

    /// The four values in column order (1 s, 2 s, 3 s, avg).
    pub fn values(&self) -> [Option<f64>; 4] {
        [self.s1, self.s2, self.s3, self.avg]
    }
}

/// A metric under the default (ST-P3/VAD) and the UniAD protocol.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ProtocolPair {
    pub default: Horizons,
    pub uniad: Horizons,
}

impl ProtocolPair {
    /// The protocol named `name` (`default`, `stp3`, `vad` or `uniad`).
    pub fn pick(&self, name: &str) -> Result<&Horizons> {
        match name {
            "default" | "stp3" | "vad" => Ok(&self.default),
            "uniad" => Ok(&self.uniad),
            other => bail!("unknown protocol `{other}` (expected default or uniad)"),
        }
    }
}

/// Mean PDM sub-scores over the scored scenes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PdmsScores {
    /// Mean of the per-scene PDMS (in [0, 1]).
    pub score: f64,
    pub nc: f64,
    pub dac: f64,
    pub ep: f64,
    pub ttc: f64,
    pub comfort: f64,
    /// Scenes averaged.
    pub scenes: usize,
}

/// One method's scores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodScores {
    /// Method name (the report's row label).
    pub method: String,
    /// Cases scored (after `require_full`).
    pub samples: usize,
    /// Of those, cases with every waypoint present.
    pub full_samples: usize,
    /// L2 in metres.
    pub l2_m: ProtocolPair,
    /// Collision rate in %.
    pub collision_pct: ProtocolPair,
    /// PDM score, when every case has a PDM scene and every prediction 8 poses.
    pub pdms: Option<PdmsScores>,
}

impl MethodScores {
    /// Sets the method name.
    pub fn named(mut self, name: impl Into<String>) -> Self {
        self.method = name.into();
        self
    }
}

/// Scores `predictions` (one trajectory of (x, y, heading) per case, in that case's ego frame,
/// as many waypoints as its ground truth) on `cases`. The method name is left empty; set it
/// with [`MethodScores::named`].
pub fn score(cases: &[EvalCase], predictions: &[Vec<[f64; 3]>], cfg: &EvalConfig) -> Result<MethodScores> {
    if predictions.len() != cases.len() {
        bail!("score: {} predictions for {} cases (expected exactly one per case)", predictions.len(), cases.len());
    }
    if cases.is_empty() {
        bail!("score: no cases to score");
    }
    for (i, (c, p)) in cases.iter().zip(predictions).enumerate() {
        check_case(c)?;
        if p.len() != c.gt.len() {
            bail!(
                "score: prediction {i} (sample {}) has {} waypoints, expected {} (one per 0.5 s waypoint of the ground truth)",
                c.token,
                p.len(),
                c.gt.len()
            );
        }
        if c.gt.len() < L2_WAYPOINTS {
            bail!("score: sample {} has {} waypoints; L2 and collision at 1/2/3 s need at least {L2_WAYPOINTS}", c.token, c.gt.len());
        }
        if let Some(k) = p.iter().position(|w| !w.iter().all(|v| v.is_finite())) {
            bail!("score: prediction {i} (sample {}) waypoint {} is not finite: {:?}", c.token, k + 1, p[k]);
        }
    }
    let kept: Vec<usize> = (0..cases.len()).filter(|&i| !cfg.require_full || cases[i].is_full()).collect();
    if kept.is_empty() {
        bail!("score: require_full is set and none of the {} cases has every waypoint", cases.len());
    }
    let xy = |t: &[[f64; 3]]| t.iter().map(|w| [w[0], w[1]]).collect::<Vec<_>>();
    let samples: Vec<PlanningSample> = kept
        .iter()
        .map(|&i| PlanningSample {
            pred: xy(&predictions[i]),
            gt: xy(&cases[i].gt),
            mask: cases[i].mask.clone(),
            objects: cases[i].objects.clone(),
        })
        .collect();
    let pair = |f: &dyn Fn(bool) -> [f64; 4]| ProtocolPair { default: Horizons::from_array(f(false)), uniad: Horizons::from_array(f(true)) };
    let l2_m = pair(&|uniad| l2(&samples, if uniad { L2Protocol::Uniad } else { L2Protocol::Stp3 }, false));
    let collision_pct = pair(&|uniad| collision(&samples, if uniad { &cfg.collision_uniad } else { &cfg.collision }));
    let with_pdm = kept.iter().all(|&i| cases[i].pdm.is_some() && predictions[i].len() == PDM_WAYPOINTS);
    let pdms = if with_pdm {
        let results = kept
            .par_iter()
            .map(|&i| {
                let scene = cases[i].pdm.as_ref().expect("checked above");
                pdm_score(scene, &predictions[i], &cfg.pdm).with_context(|| format!("PDM score of sample {}", cases[i].token))
            })
            .collect::<Result<Vec<_>>>()?;
        let m = mean_scores(&results)?;
        Some(PdmsScores { score: m.score, nc: m.nc, dac: m.dac, ep: m.ep, ttc: m.ttc, comfort: m.comfort, scenes: results.len() })
    } else {
        None
    };
    Ok(MethodScores {
        method: String::new(),
        samples: kept.len(),
        full_samples: kept.iter().filter(|&&i| cases[i].is_full()).count(),
        l2_m,
        collision_pct,
        pdms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::planning::Box2;

    fn case(n: usize) -> EvalCase {
        EvalCase {
            token: "tok".into(),
            scene: 0,
            frame: 0,
            gt: (1..=n).map(|k| [5.0 * k as f64, 0.0, 0.0]).collect(),
            mask: vec![true; n],
            objects: vec![Vec::new(); n],
            current_objects: Vec::new(),
            ego_status: vec![0.0; 13],
            command: 2,
            pdm: None,
        }
    }

    #[test]
    fn mismatched_counts_are_named_errors() {
        let cases = vec![case(6), case(6)];
        let err = score(&cases, &[cases[0].gt.clone()], &EvalConfig::default()).unwrap_err().to_string();
        assert!(err.contains("1 predictions for 2 cases"), "{err}");
        let short = vec![cases[0].gt.clone(), cases[1].gt[..4].to_vec()];
        let err = score(&cases, &short, &EvalConfig::default()).unwrap_err().to_string();
        assert!(err.contains("4 waypoints, expected 6") && err.contains("prediction 1"), "{err}");
        let mut nan = cases[0].gt.clone();
        nan[2][1] = f64::NAN;
        let err = score(&cases, &[cases[0].gt.clone(), nan], &EvalConfig::default()).unwrap_err().to_string();
        assert!(err.contains("waypoint 3 is not finite"), "{err}");
        let err = score(&[case(4)], &[case(4).gt], &EvalConfig::default()).unwrap_err().to_string();
        assert!(err.contains("at least 6"), "{err}");
    }

    #[test]
    fn both_protocols_by_hand() {
        // 1 m lateral error at every waypoint, 3 m at waypoint 6; a car sits on waypoint 6.
        let mut c = case(6);
        c.objects[5] = vec![Box2 { x: 30.0, y: 3.0, length: 4.0, width: 2.0, yaw: 0.0, class: "vehicle.car".into() }];
        let mut pred = c.gt.clone();
        for w in pred.iter_mut() {
            w[1] = 1.0;
        }
        pred[5][1] = 3.0;
        let s = score(&[c], &[pred], &EvalConfig::default()).unwrap().named("m");
        assert_eq!(s.method, "m");
        assert!((s.l2_m.default.s3.unwrap() - 8.0 / 6.0).abs() < 1e-12);
        assert!((s.l2_m.uniad.s3.unwrap() - 3.0).abs() < 1e-12);
        assert!((s.collision_pct.default.s3.unwrap() - 100.0 / 6.0).abs() < 1e-9);
        assert_eq!(s.collision_pct.uniad.s3, Some(100.0));
        assert_eq!(s.collision_pct.uniad.s2, Some(0.0));
        assert!(s.pdms.is_none());
        assert_eq!((s.samples, s.full_samples), (1, 1));
        let json = serde_json::to_value(&s).unwrap();
        assert!(json["l2_m"]["default"]["1s"].is_number() && json["pdms"].is_null());
        assert!(s.l2_m.pick("uniad").is_ok() && s.l2_m.pick("omni").is_err());
    }

    #[test]
    fn require_full_drops_masked_cases() {
        let mut masked = case(6);
        masked.mask[5] = false;
        let cfg = EvalConfig { require_full: true, ..Default::default() };
        let s = score(&[case(6), masked.clone()], &[case(6).gt, masked.gt.clone()], &cfg).unwrap();
        assert_eq!(s.samples, 1);
        assert!(score(&[masked.clone()], &[masked.gt], &cfg).is_err());
    }
}
