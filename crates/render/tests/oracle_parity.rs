//! The tiled renderer against the dense oracle (every pixel × every splat, written independently):
//! forward images, and the analytic backward against the oracle's exact dual-number derivatives.

mod common;

use common::*;
use lgaa_render::oracle::{self, Dual, Images};
use lgaa_render::raster::{eval_hit, project};
use lgaa_render::{backward_view, render_view, Camera, ViewGrads, ViewImages};

fn flat<R: Copy>(i: &Images<R>) -> Vec<Vec<R>> {
    vec![
        i.features.clone(),
        i.alpha.clone(),
        i.depth.clone(),
        i.median_depth.clone(),
        i.normal_cam.clone(),
        i.normal_world.clone(),
        i.distortion.clone(),
    ]
}

fn flat_tiled(i: &ViewImages) -> Vec<Vec<f64>> {
    vec![
        i.features.clone(),
        i.alpha.clone(),
        i.depth.clone(),
        i.median_depth.clone(),
        i.normal_cam.clone(),
        i.normal_world.clone(),
        i.distortion.clone(),
    ]
}

const NAMES: [&str; 7] = [
    "features",
    "alpha",
    "depth",
    "median_depth",
    "normal_cam",
    "normal_world",
    "distortion",
];

/// Which regimes a scene exercised: (3D-branch hits, low-pass hits, clamped hits, pixels that
/// stopped early), so the parity tests can prove they cover every branch.
#[derive(Default, Debug, Clone, Copy)]
struct Coverage {
    splat_branch: usize,
    low_pass: usize,
    clamped: usize,
    early_stop: usize,
}

fn coverage(
    splats: &lgaa_render::Splats,
    state: &lgaa_render::ViewState,
    cam: &Camera,
) -> Coverage {
    let mut c = Coverage::default();
    let (w, h) = (cam.width, cam.height);
    for py in 0..h {
        for px in 0..w {
            let t = (px / 16) + (py / 16) * state.bins.tiles_x;
            let st = &state.pixels[py * w + px];
            let mut hits_after = 0;
            for (j, si) in state.tile_splats(t).enumerate() {
                let Some(sp) = project(splats, si, cam) else {
                    continue;
                };
                let Some(hit) = eval_hit(&sp, px as f64 + 0.5, py as f64 + 0.5) else {
                    continue;
                };
                if j as u32 >= st.n_contrib {
                    hits_after += 1;
                    continue;
                }
                if hit.low_pass {
                    c.low_pass += 1;
                } else {
                    c.splat_branch += 1;
                }
                c.clamped += hit.clamped as usize;
            }
            c.early_stop += (hits_after > 0) as usize;
        }
    }
    c
}

fn check_scene(label: &str, p: &Params, cam: &Camera, seed: u64) -> Coverage {
    let splats = p.splats();
    let (img, state) = render_view(&splats, cam);
    let dense = oracle::render(&p.scene(), cam);
    for (k, (a, b)) in flat_tiled(&img).iter().zip(flat(&dense)).enumerate() {
        assert_close(
            &format!("{label}: forward {}", NAMES[k]),
            a,
            &b,
            1e-10,
            1e-10,
        );
    }
    let covered = img.alpha.iter().filter(|a| **a > 0.0).count();
    assert!(covered > 0, "{label}: the scene must cover some pixels");

    // Upstream gradients: random weights on every output.
    let mut r = Rng::new(seed);
    let weights: Vec<Vec<f64>> = flat_tiled(&img)
        .iter()
        .map(|o| o.iter().map(|_| r.uniform(-1.0, 1.0)).collect())
        .collect();
    let g = ViewGrads {
        features: Some(&weights[0]),
        alpha: Some(&weights[1]),
        depth: Some(&weights[2]),
        median_depth: Some(&weights[3]),
        normal_cam: Some(&weights[4]),
        normal_world: Some(&weights[5]),
        distortion: Some(&weights[6]),
    };
    let grads = backward_view(&splats, cam, &state, &g);
    let analytic: Vec<f64> = [
        &grads.positions,
        &grads.quaternions,
        &grads.scales,
        &grads.opacity,
        &grads.features,
        &grads.background,
    ]
    .iter()
    .flat_map(|v| v.iter().copied())
    .collect();
    let scene = p.scene();
    let reference: Vec<f64> = (0..scene.num_params())
        .map(|j| {
            let d: Images<Dual> = oracle::render(&scene.seeded(j), cam);
            flat(&d)
                .iter()
                .zip(&weights)
                .map(|(o, w)| o.iter().zip(w).map(|(x, w)| x.d * w).sum::<f64>())
                .sum()
        })
        .collect();
    assert_close(
        &format!("{label}: gradient (params flat: pos, quat, scale, opacity, features, bg)"),
        &analytic,
        &reference,
        1e-8,
        1e-8,
    );
    coverage(&splats, &state, cam)
}

#[test]
fn tiled_renderer_matches_dense_oracle_forward_and_backward_on_random_scenes() {
    let mut total = Coverage::default();
    for seed in 0..6u64 {
        let p = random_scene(100 + seed, 6, 4, (0.03, 0.25), (0.2, 0.995));
        let cam = orbit(0.3 * seed as f64 - 0.6, 0.9 * seed as f64, 37, 29);
        let c = check_scene(&format!("seed {seed}"), &p, &cam, seed);
        total.splat_branch += c.splat_branch;
        total.low_pass += c.low_pass;
    }
    assert!(
        total.splat_branch > 100 && total.low_pass > 100,
        "both ρ branches must be exercised: {total:?}"
    );
}

#[test]
fn dense_oracle_parity_holds_with_many_overlaps_clamp_and_early_stop() {
    // Opaque, overlapping splats: the 0.99 clamp and the T < 1e-4 early stop both happen. Opacities
    // up to 1.3 (accepted, see `Splats`) make `o·G > 0.99` over a good part of each splat.
    let mut p = random_scene(7, 12, 3, (0.15, 0.4), (0.9, 1.3));
    for q in p.positions.iter_mut() {
        *q *= 0.3;
    }
    let cam = orbit(0.2, 0.4, 20, 20);
    let c = check_scene("opaque pile", &p, &cam, 9);
    assert!(
        c.clamped > 10 && c.early_stop > 10,
        "the clamp and the early stop must be exercised: {c:?}"
    );
}

#[test]
fn dense_oracle_parity_holds_for_tiny_splats_in_the_low_pass_regime() {
    // Splats smaller than a pixel: the screen-space low-pass term wins almost everywhere.
    let p = random_scene(11, 8, 2, (0.001, 0.01), (0.3, 0.9));
    let cam = orbit(-0.2, 2.0, 24, 18);
    let c = check_scene("tiny splats", &p, &cam, 5);
    assert!(
        c.low_pass > 10 * c.splat_branch.max(1),
        "the low-pass branch must dominate: {c:?}"
    );
}
