//! open_clip's evaluation transform for 8-bit RGB images, reproduced to the byte:
//!
//! 1. resize the shortest side to `size` (torchvision `Resize(size)`: the other side becomes
//!    `int(size · long / short)`) with PIL's bicubic filter — a separable convolution with the
//!    Keys cubic (a = −0.5), support widened by the downscale factor (antialiasing), coefficients
//!    normalised per output pixel then quantised to 22-bit fixed point, horizontal pass first,
//!    each pass rounded and clamped to 8 bits;
//! 2. centre-crop `size × size` (offsets `round((H − size) / 2)` with Python's half-to-even);
//! 3. to `f32 / 255`, then `(x − mean) / std` with the OpenAI CLIP mean and std, in f32.

use lgaa_tensor::{Error, Result, Tensor};

/// The OpenAI CLIP normalisation (open_clip `OPENAI_DATASET_MEAN` / `_STD`), as the f64 values
/// torch rounds to f32.
pub const OPENAI_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
pub const OPENAI_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per output index: first input index and fixed-point weights, as PIL computes them.
fn coefficients(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ss = 1.0 / filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // C casts truncate towards zero; clamped to the image.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let n = xmax.saturating_sub(xmin);
            let k: Vec<f64> = (0..n)
                .map(|x| bicubic(((x + xmin) as f64 - center + 0.5) * ss))
                .collect();
            let ww: f64 = k.iter().sum();
            let one = (1u32 << PRECISION_BITS) as f64;
            let fixed = k
                .iter()
                .map(|&w| {
                    let w = if ww != 0.0 { w / ww } else { w };
                    if w < 0.0 {
                        (-0.5 + w * one) as i32
                    } else {
                        (0.5 + w * one) as i32
                    }
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One pass along an axis (`get`/`put` address (line, position, channel)), so the horizontal and
/// the vertical pass share the fixed-point arithmetic.
fn resample_axis(
    coeffs: &[(usize, Vec<i32>)],
    out_len: usize,
    lines: usize,
    get: impl Fn(usize, usize, usize) -> u8,
    mut put: impl FnMut(usize, usize, usize, u8),
) {
    for line in 0..lines {
        for (o, (start, k)) in coeffs.iter().enumerate().take(out_len) {
            for ch in 0..3 {
                let mut acc: i64 = 1 << (PRECISION_BITS - 1);
                for (j, &w) in k.iter().enumerate() {
                    acc += get(line, start + j, ch) as i64 * w as i64;
                }
                put(line, o, ch, clip8(acc));
            }
        }
    }
}

fn check_rgb8(data: &[u8], w: usize, h: usize) -> Result<()> {
    if w == 0 || h == 0 || data.len() != w * h * 3 {
        return Err(Error::shape(
            "clip preprocess",
            format!(
                "{} bytes for a {w}×{h} image: expected w·h·3 > 0 bytes of interleaved 8-bit RGB",
                data.len()
            ),
        ));
    }
    Ok(())
}

/// PIL `Image.resize((out_w, out_h), BICUBIC)` of interleaved RGB8 (row-major, `h × w × 3`).
pub fn resize_bicubic(
    data: &[u8],
    w: usize,
    h: usize,
    out_w: usize,
    out_h: usize,
) -> Result<Vec<u8>> {
    check_rgb8(data, w, h)?;
    if out_w == 0 || out_h == 0 {
        return Err(Error::arg(
            "resize_bicubic",
            format!("output size {out_w}×{out_h}"),
        ));
    }
    if (out_w, out_h) == (w, h) {
        return Ok(data.to_vec());
    }
    // PIL skips a pass whose size does not change.
    let horiz: Vec<u8> = if out_w != w {
        let c = coefficients(w, out_w);
        let mut out = vec![0u8; out_w * h * 3];
        resample_axis(
            &c,
            out_w,
            h,
            |y, x, ch| data[(y * w + x) * 3 + ch],
            |y, x, ch, v| out[(y * out_w + x) * 3 + ch] = v,
        );
        out
    } else {
        data.to_vec()
    };
    if out_h == h {
        return Ok(horiz);
    }
    let c = coefficients(h, out_h);
    let mut out = vec![0u8; out_w * out_h * 3];
    resample_axis(
        &c,
        out_h,
        out_w,
        |x, y, ch| horiz[(y * out_w + x) * 3 + ch],
        |x, y, ch, v| out[(y * out_w + x) * 3 + ch] = v,
    );
    Ok(out)
}

/// torchvision's size for `Resize(size)` of a `w × h` image: shortest side → `size`.
pub fn shortest_side_size(w: usize, h: usize, size: usize) -> (usize, usize) {
    let (short, long) = if w <= h { (w, h) } else { (h, w) };
    let long_new = ((size * long) as f64 / short as f64) as usize;
    if w <= h {
        (size, long_new)
    } else {
        (long_new, size)
    }
}

/// `int(round(d / 2))` with Python's round-half-to-even.
fn centre_offset(d: usize) -> usize {
    let f = d / 2;
    if d % 2 == 1 && f % 2 == 1 {
        f + 1
    } else {
        f
    }
}

/// open_clip's evaluation transform of one RGB8 image: `[3, size, size]` f32.
pub fn preprocess_rgb8(data: &[u8], w: usize, h: usize, size: usize) -> Result<Tensor> {
    check_rgb8(data, w, h)?;
    if size == 0 {
        return Err(Error::arg("clip preprocess", "output size 0"));
    }
    let (rw, rh) = shortest_side_size(w, h, size);
    let r = resize_bicubic(data, w, h, rw, rh)?;
    let (top, left) = (centre_offset(rh - size), centre_offset(rw - size));
    let mut out = vec![0f32; 3 * size * size];
    for ch in 0..3 {
        let (mean, std) = (OPENAI_MEAN[ch] as f32, OPENAI_STD[ch] as f32);
        for y in 0..size {
            for x in 0..size {
                let v = r[((y + top) * rw + x + left) * 3 + ch] as f32 / 255.0f32;
                out[(ch * size + y) * size + x] = (v - mean) / std;
            }
        }
    }
    Tensor::from_vec(out, &[3, size, size])
}

/// Several images → `[B, 3, size, size]`; each entry is (RGB8 data, width, height).
pub fn preprocess_batch(images: &[(&[u8], usize, usize)], size: usize) -> Result<Tensor> {
    if images.is_empty() {
        return Err(Error::arg("clip preprocess", "no images"));
    }
    let parts: Vec<Tensor> = images
        .iter()
        .map(|(d, w, h)| preprocess_rgb8(d, *w, *h, size)?.unsqueeze(0))
        .collect::<Result<_>>()?;
    let refs: Vec<&Tensor> = parts.iter().collect();
    Tensor::cat(&refs, 0)
}
