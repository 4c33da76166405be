//! The file NAVSIM's official evaluation consumes (`run_create_submission_pickle` writes it,
//! `run_pdm_score_from_submission` reads it): a pickle of
//!
//! ```text
//! {"team_name": str, "authors": str, "email": str, "institution": str, "country / region": str,
//!  "predictions": [{scene token: Trajectory}]}
//! ```
//!
//! (one dict in the list: the official scorer refuses several seeds). NAVSIM's `Trajectory` is a
//! dataclass of its own package (`poses`: float32 `(8, 3)` x, y, heading in the current
//! rear-axle frame; `trajectory_sampling`: nuPlan's `TrajectorySampling(time_horizon=4,
//! interval_length=0.5)`); pwm writes no class references, so each trajectory is a plain dict
//! `{"poses": float32 ndarray (N, 3), "trajectory_sampling": {"num_poses", "time_horizon",
//! "interval_length"}}` that any Python loads without NAVSIM installed. docs/data/pwm_release.md
//! gives the three lines that turn it into NAVSIM's dataclasses before scoring.

use crate::io::pickle::{self, NdArray, Value};
use anyhow::{anyhow, bail, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// NAVSIM's pose interval (s).
pub const INTERVAL_S: f64 = 0.5;

/// `--set eval.submission.*`: the team fields of the submission.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SubmissionInfo {
    pub team_name: String,
    pub authors: String,
    pub email: String,
    pub institution: String,
    /// Written under the key `"country / region"`, as NAVSIM names it.
    pub country: String,
}

/// The submission of `(token, poses)` predictions.
pub fn submission(info: &SubmissionInfo, predictions: &[(String, Vec<[f64; 3]>)]) -> Result<Value> {
    let mut by_token = Vec::with_capacity(predictions.len());
    for (token, poses) in predictions {
        if poses.is_empty() {
            bail!("submission: token {token} has no poses");
        }
        let flat: Vec<f64> = poses.iter().flatten().copied().collect();
        let array = NdArray::from_f32(vec![poses.len(), 3], &flat.iter().map(|&v| v as f32).collect::<Vec<_>>()).map_err(|e| anyhow!("submission: token {token}: {e}"))?;
        let sampling = Value::dict([
            ("num_poses", Value::Int(poses.len() as i64)),
            ("time_horizon", Value::Float(poses.len() as f64 * INTERVAL_S)),
            ("interval_length", Value::Float(INTERVAL_S)),
        ]);
        by_token.push((Value::Str(token.clone()), Value::dict([("poses", Value::Array(array)), ("trajectory_sampling", sampling)])));
    }
    let text = |s: &str| Value::Str(s.to_string());
    Ok(Value::dict([
        ("team_name", text(&info.team_name)),
        ("authors", text(&info.authors)),
        ("email", text(&info.email)),
        ("institution", text(&info.institution)),
        ("country / region", text(&info.country)),
        ("predictions", Value::List(vec![Value::Dict(by_token)])),
    ]))
}

/// Writes [`submission`] to `path`.
pub fn write(path: &Path, info: &SubmissionInfo, predictions: &[(String, Vec<[f64; 3]>)]) -> Result<()> {
    pickle::save(path, &submission(info, predictions)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_submission_round_trips_through_the_pickle_reader() {
        let info = SubmissionInfo { team_name: "t".into(), country: "Nowhere".into(), ..Default::default() };
        let poses: Vec<[f64; 3]> = (0..8).map(|k| [k as f64, 0.25 * k as f64, 0.01 * k as f64]).collect();
        let v = pickle::from_bytes(&pickle::to_bytes(&submission(&info, &[("abc".into(), poses.clone())]).unwrap()).unwrap(), "s").unwrap();
        assert_eq!(v.get("country / region").and_then(Value::as_str), Some("Nowhere"));
        let preds = v.get("predictions").and_then(Value::as_seq).unwrap();
        assert_eq!(preds.len(), 1);
        let t = preds[0].get("abc").unwrap();
        let Some(Value::Array(a)) = t.get("poses") else { panic!("poses is not an array: {t:?}") };
        assert_eq!(a.shape, vec![8, 3]);
        let back = a.to_f64().unwrap();
        assert!((back[7 * 3 + 1] - 1.75).abs() < 1e-6);
        assert_eq!(t.get("trajectory_sampling").and_then(|s| s.get("time_horizon")).and_then(Value::as_f64), Some(4.0));
        assert!(submission(&info, &[("x".into(), vec![])]).is_err());
    }
}
