//! TensorBoard event files written directly: TFRecord framing (length, masked CRC32C, payload,
//! masked CRC32C) around `Event` protocol buffers, encoded with `prost`.
//!
//! Why not a crate: `tensorboard-rs` is unmaintained and swaps width and height of non-square
//! images. The handful of messages needed are declared below with `prost` derives (field
//! numbers from TensorFlow's `event.proto` / `summary.proto`), and the output is checked by
//! TensorBoard's own Python reader in `tests/tensorboard.rs`.

use anyhow::{Context, Result};
use prost::Message;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

#[derive(Clone, PartialEq, Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(string, optional, tag = "3")]
    file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    summary: Option<Summary>,
    /// Field 7 (6 is the deprecated `log_message`).
    #[prost(message, optional, tag = "7")]
    session_log: Option<SessionLog>,
}

/// `SessionLog` of `event.proto`; status 1 = START. TensorBoard's reader drops every point of
/// step >= the event's step that came before a START (how a resumed run hides its replayed
/// steps; what PyTorch's `SummaryWriter(purge_step=…)` writes).
#[derive(Clone, PartialEq, Message)]
struct SessionLog {
    #[prost(int32, tag = "1")]
    status: i32,
}

#[derive(Clone, PartialEq, Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

#[derive(Clone, PartialEq, Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
    #[prost(message, optional, tag = "4")]
    image: Option<SummaryImage>,
}

#[derive(Clone, PartialEq, Message)]
struct SummaryImage {
    #[prost(int32, tag = "1")]
    height: i32,
    #[prost(int32, tag = "2")]
    width: i32,
    #[prost(int32, tag = "3")]
    colorspace: i32,
    #[prost(bytes = "vec", tag = "4")]
    encoded_image_string: Vec<u8>,
}

fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    (crc.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// Appends events to one `events.out.tfevents.*` file.
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Creates a new event file in `dir` (created if needed).
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "localhost".into());
        // TensorBoard reads a folder's files in name order; the zero-padded sub-second part keeps
        // two runs started within one second (a resume right after a stop) in start order, which
        // a purge marker needs.
        let path = dir.join(format!("events.out.tfevents.{:010}.{host}.{:09}.{}", now.as_secs(), now.subsec_nanos(), std::process::id()));
        let file = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut w = Self { path, out: BufWriter::new(file) };
        w.write_event(Event { wall_time: now.as_secs_f64(), step: 0, file_version: Some("brain.Event:2".into()), summary: None, session_log: None })?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_event(&mut self, e: Event) -> Result<()> {
        let data = e.encode_to_vec();
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc(&len).to_le_bytes())?;
        self.out.write_all(&data)?;
        self.out.write_all(&masked_crc(&data).to_le_bytes())?;
        Ok(())
    }

    fn summary(&mut self, step: u64, value: SummaryValue) -> Result<()> {
        let wall_time = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_secs_f64();
        self.write_event(Event { wall_time, step: step as i64, file_version: None, summary: Some(Summary { value: vec![value] }), session_log: None })
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    /// Marks a (re)start at `step`: TensorBoard forgets the points of step >= `step` written
    /// before it (by a run that went further and was then resumed from an earlier checkpoint).
    pub fn purge_from(&mut self, step: u64) -> Result<()> {
        let wall_time = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_secs_f64();
        self.write_event(Event { wall_time, step: step as i64, file_version: None, summary: None, session_log: Some(SessionLog { status: 1 }) })
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    /// A scalar curve point.
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<()> {
        self.summary(step, SummaryValue { tag: tag.into(), simple_value: Some(value as f32), image: None })
    }

    /// An RGB image (`height` rows of `width` pixels, row-major RGB bytes), stored as PNG.
    pub fn image_rgb(&mut self, tag: &str, step: u64, width: u32, height: u32, rgb: &[u8]) -> Result<()> {
        let img = image::RgbImage::from_raw(width, height, rgb.to_vec())
            .with_context(|| format!("image {tag}: {} bytes do not make {width}x{height} RGB", rgb.len()))?;
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
        let image = SummaryImage { height: height as i32, width: width as i32, colorspace: 3, encoded_image_string: png };
        self.summary(step, SummaryValue { tag: tag.into(), simple_value: None, image: Some(image) })
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out.flush().with_context(|| format!("cannot flush {}", self.path.display()))
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_are_framed_with_valid_crcs() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalar("loss", 3, 1.5).unwrap();
        w.flush().unwrap();
        let bytes = std::fs::read(w.path()).unwrap();
        let mut pos = 0;
        let mut events = Vec::new();
        while pos < bytes.len() {
            let len = u64::from_le_bytes(bytes[pos..pos + 8].try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[pos + 8..pos + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc(&bytes[pos..pos + 8]));
            let data = &bytes[pos + 12..pos + 12 + len];
            let dcrc = u32::from_le_bytes(bytes[pos + 12 + len..pos + 16 + len].try_into().unwrap());
            assert_eq!(dcrc, masked_crc(data));
            events.push(Event::decode(data).unwrap());
            pos += 16 + len;
        }
        assert_eq!(events.len(), 2);
        assert_eq!(events[1].step, 3);
        assert_eq!(events[1].summary.as_ref().unwrap().value[0].simple_value, Some(1.5));
    }
}
