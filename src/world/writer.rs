//! Writing synthetic datasets to disk (in parallel over scenes, with a progress bar) in one of
//! six layouts, plus the data-generation benchmark used by `pwm bench data`.
//!
//! Native layout: `<out>/dataset.json` (config + scene list) and per scene
//! `<out>/scene-NNNN/{hi,lo}/NNNNNN.png` and `<out>/scene-NNNN/truth.json` ([`SceneTruthFile`]).

use super::config::SynthConfig;
use super::scene::{generate_scene, Scene, SceneSim};
use super::truth::{FrameTruth, MapTruth};
use super::{navsim_export, nuscenes_export, opendv_export, pwm_navsim_export, pwm_nuscenes_export};
use anyhow::{Context, Result};
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ImageEncoder, RgbImage};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::io::BufWriter;
use std::path::Path;
use std::time::Instant;

/// Output layout of [`write_dataset`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// PNG frames at both resolutions + JSON ground truth per scene.
    Native,
    /// nuScenes v1.0 layout (13 JSON tables, JPEG CAM_FRONT samples/sweeps).
    NuScenes,
    /// OpenDV-YouTube layout (JPEG frames per video, metadata + language annotations).
    OpenDv,
    /// NAVSIM / OpenScene layout (log pickles, CAM_F0 sensor blobs, a scene filter).
    Navsim,
    /// The PWM release's preprocessed nuScenes layout (CAM_FRONT frame lists + planning JSON).
    PwmNuscenes,
    /// The PWM release's NAVSIM layout: the NAVSIM export plus 10 Hz frame lists and blobs.
    PwmNavsim,
}

impl std::str::FromStr for Format {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "native" => Ok(Format::Native),
            "nuscenes" => Ok(Format::NuScenes),
            "opendv" => Ok(Format::OpenDv),
            "navsim" => Ok(Format::Navsim),
            "pwm-nuscenes" => Ok(Format::PwmNuscenes),
            "pwm-navsim" => Ok(Format::PwmNavsim),
            other => anyhow::bail!("unknown dataset format `{other}` (expected native, nuscenes, opendv, navsim, pwm-nuscenes or pwm-navsim)"),
        }
    }
}

/// What [`write_dataset`] produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Layout written.
    pub format: Format,
    /// Scenes written.
    pub scenes: usize,
    /// Frames written (per resolution for the native layout).
    pub frames: usize,
    /// Wall time (s).
    pub seconds: f64,
}

/// Per-scene ground-truth file of the native layout.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneTruthFile {
    /// Scene name.
    pub name: String,
    /// Scene index.
    pub index: usize,
    /// Frame rate (Hz).
    pub fps: u32,
    /// Light and weather.
    pub weather: super::caption::Weather,
    /// Intrinsic matrix of the `hi` frames.
    pub intrinsic_hi: [[f64; 3]; 3],
    /// Intrinsic matrix of the `lo` frames.
    pub intrinsic_lo: [[f64; 3]; 3],
    /// Camera position in the ego frame (m), looking along +x.
    pub camera_mount: [f64; 3],
    /// Map polygons.
    pub map: MapTruth,
    /// Per-frame truth.
    pub frames: Vec<FrameTruth>,
}

