//! `loss.png`: the training curves drawn with `plotters` on its bitmap backend. The top panel has
//! the total loss (raw, light) and its smoothed curve, and one curve per loss part, on a log-scale
//! y axis with labelled axes and a legend; validation metrics, when there are any, get a panel of
//! their own below (linear axis: PSNR in dB and IoU in [0, 1] are not losses).
//!
//! The text uses DejaVu Sans from the `dejavu` crate, registered with plotters' `ab_glyph`
//! backend: no system font is looked up, so the image is the same on a bare machine. The RGB
//! buffer is encoded by the `image` crate the project already uses for PNG.

use lgaa_tensor::{Error, Result};
use plotters::coord::combinators::IntoLogRange;
use plotters::prelude::*;
use std::path::Path;

/// The parts' colours, in order (validation metrics start at the fourth).
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];
/// The smoothed total's colour (black, drawn 2 px wide on top).
pub const SMOOTHED: RGBColor = RGBColor(0, 0, 0);
const RAW_TOTAL: RGBColor = RGBColor(190, 190, 190);

/// `(step, value)` pairs of one named curve.
pub type Series = (String, Vec<(f64, f64)>);

/// What `loss.png` shows.
#[derive(Clone, Debug, Default)]
pub struct Curves {
    /// The total loss per step.
    pub total: Vec<(f64, f64)>,
    /// Each loss part per step.
    pub parts: Vec<Series>,
    /// Each validation metric at the steps it was measured.
    pub validation: Vec<Series>,
}

/// Where a panel's data went: its plotting area in pixels (left, top, right, bottom, inclusive)
/// and the data ranges mapped onto it (`y` as log10 for the log panel), for tests to find a
/// value's pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    pub area: (i32, i32, i32, i32),
    pub x: (f64, f64),
    pub y: (f64, f64),
}

/// TensorBoard's smoothing: an exponential moving average with weight `w`, debiased at the start
/// so that the first values are not pulled towards 0.
pub fn smooth(v: &[(f64, f64)], w: f64) -> Vec<(f64, f64)> {
    let mut s = 0.0;
    v.iter()
        .enumerate()
        .map(|(i, &(x, y))| {
            s = w * s + (1.0 - w) * y;
            (x, s / (1.0 - w.powi(i as i32 + 1)))
        })
        .collect()
}

fn font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The font is a valid TTF inside the `dejavu` crate; if registering ever failed, the
        // text would be missing and the curve test (text pixels in the legend) would say so.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

fn positive(v: &[(f64, f64)]) -> impl Iterator<Item = (f64, f64)> + '_ {
    v.iter()
        .copied()
        .filter(|p| p.1 > 0.0 && p.1.is_finite() && p.0.is_finite())
}

fn draw_err<E: std::fmt::Debug>(path: &Path) -> impl Fn(E) -> Error + '_ {
    move |e| Error::file(path.display(), format!("drawing the curves: {e:?}"))
}

