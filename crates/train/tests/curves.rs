//! `loss.png` (plotters): the image decodes at its size, a curve's pixels sit where its values
//! fall on the log axis (computed here from the data's decades and the plotting area), the
//! legend and axis labels are drawn text, and different data give different images.

use lgaa_train::curve::{plot_training_curves, Curves, PALETTE, SMOOTHED};

fn constant(v: f64) -> Vec<(f64, f64)> {
    (1..=100).map(|s| (s as f64, v)).collect()
}

fn draw(
    c: &Curves,
    name: &str,
) -> (
    image::RgbImage,
    lgaa_train::curve::Panel,
    Option<lgaa_train::curve::Panel>,
) {
    let dir = std::env::temp_dir().join(format!("lgaa-curves-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    let (loss, val) = plot_training_curves(&p, c, 800, 500).unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    (img, loss, val)
}

/// Rows of column `x` within `tol` of row `y` holding colour `c`.
fn has(img: &image::RgbImage, x: i32, y: f64, tol: i32, c: [u8; 3]) -> bool {
    (-tol..=tol).any(|d| {
        let yy = y.round() as i32 + d;
        yy >= 0 && (yy as u32) < img.height() && img.get_pixel(x as u32, yy as u32).0 == c
    })
}

#[test]
fn curves_are_drawn_where_the_data_says_with_axes_and_a_legend() {
    let c = Curves {
        total: constant(0.05),
        parts: vec![("rgb_mse".into(), constant(0.002))],
        validation: vec![],
    };
    let (img, panel, val) = draw(&c, "a.png");
    assert_eq!(img.dimensions(), (800, 500));
    assert!(val.is_none());
    let first = *img.get_pixel(0, 0);
    assert!(img.pixels().any(|p| *p != first), "a single colour");
    // Decades around the data: log10 0.002 = −2.7 → −3, log10 0.05 = −1.3 → −1; steps 1–100.
    assert_eq!(panel.y, (-3.0, -1.0));
    assert_eq!(panel.x, (1.0, 100.0));
    let (l, t, r, b) = panel.area;
    let px = |s: f64| l as f64 + (s - 1.0) / 99.0 * (r - l) as f64;
    let py = |v: f64| t as f64 + (1.0 - (v.log10() + 3.0) / 2.0) * (b - t) as f64;
    let x = px(50.0).round() as i32;
    let part = [PALETTE[0].0, PALETTE[0].1, PALETTE[0].2];
    let smoothed = [SMOOTHED.0, SMOOTHED.1, SMOOTHED.2];
    assert!(
        has(&img, x, py(0.002), 2, part),
        "the part's curve at 0.002"
    );
    assert!(
        has(&img, x, py(0.05), 2, smoothed),
        "the smoothed total at 0.05"
    );
    // And nowhere else in that column: not at 0.02 or at 0.0012.
    assert!(!has(&img, x, py(0.02), 3, part) && !has(&img, x, py(0.0012), 3, part));
    assert!(!has(&img, x, py(0.01), 3, smoothed));
    // Tick labels left of the plotting area and the axis titles are text: dark pixels there.
    let dark = |x0: u32, x1: u32, y0: u32, y1: u32| {
        (x0..x1)
            .flat_map(|x| (y0..y1).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&v| v < 120))
            .count()
    };
    assert!(
        dark(0, l as u32 - 2, t as u32, b as u32) > 100,
        "y tick labels"
    );
    assert!(
        dark(l as u32, r as u32, b as u32 + 3, 500) > 50,
        "x tick labels and title"
    );
    // Another legend entry, other data: other pixels in the legend and in the plot.
    let c2 = Curves {
        total: constant(0.05),
        parts: vec![("a much longer part name".into(), constant(0.002))],
        validation: vec![],
    };
    let (img2, panel2, _) = draw(&c2, "b.png");
    assert_eq!(panel2, panel);
    let legend_diff = (r as u32 - 250..r as u32)
        .flat_map(|x| (t as u32..t as u32 + 80).map(move |y| (x, y)))
        .filter(|&(x, y)| img.get_pixel(x, y) != img2.get_pixel(x, y))
        .count();
    assert!(
        legend_diff > 20,
        "the legend shows the names: {legend_diff} pixels differ"
    );
    let c3 = Curves {
        total: constant(0.05),
        parts: vec![("rgb_mse".into(), constant(0.004))],
        validation: vec![],
    };
    let (img3, _, _) = draw(&c3, "c.png");
    assert_ne!(img.as_raw(), img3.as_raw());
}

#[test]
fn validation_metrics_get_a_panel_of_their_own() {
    let c = Curves {
        total: constant(0.05),
        parts: vec![],
        validation: vec![(
            "psnr".into(),
            vec![(10.0, 12.0), (50.0, 20.0), (100.0, 16.0)],
        )],
    };
    let (img, loss, val) = draw(&c, "v.png");
    let val = val.expect("a validation panel");
    assert!(val.area.1 > loss.area.3, "below the loss panel");
    // Linear axis padded by a tenth of the span: 12 − 0.8 … 20 + 0.8.
    assert!(
        (val.y.0 - 11.2).abs() < 1e-9 && (val.y.1 - 20.8).abs() < 1e-9,
        "{:?}",
        val.y
    );
    let (l, t, r, b) = val.area;
    let x = (l as f64 + 49.0 / 99.0 * (r - l) as f64).round() as i32;
    let y = t as f64 + (1.0 - (20.0 - 11.2) / 9.6) * (b - t) as f64;
    let c0 = PALETTE[3];
    assert!(
        has(&img, x, y, 3, [c0.0, c0.1, c0.2]),
        "the metric's marker at (50, 20)"
    );
}
