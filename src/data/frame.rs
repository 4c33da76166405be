//! Loading one camera frame from disk as PWM consumes it: decode (JPEG or PNG), reject
//! truncated files, resize so the target is covered and centre-crop to `height × width`
//! (PWM's preprocessing, the same rule the synthetic camera's intrinsics follow).

use crate::world::camera::resize_crop_params;
use crate::world::config::Resolution;
use anyhow::{bail, Context, Result};
use image::imageops::FilterType;
use image::RgbImage;
use std::path::Path;

/// Decodes `path` and returns it resized + centre-cropped to `res`.
pub fn load_frame(path: &Path, res: Resolution) -> Result<RgbImage> {
    let bytes = std::fs::read(path).with_context(|| format!("reading image {}", path.display()))?;
    decode_frame(&bytes, &format!("image {}", path.display()), res)
}

/// Decodes the encoded image `bytes` (`what` names it in errors) resized + centre-cropped to `res`.
pub fn decode_frame(bytes: &[u8], what: &str, res: Resolution) -> Result<RgbImage> {
    Ok(resize_center_crop(&decode_rgb(bytes, what)?, res))
}

/// Decodes the encoded image `bytes` (`what` names it in errors) at its own size.
pub fn decode_rgb(bytes: &[u8], what: &str) -> Result<RgbImage> {
    let is_jpeg = bytes.starts_with(&[0xFF, 0xD8]);
    // JPEG decoders are lenient with missing data; a complete file ends with the EOI marker.
    if is_jpeg && !bytes.ends_with(&[0xFF, 0xD9]) {
        bail!("{what} is a truncated JPEG (no end-of-image marker, {} bytes)", bytes.len());
    }
    Ok(image::load_from_memory(bytes).with_context(|| format!("decoding {what}"))?.to_rgb8())
}

/// Resizes `img` so that it covers `res`, then crops the centre.
pub fn resize_center_crop(img: &RgbImage, res: Resolution) -> RgbImage {
    if img.width() == res.width && img.height() == res.height {
        return img.clone();
    }
    let (scale, ox, oy) = resize_crop_params(img.width() as f64, img.height() as f64, res);
    let w = ((img.width() as f64 * scale).round() as u32).max(res.width);
    let h = ((img.height() as f64 * scale).round() as u32).max(res.height);
    let resized = image::imageops::resize(img, w, h, FilterType::Triangle);
    let (x0, y0) = ((ox.round() as u32).min(w - res.width), (oy.round() as u32).min(h - res.height));
    image::imageops::crop_imm(&resized, x0, y0, res.width, res.height).to_image()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_to_pwm_size() {
        let img = RgbImage::from_fn(1600, 900, |x, _| image::Rgb([(x / 7) as u8, 0, 0]));
        let out = resize_center_crop(&img, Resolution { height: 256, width: 448 });
        assert_eq!((out.width(), out.height()), (448, 256));
    }
}