/// Draws `curves` into `path` (`width × height` PNG); returns the loss panel and, when drawn, the
/// validation panel.
pub fn plot_training_curves(
    path: &Path,
    curves: &Curves,
    width: u32,
    height: u32,
) -> Result<(Panel, Option<Panel>)> {
    font();
    let e = draw_err(path);
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    let panels = {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(&e)?;
        let val: Vec<&Series> = curves
            .validation
            .iter()
            .filter(|s| !s.1.is_empty())
            .collect();
        let (top, bottom) = if val.is_empty() {
            (root.clone(), None)
        } else {
            let (a, b) = root.split_vertically(height * 2 / 3);
            (a, Some(b))
        };
        let smoothed = smooth(&curves.total, 0.9);
        let mut all: Vec<(f64, f64)> = positive(&curves.total).collect();
        for (_, s) in &curves.parts {
            all.extend(positive(s));
        }
        let (x0, x1) = x_range(&all, &curves.total);
        let (ly0, ly1) = match all.iter().map(|p| p.1.log10()).fold(None, |r, v| match r {
            None => Some((v, v)),
            Some((a, b)) => Some((v.min(a), v.max(b))),
        }) {
            None => (-1.0, 0.0),
            Some((a, b)) => (a.floor(), b.ceil().max(a.floor() + 1.0)),
        };
        let mut chart = ChartBuilder::on(&top)
            .caption("training loss", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, (10f64.powf(ly0)..10f64.powf(ly1)).log_scale())
            .map_err(&e)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss (log scale)")
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(&e)?;
        let raw: Vec<(f64, f64)> = positive(&curves.total).collect();
        if !raw.is_empty() {
            chart
                .draw_series(LineSeries::new(raw, RAW_TOTAL))
                .map_err(&e)?
                .label("loss")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], RAW_TOTAL));
        }
        for (i, (name, s)) in curves.parts.iter().enumerate() {
            let pts: Vec<(f64, f64)> = positive(s).collect();
            if pts.is_empty() {
                continue;
            }
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(pts, c))
                .map_err(&e)?
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
        }
        let sm: Vec<(f64, f64)> = positive(&smoothed).collect();
        if !sm.is_empty() {
            chart
                .draw_series(LineSeries::new(sm, SMOOTHED.stroke_width(2)))
                .map_err(&e)?
                .label("loss (smoothed)")
                .legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], SMOOTHED.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 12))
            .draw()
            .map_err(&e)?;
        let (px, py) = chart.plotting_area().get_pixel_range();
        let loss_panel = Panel {
            area: (px.start, py.start, px.end - 1, py.end - 1),
            x: (x0, x1),
            y: (ly0, ly1),
        };
        let val_panel = match bottom {
            None => None,
            Some(area) => {
                let pts: Vec<(f64, f64)> = val
                    .iter()
                    .flat_map(|s| s.1.iter().copied())
                    .filter(|p| p.1.is_finite())
                    .collect();
                let (a, b) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |r, p| {
                    (r.0.min(p.1), r.1.max(p.1))
                });
                let (a, b) = if a.is_finite() { (a, b) } else { (0.0, 1.0) };
                let pad = ((b - a) * 0.1).max(1e-3);
                let (y0, y1) = (a - pad, b + pad);
                let mut chart = ChartBuilder::on(&area)
                    .caption("validation", ("sans-serif", 16))
                    .margin(10)
                    .x_label_area_size(36)
                    .y_label_area_size(64)
                    .build_cartesian_2d(x0..x1, y0..y1)
                    .map_err(&e)?;
                chart
                    .configure_mesh()
                    .x_desc("step")
                    .y_desc("value")
                    .label_style(("sans-serif", 13))
                    .draw()
                    .map_err(&e)?;
                for (i, (name, s)) in val.iter().map(|s| (&s.0, &s.1)).enumerate() {
                    let c = PALETTE[(i + 3) % PALETTE.len()];
                    let pts: Vec<(f64, f64)> =
                        s.iter().copied().filter(|p| p.1.is_finite()).collect();
                    // The markers first: plotters pairs legend entries with the labelled series
                    // only when every series drawn has a label or none after it.
                    chart
                        .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                        .map_err(&e)?;
                    chart
                        .draw_series(LineSeries::new(pts, c))
                        .map_err(&e)?
                        .label(name.as_str())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
                }
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperLeft)
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 12))
                    .draw()
                    .map_err(&e)?;
                let (px, py) = chart.plotting_area().get_pixel_range();
                Some(Panel {
                    area: (px.start, py.start, px.end - 1, py.end - 1),
                    x: (x0, x1),
                    y: (y0, y1),
                })
            }
        };
        root.present().map_err(&e)?;
        (loss_panel, val_panel)
    };
    let img = image::RgbImage::from_raw(width, height, buf)
        .ok_or_else(|| Error::file(path.display(), "curve buffer size"))?;
    img.save(path)
        .map_err(|e| Error::file(path.display(), e.to_string()))?;
    Ok(panels)
}

/// The steps' span (at least 1 wide, so a one-step run still has an axis).
fn x_range(pts: &[(f64, f64)], total: &[(f64, f64)]) -> (f64, f64) {
    let (a, b) = pts
        .iter()
        .chain(total)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |r, p| {
            (r.0.min(p.0), r.1.max(p.0))
        });
    if !a.is_finite() {
        (0.0, 1.0)
    } else if b - a < 1.0 {
        (a, a + 1.0)
    } else {
        (a, b)
    }
}
