//! A small float image (`H × W × C`, interleaved) and the resampling the loader needs: an area (box)
//! filter for anti-aliased resizing, a coverage-weighted variant for G-buffers whose background must
//! not bleed into the object, and bilinear sampling for the grid distortion.

use lgaa_tensor::{Result, Tensor};

/// A float image, row-major, channels interleaved: element `(x, y, c)` is `data[(y·W + x)·C + c]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl Image {
    pub fn zeros(width: usize, height: usize, channels: usize) -> Image {
        Image {
            width,
            height,
            channels,
            data: vec![0.0; width * height * channels],
        }
    }

    pub fn filled(width: usize, height: usize, value: &[f32]) -> Image {
        let mut data = Vec::with_capacity(width * height * value.len());
        for _ in 0..width * height {
            data.extend_from_slice(value);
        }
        Image {
            width,
            height,
            channels: value.len(),
            data,
        }
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize, c: usize) -> f32 {
        self.data[(y * self.width + x) * self.channels + c]
    }

    #[inline]
    pub fn set(&mut self, x: usize, y: usize, c: usize, v: f32) {
        self.data[(y * self.width + x) * self.channels + c] = v;
    }

    #[inline]
    pub fn pixel(&self, x: usize, y: usize) -> &[f32] {
        let i = (y * self.width + x) * self.channels;
        &self.data[i..i + self.channels]
    }

    #[inline]
    pub fn pixel_mut(&mut self, x: usize, y: usize) -> &mut [f32] {
        let i = (y * self.width + x) * self.channels;
        &mut self.data[i..i + self.channels]
    }

    /// One channel as a single-channel image.
    pub fn channel(&self, c: usize) -> Image {
        Image {
            width: self.width,
            height: self.height,
            channels: 1,
            data: self
                .data
                .iter()
                .skip(c)
                .step_by(self.channels)
                .copied()
                .collect(),
        }
    }

    /// Planar `[C, H, W]` copy (the layout of the tensors).
    pub fn to_chw(&self) -> Vec<f32> {
        let (n, c) = (self.width * self.height, self.channels);
        let mut out = vec![0.0; n * c];
        for (p, px) in self.data.chunks_exact(c).enumerate() {
            for (k, v) in px.iter().enumerate() {
                out[k * n + p] = *v;
            }
        }
        out
    }

    /// A `[C, H, W]` f32 tensor.
    pub fn to_tensor(&self) -> Result<Tensor> {
        Tensor::from_vec(self.to_chw(), &[self.channels, self.height, self.width])
    }

    /// Elementwise product with a single-channel image of the same size (masking).
    pub fn mul_mask(&mut self, mask: &Image) {
        debug_assert!(mask.channels == 1 && mask.width == self.width && mask.height == self.height);
        let c = self.channels;
        for (px, m) in self.data.chunks_exact_mut(c).zip(&mask.data) {
            px.iter_mut().for_each(|v| *v *= m);
        }
    }

    /// Bilinear sample at continuous pixel coordinates (pixel centres at `i + 0.5`), clamped to the
    /// border, into `out` (`channels` values).
    pub fn sample_bilinear(&self, u: f32, v: f32, out: &mut [f32]) {
        let fx = (u - 0.5).clamp(0.0, (self.width - 1) as f32);
        let fy = (v - 0.5).clamp(0.0, (self.height - 1) as f32);
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (ax, ay) = (fx - x0 as f32, fy - y0 as f32);
        for (c, o) in out.iter_mut().enumerate().take(self.channels) {
            let top = self.get(x0, y0, c) * (1.0 - ax) + self.get(x1, y0, c) * ax;
            let bot = self.get(x0, y1, c) * (1.0 - ax) + self.get(x1, y1, c) * ax;
            *o = top * (1.0 - ay) + bot * ay;
        }
    }
}

/// For each output index along one axis, the input indices its footprint covers and their weights
/// (overlap length / footprint length, so the weights sum to 1). The footprint of output `o` is
/// `[o·s, (o+1)·s)` in input pixels with `s = n_in / n_out`: an exact box filter for integer
/// downsampling factors, an area filter for any other ratio, and piecewise-constant upsampling.
fn area_taps(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    let s = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let (a, b) = (o as f64 * s, (o + 1) as f64 * s);
            let (first, last) = (a.floor() as usize, (b.ceil() as usize).min(n_in));
            (first..last)
                .filter_map(|i| {
                    let overlap = (b.min(i as f64 + 1.0) - a.max(i as f64)).max(0.0);
                    (overlap > 0.0).then_some((i, (overlap / s) as f32))
                })
                .collect()
        })
        .collect()
}

/// Area-filter resize (anti-aliased downsampling): each output pixel is the mean of the input over
/// its footprint. Separable, rows then columns; the identity when the size is unchanged.
pub fn resize_area(img: &Image, width: usize, height: usize) -> Image {
    if img.width == width && img.height == height {
        return img.clone();
    }
    let c = img.channels;
    let tx = area_taps(img.width, width);
    let ty = area_taps(img.height, height);
    let mut rows = Image::zeros(width, img.height, c);
    for y in 0..img.height {
        for (x, taps) in tx.iter().enumerate() {
            let out = rows.pixel_mut(x, y);
            for &(i, w) in taps {
                for (o, v) in out.iter_mut().zip(img.pixel(i, y)) {
                    *o += w * v;
                }
            }
        }
    }
    let mut out = Image::zeros(width, height, c);
    for (y, taps) in ty.iter().enumerate() {
        for x in 0..width {
            for &(j, w) in taps {
                for k in 0..c {
                    let v = rows.get(x, j, k);
                    let o = &mut out.data[(y * width + x) * c + k];
                    *o += w * v;
                }
            }
        }
    }
    out
}

