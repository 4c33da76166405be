//! Configuration of the synthetic driving world (the `[data.synth]`-style TOML section): how many
//! scenes, their length and frame rate, render sizes, traffic density and event rates, and the
//! options of the nuScenes / OpenDV exporters. Paper-scale values are the defaults; tests shrink
//! them.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// An image size, height × width in pixels.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct Resolution {
    /// Image height in pixels.
    pub height: u32,
    /// Image width in pixels.
    pub width: u32,
}

/// Options of the nuScenes-layout exporter.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NuScenesExportConfig {
    /// Version folder name, e.g. `v1.0-mini` (the devkit's `version` argument).
    pub version: String,
    /// Keyframe (sample) rate in Hz; nuScenes uses 2. Must divide `fps`.
    pub keyframe_hz: u32,
    /// Resolution of the drivable-area map mask PNG in metres per pixel (devkit default 0.1).
    pub map_resolution_m: f64,
    /// JPEG quality (1–100) of the exported camera frames.
    pub jpeg_quality: u8,
    /// Objects within this distance (metres) of the ego are annotated at a keyframe.
    pub annotation_radius_m: f64,
    /// Write the CAN bus expansion's pose messages (`can_bus/scene-NNNN_pose.json`, 50 Hz).
    pub can_bus: bool,
    /// Scene indices written without a CAN bus file (as the real dataset's scenes without CAN
    /// data), so that readers' fallback to the ego poses is exercised.
    pub can_bus_missing_scenes: Vec<usize>,
}

impl Default for NuScenesExportConfig {
    fn default() -> Self {
        Self {
            version: "v1.0-mini".into(),
            keyframe_hz: 2,
            map_resolution_m: 0.1,
            jpeg_quality: 90,
            annotation_radius_m: 60.0,
            can_bus: true,
            can_bus_missing_scenes: Vec::new(),
        }
    }
}

/// Options of the OpenDV-YouTube-layout exporter.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OpenDvExportConfig {
    /// The "YouTube channel" folder the synthetic videos are filed under.
    pub channel: String,
    /// Every n-th scene goes to the `Val` split (0 = all `Train`).
    pub val_every: usize,
    /// Frames per language annotation (one caption + command per clip of this many frames).
    pub annotation_frames: usize,
    /// JPEG quality (1–100) of the exported frames.
    pub jpeg_quality: u8,
}

impl Default for OpenDvExportConfig {
    fn default() -> Self {
        Self { channel: "pwm_synthetic".into(), val_every: 10, annotation_frames: 40, jpeg_quality: 90 }
    }
}

/// What the scenes of a world are made of.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum ScenarioMode {
    /// Cut-ins and hard brakes at their probabilities, pedestrians wherever crossings are.
    #[default]
    Random,
    /// Every scene carries one forced event the ego must react to (`world::scenario`).
    Anticipation,
}

