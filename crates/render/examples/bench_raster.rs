//! Timing of the CPU rasterizer: `cargo run --release -p lgaa-render --example bench_raster
//! [splats] [size] [views]`. Prints one machine-readable line per phase.

use lgaa_render::{backward_view, render_view, Camera, Splats, ViewGrads};
use std::time::Instant;

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let n = args.first().copied().unwrap_or(10_000);
    let size = args.get(1).copied().unwrap_or(256);
    let views = args.get(2).copied().unwrap_or(1);
    let channels = 8; // colour 3, albedo 3, metallic, roughness
                      // Deterministic pseudo-random splats in the object box (SplitMix64).
    let mut state = 0x1234_5678u64;
    let mut rnd = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut pos = vec![];
    let mut quat = vec![];
    let mut scale = vec![];
    let mut opac = vec![];
    let mut feat = vec![];
    for _ in 0..n {
        for _ in 0..3 {
            pos.push(rnd() - 0.5);
        }
        for _ in 0..4 {
            quat.push(rnd() * 2.0 - 1.0);
        }
        for _ in 0..2 {
            scale.push(0.005 + 0.03 * rnd());
        }
        opac.push(0.1 + 0.8 * rnd());
        for _ in 0..channels {
            feat.push(rnd());
        }
    }
    let splats = Splats::new(
        &pos,
        &quat,
        &scale,
        &opac,
        &feat,
        channels,
        &[1.0, 1.0, 1.0],
    )
    .expect("valid scene");
    let cams: Vec<Camera> = (0..views)
        .map(|v| Camera::orbit(0.3, v as f64 * 1.57, 2.0, 0.6911, size, size).expect("camera"))
        .collect();
    let threads = rayon::current_num_threads();
    for rep in 0..3 {
        let t0 = Instant::now();
        let fw: Vec<_> = cams.iter().map(|c| render_view(&splats, c)).collect();
        let t_fwd = t0.elapsed().as_secs_f64();
        let entries: usize = fw.iter().map(|(_, s)| s.bins.entries.len()).sum();
        let t1 = Instant::now();
        for (cam, (img, st)) in cams.iter().zip(&fw) {
            let ones_f = vec![1.0; img.features.len()];
            let ones = vec![1.0; img.alpha.len()];
            let ones3 = vec![1.0; img.normal_cam.len()];
            let g = ViewGrads {
                features: Some(&ones_f),
                alpha: Some(&ones),
                depth: Some(&ones),
                median_depth: None,
                normal_cam: None,
                normal_world: Some(&ones3),
                distortion: Some(&ones),
            };
            std::hint::black_box(backward_view(&splats, cam, st, &g));
        }
        let t_bwd = t1.elapsed().as_secs_f64();
        println!(
            "bench raster rep={rep} splats={n} size={size} views={views} channels={channels} threads={threads} entries={entries} forward_ms={:.1} backward_ms={:.1}",
            t_fwd * 1e3,
            t_bwd * 1e3
        );
    }
}
