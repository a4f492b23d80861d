//! The renderer is deterministic: forward images and gradients are bit-identical for any rayon
//! thread count (per-entry gradient buffers reduced in a fixed tile order, no atomics).

mod common;

use common::*;
use lgaa_render::{backward_view, render_view, SplatGrads, ViewGrads, ViewImages};

fn run(threads: usize, p: &Params) -> (ViewImages, SplatGrads) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let s = p.splats();
        let cam = orbit(0.3, 1.1, 70, 45);
        let (img, st) = render_view(&s, &cam);
        let mut r = Rng::new(5);
        let gf: Vec<f64> = img.features.iter().map(|_| r.uniform(-1.0, 1.0)).collect();
        let ga: Vec<f64> = img.alpha.iter().map(|_| r.uniform(-1.0, 1.0)).collect();
        let gd: Vec<f64> = img.alpha.iter().map(|_| r.uniform(-1.0, 1.0)).collect();
        let gn: Vec<f64> = img
            .normal_cam
            .iter()
            .map(|_| r.uniform(-1.0, 1.0))
            .collect();
        let g = ViewGrads {
            features: Some(&gf),
            alpha: Some(&ga),
            depth: Some(&gd),
            median_depth: Some(&ga),
            normal_cam: None,
            normal_world: Some(&gn),
            distortion: Some(&gd),
        };
        let grads = backward_view(&s, &cam, &st, &g);
        (img, grads)
    })
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn forward_and_backward_are_bit_identical_for_any_thread_count() {
    let p = random_scene(21, 400, 3, (0.02, 0.2), (0.2, 0.99));
    let (i1, g1) = run(1, &p);
    for threads in [2, 3, 5] {
        let (i2, g2) = run(threads, &p);
        assert!(
            i1 == i2,
            "{threads} threads: forward images differ from 1 thread"
        );
        for (name, a, b) in [
            ("positions", &g1.positions, &g2.positions),
            ("quaternions", &g1.quaternions, &g2.quaternions),
            ("scales", &g1.scales, &g2.scales),
            ("opacity", &g1.opacity, &g2.opacity),
            ("features", &g1.features, &g2.features),
            ("background", &g1.background, &g2.background),
        ] {
            assert_eq!(
                bits(a),
                bits(b),
                "{threads} threads: {name} gradients differ from 1 thread"
            );
        }
    }
    assert!(
        g1.positions.iter().any(|g| *g != 0.0),
        "gradients must be non-trivial"
    );
}