/// The synthetic driving world. Every scene is a pure function of `(seed, scene index)` and of
/// this config, so scenes can be generated in parallel and regenerated on demand.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SynthConfig {
    /// Number of scenes to generate.
    pub scenes: usize,
    /// Dataset seed; same seed ⇒ byte-identical output.
    pub seed: u64,
    /// Camera frame rate in Hz (10 like NAVSIM/OpenDV or 12 like nuScenes). Must be even so that
    /// the 0.5 s waypoint spacing is a whole number of frames.
    pub fps: u32,
    /// Rendered frames per scene.
    pub frames_per_scene: usize,
    /// Extra simulated (not rendered) seconds after the last frame, so that the native ground
    /// truth has valid future waypoints for every frame. The nuScenes export contains only
    /// rendered frames, so its reader masks futures at the scene end like real nuScenes.
    pub tail_seconds: f64,
    /// Number of future waypoints (0.5 s apart) stored per frame (8 covers NAVSIM's 4 s).
    pub future_waypoints: usize,
    /// Context-frame render size (PWM: 256 × 448).
    pub hi: Resolution,
    /// Dynamic-frame render size (PWM: 128 × 224).
    pub lo: Resolution,
    /// Simulation sub-steps per frame (integration accuracy of IDM and the bicycle model).
    pub substeps: u32,
    /// Vehicles per 100 m of lane at the start of a scene.
    pub vehicle_density: f64,
    /// Fraction of vehicles that are trucks.
    pub truck_fraction: f64,
    /// Probability that a straight road piece carries a mid-block pedestrian crossing (crossings
    /// also sit at every intersection entry with this probability).
    pub crossing_prob: f64,
    /// Mean number of pedestrians per crossing.
    pub pedestrians_per_crossing: f64,
    /// Static objects (cones, barriers, parked cars) per 100 m of road side.
    pub static_density: f64,
    /// Probability that a new road piece is an intersection.
    pub intersection_prob: f64,
    /// Lane changes per agent per second (Poisson rate).
    pub agent_lane_change_rate: f64,
    /// Ego lane changes per second (Poisson rate, where a lane is free).
    pub ego_lane_change_rate: f64,
    /// Probability per scene of a cut-in in front of the ego.
    pub cut_in_prob: f64,
    /// Probability per scene that the vehicle ahead of the ego brakes hard.
    pub hard_brake_prob: f64,
    /// `random` or `anticipation` (a held-out split where each scene forces a lead vehicle's
    /// braking, a cut-in or a crossing pedestrian; the probabilities above are then unused).
    pub scenario: ScenarioMode,
    /// Scene seconds [from, to] in which an anticipation scene's forced event starts: set it
    /// around the planner's current frame, so that the onset is seen and the reaction planned.
    pub event_window_s: [f64; 2],
    /// Lowest ego cruise target (m/s).
    pub ego_speed_min: f64,
    /// Highest ego cruise target (m/s).
    pub ego_speed_max: f64,
    /// Draw roadside buildings (unannotated scenery that gives motion parallax).
    pub scenery: bool,
    /// nuScenes exporter options.
    pub nuscenes: NuScenesExportConfig,
    /// OpenDV exporter options.
    pub opendv: OpenDvExportConfig,
    /// NAVSIM exporter options.
    pub navsim: super::navsim_export::NavsimExportConfig,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            scenes: 20,
            seed: 0,
            fps: 12,
            frames_per_scene: 40,
            tail_seconds: 4.0,
            future_waypoints: 8,
            hi: Resolution { height: 256, width: 448 },
            lo: Resolution { height: 128, width: 224 },
            substeps: 4,
            vehicle_density: 1.5,
            truck_fraction: 0.15,
            crossing_prob: 0.35,
            pedestrians_per_crossing: 2.0,
            static_density: 3.0,
            intersection_prob: 0.3,
            agent_lane_change_rate: 0.03,
            ego_lane_change_rate: 0.05,
            cut_in_prob: 0.4,
            hard_brake_prob: 0.35,
            scenario: ScenarioMode::Random,
            event_window_s: [0.25, 0.75],
            ego_speed_min: 5.0,
            ego_speed_max: 14.0,
            scenery: true,
            nuscenes: NuScenesExportConfig::default(),
            opendv: OpenDvExportConfig::default(),
            navsim: Default::default(),
        }
    }
}

