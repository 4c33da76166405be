//! Reader for any nuScenes v1.0-format dataroot (the real dataset or pwm's synthetic export):
//! loads the 13 tables, derives the fields the devkit adds at load time (`sample.data[channel]`,
//! `sample.anns`, `sample_annotation.category_name`, `sample_data.channel`), follows the
//! full-rate camera chain through `sample_data.prev/next`, and builds planning samples
//! (see [`planning`]), with the ego status from the CAN bus expansion where the dataroot has it
//! ([`can_bus`]).

pub mod camera_clips;
pub mod can_bus;
pub mod planning;
pub mod splits;
pub mod tables;

use crate::world::geom::{quat_to_yaw, Pose2};
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tables::*;

pub use planning::{EgoBox, EgoStatusSource, PlanningConfig, PlanningSample, EGO_STATUS_DIM};

/// A loaded nuScenes database.
#[derive(Debug, Clone)]
pub struct NuScenes {
    /// Dataset root (holds `samples/`, `sweeps/`, `maps/`, `<version>/`).
    pub dataroot: PathBuf,
    /// Version folder name, e.g. `v1.0-mini`.
    pub version: String,
    /// `category.json`.
    pub category: Vec<Category>,
    /// `attribute.json`.
    pub attribute: Vec<Attribute>,
    /// `visibility.json`.
    pub visibility: Vec<Visibility>,
    /// `instance.json`.
    pub instance: Vec<Instance>,
    /// `sensor.json`.
    pub sensor: Vec<Sensor>,
    /// `calibrated_sensor.json`.
    pub calibrated_sensor: Vec<CalibratedSensor>,
    /// `ego_pose.json`.
    pub ego_pose: Vec<EgoPose>,
    /// `log.json`.
    pub log: Vec<Log>,
    /// `scene.json`.
    pub scene: Vec<Scene>,
    /// `sample.json`.
    pub sample: Vec<Sample>,
    /// `sample_data.json`.
    pub sample_data: Vec<SampleData>,
    /// `sample_annotation.json`.
    pub sample_annotation: Vec<SampleAnnotation>,
    /// `map.json`.
    pub map: Vec<Map>,
    /// Derived: channel of each sample_data record (via calibrated_sensor → sensor).
    pub sample_data_channel: Vec<String>,
    /// Derived: per sample, channel → keyframe sample_data index (the devkit's `sample['data']`).
    pub sample_keyframes: Vec<HashMap<String, usize>>,
    /// Derived: per sample, its annotation indices (the devkit's `sample['anns']`).
    pub sample_anns: Vec<Vec<usize>>,
    /// Derived: category name of each annotation (the devkit's `category_name`).
    pub annotation_category: Vec<String>,
    index: HashMap<&'static str, HashMap<String, usize>>,
}

fn token_index<T>(rows: &[T], tok: impl Fn(&T) -> &str) -> HashMap<String, usize> {
    rows.iter().enumerate().map(|(i, r)| (tok(r).to_string(), i)).collect()
}

impl NuScenes {
    /// Loads `<dataroot>/<version>/*.json` and builds the derived indexes.
    pub fn load(dataroot: &Path, version: &str) -> Result<Self> {
        let dir = dataroot.join(version);
        if !dir.is_dir() {
            bail!("nuScenes version folder {} does not exist", dir.display());
        }
        let mut db = NuScenes {
            dataroot: dataroot.to_path_buf(),
            version: version.to_string(),
            category: load_table(&dir, "category")?,
            attribute: load_table(&dir, "attribute")?,
            visibility: load_table(&dir, "visibility")?,
            instance: load_table(&dir, "instance")?,
            sensor: load_table(&dir, "sensor")?,
            calibrated_sensor: load_table(&dir, "calibrated_sensor")?,
            ego_pose: load_table(&dir, "ego_pose")?,
            log: load_table(&dir, "log")?,
            scene: load_table(&dir, "scene")?,
            sample: load_table(&dir, "sample")?,
            sample_data: load_table(&dir, "sample_data")?,
            sample_annotation: load_table(&dir, "sample_annotation")?,
            map: load_table(&dir, "map")?,
            sample_data_channel: Vec::new(),
            sample_keyframes: Vec::new(),
            sample_anns: Vec::new(),
            annotation_category: Vec::new(),
            index: HashMap::new(),
        };
        db.index.insert("category", token_index(&db.category, |r| &r.token));
        db.index.insert("instance", token_index(&db.instance, |r| &r.token));
        db.index.insert("sensor", token_index(&db.sensor, |r| &r.token));
        db.index.insert("calibrated_sensor", token_index(&db.calibrated_sensor, |r| &r.token));
        db.index.insert("ego_pose", token_index(&db.ego_pose, |r| &r.token));
        db.index.insert("log", token_index(&db.log, |r| &r.token));
        db.index.insert("scene", token_index(&db.scene, |r| &r.token));
        db.index.insert("sample", token_index(&db.sample, |r| &r.token));
        db.index.insert("sample_data", token_index(&db.sample_data, |r| &r.token));
        db.index.insert("sample_annotation", token_index(&db.sample_annotation, |r| &r.token));
        db.derive().with_context(|| format!("indexing nuScenes tables of {}", dir.display()))?;
        Ok(db)
    }

