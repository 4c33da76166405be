//! Planning evaluation: the samples a planner is scored on, the baselines every report compares
//! against, the scoring itself (L2 and collision under both published protocols, the NAVSIM PDM
//! score where a scene carries one), the report (`metrics.json` + Markdown) and BEV plots.
//!
//! Layering (docs/ARCHITECTURE.md): evaluation uses `data`, `world` and `metrics` and never the engine, so a
//! planner's outputs can be scored without a training run (`pwm eval --predictions`), and the
//! fine-tuning schedule can score its own forecasts with the very same code.
//!
//! - [`cases`]: [`EvalCase`] = one sample (ground truth, mask, future boxes, ego status of
//!   [`crate::data::ego`], optional
//!   [`PdmScene`](crate::metrics::pdms::PdmScene)), built from the synthetic world
//!   ([`synthetic_case`]) or from a nuScenes-layout dataroot ([`nuscenes_cases`]);
//! - [`pdm_scene`]: the synthetic world's map and traffic as a PDM scene;
//! - [`baselines`]: constant velocity and the ego-status MLP;
//! - [`score`]: predictions → [`MethodScores`];
//! - [`report`]: [`EvalReport`] → `metrics.json` and `report.md`;
//! - [`bev`]: bird's-eye-view PNGs of a case with its trajectories;
//! - [`navsim_submission`]: the predictions as NAVSIM's official evaluation consumes them.

pub mod baselines;
pub mod bev;
pub mod cases;
pub mod navsim_submission;
pub mod nuscenes;
pub mod pdm_scene;
pub mod real_cases;
pub mod report;
pub mod score;

pub use baselines::{constant_velocity, EgoMlp, EgoMlpConfig};
pub use bev::{render_bev, save_bev, BevConfig, BevTrajectory};
pub use cases::{synthetic_case, synthetic_cases, EvalCase};
pub use nuscenes::{find_nuscenes_version, nuscenes_cases};
pub use pdm_scene::synthetic_pdm_scene;
pub use real_cases::{truth_case, APPROXIMATE_PDMS};
pub use report::EvalReport;
pub use cases::headings_of;
pub use score::{score, EvalConfig, Horizons, MethodScores, PdmsScores, ProtocolPair};
