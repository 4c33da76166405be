//! The synthetic driving world, pwm's embedded default data source (docs/DATA.md): a procedural road
//! graph, IDM traffic, a kinematic-bicycle ego, a pinhole front camera with nuScenes CAM_FRONT
//! intrinsics, ground truth for planning, and exporters to a native layout, the nuScenes layout,
//! the OpenDV-YouTube layout and the NAVSIM / OpenScene layout.
//!
//! Entry points: [`SynthConfig`], [`generate_scene`] (one scene in memory), [`write_dataset`]
//! (many scenes on disk, in parallel), [`bench_frames_per_second`].

pub mod agents;
pub mod camera;
pub mod caption;
pub mod config;
pub mod ego;
pub mod geom;
pub mod ground;
pub mod map;
pub mod navsim_export;
pub mod navsim_filter;
pub mod nuscenes_export;
pub mod opendv_export;
pub mod populate;
pub mod pwm_navsim_export;
pub mod pwm_nuscenes_export;
pub mod raster;
pub mod render;
pub mod road;
pub mod scenario;
pub mod scene;
pub mod sim;
pub mod style;
pub mod truth;
pub mod writer;

pub use config::{NuScenesExportConfig, OpenDvExportConfig, Resolution, ScenarioMode, SynthConfig};
pub use scene::{generate_scene, Frame, Scene, SceneSim};
pub use truth::{BoxTruth, FrameTruth, MapTruth, CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT};
pub use writer::{bench_frames_per_second, write_dataset, Format, Summary};