    /// Index of the record `token` in `table`; the error names who referenced it.
    pub fn find(&self, table: &'static str, token: &str, referrer: &str) -> Result<usize> {
        self.index
            .get(table)
            .and_then(|m| m.get(token))
            .copied()
            .with_context(|| format!("{referrer} references {table} token `{token}`, which is not in {table}.json"))
    }

    fn derive(&mut self) -> Result<()> {
        let mut channels = Vec::with_capacity(self.sample_data.len());
        for sd in &self.sample_data {
            let who = format!("sample_data {}", sd.token);
            let cs = &self.calibrated_sensor[self.find("calibrated_sensor", &sd.calibrated_sensor_token, &who)?];
            let sensor = &self.sensor[self.find("sensor", &cs.sensor_token, &format!("calibrated_sensor {}", cs.token))?];
            channels.push(sensor.channel.clone());
        }
        let mut keyframes = vec![HashMap::new(); self.sample.len()];
        for (i, sd) in self.sample_data.iter().enumerate() {
            if sd.is_key_frame {
                let s = self.find("sample", &sd.sample_token, &format!("sample_data {}", sd.token))?;
                keyframes[s].insert(channels[i].clone(), i);
            }
        }
        let mut anns = vec![Vec::new(); self.sample.len()];
        let mut cats = Vec::with_capacity(self.sample_annotation.len());
        for (i, a) in self.sample_annotation.iter().enumerate() {
            let who = format!("sample_annotation {}", a.token);
            anns[self.find("sample", &a.sample_token, &who)?].push(i);
            let inst = &self.instance[self.find("instance", &a.instance_token, &who)?];
            let cat = self.find("category", &inst.category_token, &format!("instance {}", inst.token))?;
            cats.push(self.category[cat].name.clone());
        }
        self.sample_data_channel = channels;
        self.sample_keyframes = keyframes;
        self.sample_anns = anns;
        self.annotation_category = cats;
        Ok(())
    }

    /// Samples of a scene in time order (following `next` from `first_sample_token`).
    pub fn scene_samples(&self, scene: &Scene) -> Result<Vec<usize>> {
        let mut out = Vec::with_capacity(scene.nbr_samples);
        let mut tok = scene.first_sample_token.clone();
        while !tok.is_empty() {
            let i = self.find("sample", &tok, &format!("scene {} sample chain", scene.name))?;
            if out.len() > self.sample.len() {
                bail!("scene {}: the sample prev/next chain has a cycle", scene.name);
            }
            out.push(i);
            tok = self.sample[i].next.clone();
        }
        Ok(out)
    }

    /// Full-rate chain of `channel` readings of a scene (all sample_data linked by prev/next
    /// from the scene's first keyframe of that channel), in time order.
    pub fn scene_channel_chain(&self, scene: &Scene, channel: &str) -> Result<Vec<usize>> {
        let samples = self.scene_samples(scene)?;
        let first = *samples.first().with_context(|| format!("scene {} has no samples", scene.name))?;
        let key = *self.sample_keyframes[first]
            .get(channel)
            .with_context(|| format!("sample {} (scene {}) has no {channel} keyframe", self.sample[first].token, scene.name))?;
        let mut back = Vec::new();
        let mut tok = self.sample_data[key].prev.clone();
        while !tok.is_empty() {
            let i = self.find("sample_data", &tok, &format!("{channel} chain of scene {}", scene.name))?;
            // A chain may run across scene boundaries in some releases; stop at another scene.
            if self.sample_scene(i)? != scene.token || back.len() > self.sample_data.len() {
                break;
            }
            back.push(i);
            tok = self.sample_data[i].prev.clone();
        }
        back.reverse();
        let mut tok = self.sample_data[key].token.clone();
        while !tok.is_empty() {
            let i = self.find("sample_data", &tok, &format!("{channel} chain of scene {}", scene.name))?;
            if self.sample_scene(i)? != scene.token || back.len() > self.sample_data.len() {
                break;
            }
            back.push(i);
            tok = self.sample_data[i].next.clone();
        }
        Ok(back)
    }

    fn sample_scene(&self, sd: usize) -> Result<&str> {
        let r = &self.sample_data[sd];
        Ok(&self.sample[self.find("sample", &r.sample_token, &format!("sample_data {}", r.token))?].scene_token)
    }

    /// Global ego pose (x, y, yaw) and timestamp of a sample_data record.
    pub fn ego_pose_of(&self, sd: usize) -> Result<(Pose2, u64)> {
        let r = &self.sample_data[sd];
        let p = &self.ego_pose[self.find("ego_pose", &r.ego_pose_token, &format!("sample_data {}", r.token))?];
        Ok((Pose2::new(p.translation[0], p.translation[1], quat_to_yaw(p.rotation)), p.timestamp))
    }

    /// Absolute path of a sample_data file.
    pub fn file_path(&self, sd: usize) -> PathBuf {
        self.dataroot.join(&self.sample_data[sd].filename)
    }
}
