//! The per-splat pixel box (`Projected::bounds`, `raster::hit_bounds`, and its rows
//! `HotSplat::rows`) and the per-row column span (`raster::Row::span`) are conservative: every pixel the exact per-pixel test (`eval_hit`)
//! accepts lies inside both, for ordinary, tiny, huge, grazing and near-camera splats. The loops
//! visit only the pixels inside, so this is what makes skipping the others exact.

mod common;

use common::*;
use lgaa_render::raster::{eval_hit, project, Plane, Row};
use lgaa_render::Splats;

fn check(label: &str, s: &Splats, cams: &[lgaa_render::Camera]) -> (usize, usize) {
    let (mut hits, mut inside_box, mut in_span) = (0, 0, 0);
    for cam in cams {
        for i in 0..s.len() {
            let Some(p) = project(s, i, cam) else {
                continue;
            };
            let b = p.bounds;
            let cols = (p.tiles[0] as usize * 16)..(p.tiles[1] as usize * 16).min(cam.width);
            let hot = p.hot(cam.height);
            let plane = Plane::new(&hot);
            let rows = hot.rows[0] as usize..hot.rows[1] as usize;
            for py in (p.tiles[2] as usize * 16)..(p.tiles[3] as usize * 16).min(cam.height) {
                let span = Row::new(&hot, &plane, py as f64 + 0.5).span(&hot, &plane, &cols);
                in_span += span.len();
                for px in cols.clone() {
                    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
                    let inside = x >= b[0] && x <= b[1] && y >= b[2] && y <= b[3];
                    inside_box += inside as usize;
                    if eval_hit(&p, x, y).is_some() {
                        hits += 1;
                        assert!(
                            inside,
                            "{label}: splat {i} hits pixel ({px}, {py}) outside its box {b:?}"
                        );
                        assert!(
                            rows.contains(&py),
                            "{label}: splat {i} hits pixel ({px}, {py}) outside its rows {rows:?}"
                        );
                        assert!(
                            span.contains(&px),
                            "{label}: splat {i} hits pixel ({px}, {py}) outside its row span \
                             {span:?}"
                        );
                    }
                }
            }
        }
    }
    println!("{label}: {hits} hits, {inside_box} pixels in the boxes, {in_span} in the spans");
    (hits, inside_box)
}

#[test]
fn hit_bounds_contain_every_pixel_the_exact_test_accepts() {
    let cams = [
        orbit(0.3, 0.2, 40, 36),
        orbit(-0.6, 2.0, 40, 36),
        orbit(1.2, 4.0, 33, 47),
    ];
    let mut total = (0, 0, 0);
    for (seed, scale, opacity) in [
        (1, (0.01, 0.08), (0.1, 0.9)),
        (2, (0.1, 0.6), (0.5, 1.0)),
        (3, (0.001, 0.02), (0.02, 0.99)),
        (4, (0.5, 3.0), (0.3, 1.0)), // large splats, many reaching behind the camera
        (5, (0.02, 0.2), (1.0, 50.0)), // opacity above 1 (accepted; a larger cut-off)
        (6, (1e-4, 1.0), (0.2, 1.0)), // needle-like: scales four decades apart
    ] {
        let p = random_scene(seed, 150, 3, scale, opacity);
        let (hits, inside) = check(&format!("seed {seed}"), &p.splats(), &cams);
        total.0 += hits;
        total.1 += inside;
    }
    // Splats at and across the near plane and edge-on: camera at distance 2.2 on +x-ish orbits.
    let mut p = random_scene(9, 60, 3, (0.05, 1.5), (0.3, 0.99));
    for (i, x) in p.positions.chunks_exact_mut(3).enumerate() {
        x[0] = 1.6 + 0.01 * i as f64;
    }
    let (hits, inside) = check("near camera", &p.splats(), &[orbit(0.0, 0.0, 40, 36)]);
    total.0 += hits;
    total.1 += inside;
    assert!(
        total.0 > 1000,
        "the scenes should hit many pixels, got {}",
        total.0
    );
    println!("hits {} of {} pixels inside the boxes", total.0, total.1);
}