impl SynthConfig {
    /// Checks ranges and cross-field rules; every generator entry point calls it.
    pub fn validate(&self) -> Result<()> {
        if self.fps == 0 || !self.fps.is_multiple_of(2) {
            bail!("synth.fps = {} must be a positive even number (0.5 s must be whole frames)", self.fps);
        }
        if self.frames_per_scene == 0 {
            bail!("synth.frames_per_scene must be at least 1");
        }
        for (name, r) in [("hi", self.hi), ("lo", self.lo)] {
            if r.height < 8 || r.width < 8 || r.height > 4096 || r.width > 4096 {
                bail!("synth.{name} = {}x{} is outside 8..=4096 pixels", r.height, r.width);
            }
        }
        if !(0.0..=60.0).contains(&self.tail_seconds) {
            bail!("synth.tail_seconds = {} must lie in [0, 60]", self.tail_seconds);
        }
        if self.substeps == 0 || self.substeps > 50 {
            bail!("synth.substeps = {} must lie in 1..=50", self.substeps);
        }
        if self.ego_speed_min <= 0.0 || self.ego_speed_max < self.ego_speed_min || self.ego_speed_max > 40.0 {
            bail!(
                "synth.ego_speed_min/max = {}/{} must satisfy 0 < min <= max <= 40",
                self.ego_speed_min,
                self.ego_speed_max
            );
        }
        for (name, p) in [
            ("truck_fraction", self.truck_fraction),
            ("crossing_prob", self.crossing_prob),
            ("intersection_prob", self.intersection_prob),
            ("cut_in_prob", self.cut_in_prob),
            ("hard_brake_prob", self.hard_brake_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                bail!("synth.{name} = {p} must be a probability in [0, 1]");
            }
        }
        for (name, v) in [
            ("vehicle_density", self.vehicle_density),
            ("pedestrians_per_crossing", self.pedestrians_per_crossing),
            ("static_density", self.static_density),
            ("agent_lane_change_rate", self.agent_lane_change_rate),
            ("ego_lane_change_rate", self.ego_lane_change_rate),
        ] {
            if !(0.0..=100.0).contains(&v) {
                bail!("synth.{name} = {v} must lie in [0, 100]");
            }
        }
        // The window only matters to anticipation scenes; random scenes (short test scenes
        // included) never read it.
        let [w0, w1] = self.event_window_s;
        let render_end = self.frames_per_scene as f64 / self.fps as f64;
        if self.scenario == ScenarioMode::Anticipation && !(w0.is_finite() && w1.is_finite() && 0.0 <= w0 && w0 <= w1 && w1 <= render_end) {
            bail!("synth.event_window_s = [{w0}, {w1}]: expected 0 <= from <= to <= the rendered length ({render_end} s)");
        }
        let k = self.nuscenes.keyframe_hz;
        if k == 0 || !self.fps.is_multiple_of(k) {
            bail!("synth.nuscenes.keyframe_hz = {k} must divide synth.fps = {}", self.fps);
        }
        if self.nuscenes.map_resolution_m < 0.1 {
            bail!("synth.nuscenes.map_resolution_m = {} must be >= 0.1 (devkit limit)", self.nuscenes.map_resolution_m);
        }
        for (name, q) in [("nuscenes", self.nuscenes.jpeg_quality), ("opendv", self.opendv.jpeg_quality)] {
            if !(1..=100).contains(&q) {
                bail!("synth.{name}.jpeg_quality = {q} must lie in 1..=100");
            }
        }
        if self.opendv.annotation_frames == 0 {
            bail!("synth.opendv.annotation_frames must be at least 1");
        }
        self.navsim.validate()
    }

    /// Frames between two waypoints (0.5 s).
    pub fn frames_per_waypoint(&self) -> usize {
        (self.fps / 2) as usize
    }

    /// Total simulated frames: rendered frames plus the ground-truth-only tail.
    pub fn simulated_frames(&self) -> usize {
        self.frames_per_scene + (self.tail_seconds * self.fps as f64).ceil() as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip() {
        let c = SynthConfig::default();
        c.validate().unwrap();
        let s = serde_json::to_string(&c).unwrap();
        let back: SynthConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(c, back);
        assert_eq!(c.frames_per_waypoint(), 6);
    }

    #[test]
    fn bad_values_are_named() {
        let c = SynthConfig { fps: 11, ..Default::default() };
        assert!(c.validate().unwrap_err().to_string().contains("synth.fps"));
        let c = SynthConfig { cut_in_prob: 1.5, ..Default::default() };
        assert!(c.validate().unwrap_err().to_string().contains("cut_in_prob"));
        let r: Result<SynthConfig, _> = serde_json::from_str(r#"{"scenez": 3}"#);
        assert!(r.is_err());
    }
}