/// Weighted area resize: `values = area(w·x) / area(w)` where `area(w) > 0`, else 0, and the resized
/// weight `area(w)`. Used for straight (un-premultiplied) G-buffers, so that the background (weight
/// 0) does not darken the object's edge, and for depth, where invalid pixels must not be averaged in.
pub fn resize_area_weighted(
    img: &Image,
    weight: &Image,
    width: usize,
    height: usize,
) -> (Image, Image) {
    debug_assert!(weight.channels == 1 && weight.width == img.width && weight.height == img.height);
    let mut pre = img.clone();
    pre.mul_mask(weight);
    let mut values = resize_area(&pre, width, height);
    let w = resize_area(weight, width, height);
    let c = values.channels;
    for (px, &wv) in values.data.chunks_exact_mut(c).zip(&w.data) {
        // Weights below this are round-off of a zero footprint.
        let inv = if wv > 1e-7 { 1.0 / wv } else { 0.0 };
        px.iter_mut().for_each(|v| *v *= inv);
    }
    (values, w)
}

/// An image file as `[1, 3, H, W]` in [0, 1], alpha composited onto white, with the file's
/// channel count and its `(width, height)` (the readers of `lgaa metrics`).
pub fn read_rgb_over_white(path: &std::path::Path) -> Result<(Tensor, usize, (u32, u32))> {
    let shown = path.display().to_string();
    let img = image::open(path).map_err(|e| lgaa_tensor::Error::file(&shown, e.to_string()))?;
    let channels = img.color().channel_count() as usize;
    let rgba = img.to_rgba32f();
    let (w, h) = rgba.dimensions();
    let n = (w as usize) * (h as usize);
    let mut v = vec![0f32; 3 * n];
    for (i, p) in rgba.pixels().enumerate() {
        let a = if channels == 4 { p[3] } else { 1.0 };
        for c in 0..3 {
            v[c * n + i] = p[c] * a + (1.0 - a);
        }
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(lgaa_tensor::Error::file(
            &shown,
            format!("non-finite value at element {i} (a float image with NaN or infinity)"),
        ));
    }
    let t = Tensor::from_vec(v, &[1, 3, h as usize, w as usize])?;
    Ok((t, channels, (w, h)))
}

/// A mask file of `size` as `[1, 1, H, W]` of 0/1 (luma above 0.5); an empty mask is an error.
pub fn read_mask(path: &std::path::Path, size: (u32, u32)) -> Result<Tensor> {
    let shown = path.display().to_string();
    let img = image::open(path)
        .map_err(|e| lgaa_tensor::Error::file(&shown, e.to_string()))?
        .to_luma32f();
    if img.dimensions() != size {
        return Err(lgaa_tensor::Error::file(
            &shown,
            format!("mask is {:?}, images are {:?}", img.dimensions(), size),
        ));
    }
    let v: Vec<f32> = img
        .pixels()
        .map(|p| if p[0] > 0.5 { 1.0 } else { 0.0 })
        .collect();
    if v.iter().all(|&m| m == 0.0) {
        return Err(lgaa_tensor::Error::file(&shown, "the mask is empty"));
    }
    Tensor::from_vec(v, &[1, 1, size.1 as usize, size.0 as usize])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_resize_by_two_is_the_2x2_box_mean() {
        let img = Image {
            width: 4,
            height: 2,
            channels: 1,
            data: vec![0., 1., 2., 3., 4., 5., 6., 7.],
        };
        let out = resize_area(&img, 2, 1);
        assert_eq!(out.data, vec![2.5, 4.5]);
    }

    #[test]
    fn area_resize_preserves_the_mean_for_fractional_ratios() {
        let img = Image {
            width: 5,
            height: 3,
            channels: 2,
            data: (0..30).map(|i| (i * 7 % 11) as f32).collect(),
        };
        let out = resize_area(&img, 3, 2);
        let mean = |im: &Image, c: usize| {
            im.channel(c).data.iter().sum::<f32>() / (im.width * im.height) as f32
        };
        for c in 0..2 {
            assert!(
                (mean(&img, c) - mean(&out, c)).abs() < 1e-4,
                "channel {c}: {} vs {}",
                mean(&img, c),
                mean(&out, c)
            );
        }
    }

    #[test]
    fn weighted_resize_ignores_zero_weight_pixels() {
        let img = Image {
            width: 2,
            height: 2,
            channels: 1,
            data: vec![5.0, 0.0, 5.0, 0.0],
        };
        let w = Image {
            width: 2,
            height: 2,
            channels: 1,
            data: vec![1.0, 0.0, 1.0, 0.0],
        };
        let (v, cov) = resize_area_weighted(&img, &w, 1, 1);
        assert_eq!(v.data, vec![5.0]);
        assert_eq!(cov.data, vec![0.5]);
    }

    #[test]
    fn chw_layout_is_planar() {
        let img = Image {
            width: 2,
            height: 1,
            channels: 3,
            data: vec![1., 2., 3., 4., 5., 6.],
        };
        assert_eq!(img.to_chw(), vec![1., 4., 2., 5., 3., 6.]);
    }
}
