//! One generated scene: simulation + ground truth + rendered frames. Scenes are independent pure
//! functions of `(config, index)`; callers parallelise over scenes (e.g. with rayon).
//!
//! Frames are rendered eagerly by [`generate_scene`] (about 0.4 MB per frame at both default
//! sizes); [`SceneSim`] gives lazy access (truth for every frame, render on demand) for callers
//! that want to stream or render a subset.

use super::caption::Weather;
use super::camera::Camera;
use super::config::SynthConfig;
use super::render::{RenderOptions, Rendered, Renderer};
use super::sim::{simulate, Simulation};
use super::style::Style;
use super::truth::{frame_truth, map_truth, FrameTruth, MapTruth};
use anyhow::{bail, Context, Result};
use image::RgbImage;

/// One rendered frame with its ground truth.
pub struct Frame {
    /// Context-resolution image (`cfg.hi`).
    pub hi: RgbImage,
    /// Dynamic-resolution image (`cfg.lo`).
    pub lo: RgbImage,
    /// Ground truth.
    pub truth: FrameTruth,
}

/// A fully generated scene.
pub struct Scene {
    /// Scene index in the dataset.
    pub index: usize,
    /// Name, `scene-<index:04>`.
    pub name: String,
    /// Light and weather.
    pub weather: Weather,
    /// Map polygons.
    pub map: MapTruth,
    /// Camera of the `hi` images.
    pub camera_hi: Camera,
    /// Camera of the `lo` images.
    pub camera_lo: Camera,
    /// Rendered frames (`cfg.frames_per_scene`).
    pub frames: Vec<Frame>,
}

/// A simulated scene with lazy rendering.
pub struct SceneSim {
    /// Scene index.
    pub index: usize,
    /// The simulation (rendered frames plus the truth-only tail).
    pub sim: Simulation,
    /// The renderer (ground model and style).
    pub renderer: Renderer,
    /// Camera of the `hi` images.
    pub camera_hi: Camera,
    /// Camera of the `lo` images.
    pub camera_lo: Camera,
}

impl SceneSim {
    /// Simulates scene `index` (no rendering yet).
    pub fn new(cfg: &SynthConfig, index: usize) -> Result<Self> {
        cfg.validate().context("invalid synthetic-world config")?;
        let sim = simulate(cfg, index);
        if let Some(sc) = sim.scenario.filter(|s| s.t_event.is_none()) {
            bail!("synthetic scene {index}: its `{}` scenario did not happen inside synth.event_window_s = {:?} with the ego braking in {} attempts; widen the window or move it later in the scene", sc.kind.name(), cfg.event_window_s, sc.attempts);
        }
        let renderer = Renderer::new(&sim, Style::for_scene(cfg.seed, index, sim.weather));
        Ok(SceneSim { index, sim, renderer, camera_hi: Camera::for_resolution(cfg.hi), camera_lo: Camera::for_resolution(cfg.lo) })
    }

    /// Simulated frames (rendered frames plus the truth-only tail).
    pub fn len(&self) -> usize {
        self.sim.ego.len()
    }

    /// Whether the simulation is empty (never, for a validated config).
    pub fn is_empty(&self) -> bool {
        self.sim.ego.is_empty()
    }

    fn check(&self, f: usize) -> Result<()> {
        if f >= self.len() {
            bail!("frame {f} is out of range: scene {} has {} simulated frames", self.index, self.len());
        }
        Ok(())
    }

    /// Ground truth of frame `f` (any simulated frame, tail included).
    pub fn truth(&self, cfg: &SynthConfig, f: usize) -> Result<FrameTruth> {
        self.check(f)?;
        Ok(frame_truth(cfg, &self.sim, f))
    }

    /// Renders frame `f` with an arbitrary camera.
    pub fn render(&self, f: usize, cam: &Camera, opts: RenderOptions) -> Result<Rendered> {
        self.check(f)?;
        Ok(self.renderer.render(&self.sim, f, cam, opts))
    }
}

/// Scene name used by every exporter.
pub fn scene_name(index: usize) -> String {
    format!("scene-{index:04}")
}

/// Generates scene `index`: simulation, truth and both renders of every frame.
pub fn generate_scene(cfg: &SynthConfig, index: usize) -> Result<Scene> {
    let ss = SceneSim::new(cfg, index).with_context(|| format!("generating synthetic scene {index}"))?;
    let frames = (0..cfg.frames_per_scene)
        .map(|f| {
            Ok(Frame {
                hi: ss.render(f, &ss.camera_hi, RenderOptions::default())?.image,
                lo: ss.render(f, &ss.camera_lo, RenderOptions::default())?.image,
                truth: ss.truth(cfg, f)?,
            })
        })
        .collect::<Result<_>>()?;
    Ok(Scene {
        index,
        name: scene_name(index),
        weather: ss.sim.weather,
        map: map_truth(&ss.sim.map),
        camera_hi: ss.camera_hi,
        camera_lo: ss.camera_lo,
        frames,
    })
}
