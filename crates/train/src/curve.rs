//! Loss curves as PNG: one polyline per series on a log-scale y axis, grid lines at powers of ten,
//! a colour swatch per series in the top-left corner (in series order; the legend's names are in
//! the JSON-lines metrics next to the image).

use lgaa_tensor::{Error, Result};
use std::path::Path;

const PALETTE: [[u8; 3]; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

pub fn plot_log_curves(
    path: &Path,
    series: &[(&str, Vec<(f64, f64)>)],
    width: u32,
    height: u32,
) -> Result<()> {
    let mut img = image::RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .filter(|p| p.1 > 0.0 && p.1.is_finite())
        .collect();
    if !pts.is_empty() {
        let (x0, x1) = pts
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.0), b.max(p.0))
            });
        let (y0, y1) = pts
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.1.log10()), b.max(p.1.log10()))
            });
        let (y0, y1) = (y0.floor(), y1.ceil().max(y0.floor() + 1.0));
        let m = 20.0;
        let (w, h) = (width as f64 - 2.0 * m, height as f64 - 2.0 * m);
        let px = |x: f64| m + (x - x0) / (x1 - x0).max(1e-12) * w;
        let py = |y: f64| m + (1.0 - (y.log10() - y0) / (y1 - y0)) * h;
        let mut put = |x: f64, y: f64, c: [u8; 3]| {
            if x >= 0.0 && y >= 0.0 && (x as u32) < width && (y as u32) < height {
                img.put_pixel(x as u32, y as u32, image::Rgb(c));
            }
        };
        for d in (y0 as i32)..=(y1 as i32) {
            let y = py(10f64.powi(d));
            for x in (m as u32)..(width - m as u32) {
                put(x as f64, y, [220, 220, 220]);
            }
        }
        for (si, (_, s)) in series.iter().enumerate() {
            let c = PALETTE[si % PALETTE.len()];
            for i in 0..10 {
                for j in 0..10 {
                    put(m + 4.0 + (si * 14) as f64 + i as f64, m + 4.0 + j as f64, c);
                }
            }
            let s: Vec<&(f64, f64)> = s.iter().filter(|p| p.1 > 0.0 && p.1.is_finite()).collect();
            for pair in s.windows(2) {
                let (ax, ay, bx, by) = (px(pair[0].0), py(pair[0].1), px(pair[1].0), py(pair[1].1));
                let n = ((bx - ax).abs().max((by - ay).abs()).ceil() as usize).max(1);
                for k in 0..=n {
                    let t = k as f64 / n as f64;
                    put(ax + t * (bx - ax), ay + t * (by - ay), c);
                }
            }
        }
    }
    img.save(path)
        .map_err(|e| Error::file(path.display(), e.to_string()))
}
