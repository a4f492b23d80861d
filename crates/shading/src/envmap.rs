//! Lat-long (equirectangular) HDR environments and their conversion to a cube map.
//!
//! Files: Radiance `.hdr` and OpenEXR `.exr` (through the `image` crate), read as linear RGB f32.
//! Rules, checked on load:
//! - the format must be a floating-point HDR format (an 8-bit PNG/JPEG is refused: it is display-
//!   referred and clipped, not radiance);
//! - width must be exactly twice the height (a full 360°×180° lat-long);
//! - NaN or ±Inf radiance is an error naming the first bad pixel (a broken file, not a light);
//! - negative radiance (possible in EXR, e.g. from ringing filters) is clamped to 0, and the number
//!   of clamped values is reported in [`LatLong::clamped`].
//!
//! Mapping (docs/facts.md §7, nvdiffrec's `latlong_to_cubemap`): a unit y-up direction `d` has
//! `u = atan2(d.x, −d.z)/2π + ½`, `v = acos(d.y)/π`; texel centres of the `W×H` image sit at
//! `((i + ½)/W, (j + ½)/H)`. Sampling is bilinear, wrapping in u and clamping in v (the poles).

use super::cube::CubeMap;
use lgaa_tensor::{Error, Result};
use std::path::Path;

/// Decoder limits for an image file of `file_bytes` bytes: at most 16384 pixels a side, and no
/// decoded buffer larger than 4096× the file (PNG's deflate reaches about 1032:1, EXR's codecs less
/// on real data) up to 4 GiB, so a header claiming a huge size is an error before anything is
/// allocated.
pub fn image_limits(file_bytes: u64) -> image::Limits {
    let mut l = image::Limits::default();
    l.max_image_width = Some(16384);
    l.max_image_height = Some(16384);
    l.max_alloc = Some(
        file_bytes
            .saturating_mul(4096)
            .saturating_add(1 << 20)
            .min(4 << 30),
    );
    l
}

/// A lat-long radiance image, row-major `[H, W, 3]`, y-up, row 0 at the zenith (v = 0).
#[derive(Clone, Debug)]
pub struct LatLong {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f64>,
    /// How many negative values were clamped to 0 on load.
    pub clamped: usize,
}

impl LatLong {
    /// Validates `[H, W, 3]` radiance (see the module rules).
    pub fn new(width: usize, height: usize, mut data: Vec<f64>, what: &str) -> Result<LatLong> {
        if height == 0 || width != 2 * height {
            return Err(Error::file(
                what,
                format!(
                    "lat-long environment must be 2:1 (width = 2·height), got {width}×{height}"
                ),
            ));
        }
        if Some(data.len()) != width.checked_mul(height).and_then(|n| n.checked_mul(3)) {
            return Err(Error::shape(
                "LatLong",
                format!("{} values for {width}×{height}×3", data.len()),
            ));
        }
        let mut clamped = 0;
        for (i, v) in data.iter_mut().enumerate() {
            if !v.is_finite() {
                let (p, c) = (i / 3, i % 3);
                return Err(Error::file(
                    what,
                    format!(
                        "non-finite radiance {v} at pixel (x {}, y {}) channel {c}",
                        p % width,
                        p / width
                    ),
                ));
            }
            if *v < 0.0 {
                *v = 0.0;
                clamped += 1;
            }
        }
        Ok(LatLong {
            width,
            height,
            data,
            clamped,
        })
    }

    /// Reads a Radiance `.hdr` or OpenEXR `.exr` file (format from the file's content).
    pub fn load(path: impl AsRef<Path>) -> Result<LatLong> {
        let path = path.as_ref();
        let shown = path.display().to_string();
        let mut reader = image::ImageReader::open(path)
            .map_err(|e| Error::Io {
                context: format!("opening environment map {shown}"),
                source: e,
            })?
            .with_guessed_format()
            .map_err(|e| Error::Io {
                context: format!("reading environment map {shown}"),
                source: e,
            })?;
        match reader.format() {
            Some(image::ImageFormat::Hdr | image::ImageFormat::OpenExr) => {}
            Some(other) => {
                return Err(Error::file(
                    &shown,
                    format!(
                    "environment maps must be HDR (Radiance .hdr or OpenEXR .exr), found {other:?}"
                ),
                ))
            }
            None => {
                return Err(Error::file(
                    &shown,
                    "unrecognised image format; expected Radiance .hdr or OpenEXR .exr",
                ))
            }
        }
        let len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        reader.limits(image_limits(len));
        let img = reader
            .decode()
            .map_err(|e| Error::file(&shown, format!("decoding: {e}")))?;
        let rgb = img.to_rgb32f();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        LatLong::new(
            w,
            h,
            rgb.into_raw().into_iter().map(f64::from).collect(),
            &shown,
        )
    }

    /// Bilinear radiance in direction `d` (unit, y-up).
    pub fn sample(&self, d: [f64; 3], out: &mut [f64]) {
        let u = d[0].atan2(-d[2]) / (2.0 * std::f64::consts::PI) + 0.5;
        let v = d[1].clamp(-1.0, 1.0).acos() / std::f64::consts::PI;
        let (w, h) = (self.width as isize, self.height as isize);
        let x = u * w as f64 - 0.5;
        let y = (v * h as f64 - 0.5).clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (x0, y0) = (x0 as isize, y0 as isize);
        let y1 = (y0 + 1).min(h - 1);
        let wrap = |x: isize| x.rem_euclid(w) as usize;
        let at = |xx: isize, yy: isize, c: usize| {
            self.data[(yy as usize * w as usize + wrap(xx)) * 3 + c]
        };
        for (c, o) in out.iter_mut().enumerate().take(3) {
            *o = (1.0 - fy) * ((1.0 - fx) * at(x0, y0, c) + fx * at(x0 + 1, y0, c))
                + fy * ((1.0 - fx) * at(x0, y1, c) + fx * at(x0 + 1, y1, c));
        }
    }

    /// The base cube map (`size²` faces) sampled at texel centres.
    pub fn to_cube(&self, size: usize) -> CubeMap {
        CubeMap::from_fn(size, 3, |d, out| self.sample(d, out))
    }
}