/// Writes `cfg.scenes` scenes to `out` in `format`. Scenes are generated in parallel (rayon);
/// same config ⇒ byte-identical files.
pub fn write_dataset(out: &Path, cfg: &SynthConfig, format: Format) -> Result<Summary> {
    cfg.validate().context("invalid synthetic-world config")?;
    let start = Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("creating output folder {}", out.display()))?;
    let bar = ProgressBar::new(cfg.scenes as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} scenes ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(format!("synth {format:?}"));
    let frames = match format {
        Format::Native => {
            (0..cfg.scenes).into_par_iter().try_for_each(|i| -> Result<()> {
                let scene = generate_scene(cfg, i)?;
                write_native_scene(out, cfg, &scene)?;
                bar.inc(1);
                Ok(())
            })?;
            let index = serde_json::json!({
                "format": "pwm-synth-native",
                "config": cfg,
                "scenes": (0..cfg.scenes).map(super::scene::scene_name).collect::<Vec<_>>(),
            });
            write_json(&out.join("dataset.json"), &index)?;
            cfg.scenes * cfg.frames_per_scene
        }
        Format::NuScenes => nuscenes_export::write(out, cfg, &bar)?,
        Format::OpenDv => opendv_export::write(out, cfg, &bar)?,
        Format::Navsim => navsim_export::write(out, cfg, &bar)?,
        Format::PwmNuscenes => pwm_nuscenes_export::write(out, cfg, &bar)?,
        Format::PwmNavsim => pwm_navsim_export::write(out, cfg, &bar)?,
    };
    bar.finish_and_clear();
    Ok(Summary { format, scenes: cfg.scenes, frames, seconds: start.elapsed().as_secs_f64() })
}

/// Writes one scene in the native layout.
pub fn write_native_scene(out: &Path, cfg: &SynthConfig, scene: &Scene) -> Result<()> {
    let dir = out.join(&scene.name);
    for sub in ["hi", "lo"] {
        std::fs::create_dir_all(dir.join(sub)).with_context(|| format!("creating {}", dir.join(sub).display()))?;
    }
    for (f, frame) in scene.frames.iter().enumerate() {
        write_png(&dir.join("hi").join(format!("{f:06}.png")), &frame.hi)?;
        write_png(&dir.join("lo").join(format!("{f:06}.png")), &frame.lo)?;
    }
    let truth = SceneTruthFile {
        name: scene.name.clone(),
        index: scene.index,
        fps: cfg.fps,
        weather: scene.weather,
        intrinsic_hi: scene.camera_hi.intrinsic(),
        intrinsic_lo: scene.camera_lo.intrinsic(),
        camera_mount: super::camera::CAMERA_MOUNT,
        map: scene.map.clone(),
        frames: scene.frames.iter().map(|f| f.truth.clone()).collect(),
    };
    write_json(&dir.join("truth.json"), &truth)
}

/// Writes a PNG (fast deflate; deterministic).
pub fn write_png(path: &Path, img: &RgbImage) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let enc = PngEncoder::new_with_quality(BufWriter::new(file), CompressionType::Fast, FilterType::Sub);
    enc.write_image(img.as_raw(), img.width(), img.height(), image::ExtendedColorType::Rgb8)
        .with_context(|| format!("encoding PNG {}", path.display()))
}

/// Writes a JPEG of the given quality (deterministic).
pub fn write_jpeg(path: &Path, img: &RgbImage, quality: u8) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = BufWriter::new(file);
    JpegEncoder::new_with_quality(&mut w, quality)
        .encode_image(img)
        .with_context(|| format!("encoding JPEG {}", path.display()))
}

/// Writes compact JSON (deterministic key order).
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    serde_json::to_writer(BufWriter::new(file), value).with_context(|| format!("writing JSON {}", path.display()))
}

/// Generation throughput: simulates and renders `scenes` scenes of `cfg` (both resolutions, no
/// disk I/O) in parallel and returns rendered frames per second (a frame = its hi + lo images).
pub fn bench_frames_per_second(cfg: &SynthConfig, scenes: usize) -> Result<f64> {
    cfg.validate()?;
    let start = Instant::now();
    let frames: usize = (0..scenes)
        .into_par_iter()
        .map(|i| -> Result<usize> {
            let ss = SceneSim::new(cfg, i)?;
            for f in 0..cfg.frames_per_scene {
                std::hint::black_box(ss.render(f, &ss.camera_hi, Default::default())?);
                std::hint::black_box(ss.render(f, &ss.camera_lo, Default::default())?);
            }
            Ok(cfg.frames_per_scene)
        })
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .sum();
    Ok(frames as f64 / start.elapsed().as_secs_f64().max(1e-9))
}
