use lgaa_render::{backward_view, render_view, Camera, Splats, ViewGrads};
fn main() {
    let mut state = 0x42u64;
    let mut rnd = move || { state = state.wrapping_add(0x9E37_79B9_7F4A_7C15); let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9); z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64 };
    let mut h: u64 = 0xcbf29ce484222325;
    fn mix(h: &mut u64, v: &[f64]) { for x in v { *h ^= x.to_bits(); *h = h.wrapping_mul(0x100000001b3); } }
    for (n, smin, smax, omax) in [(3000usize, 0.002, 0.02, 0.99), (500, 0.05, 0.4, 1.0), (200, 0.001, 3.0, 0.999)] {
        let (mut pos, mut quat, mut scale, mut opac, mut feat) = (vec![], vec![], vec![], vec![], vec![]);
        for _ in 0..n {
            for _ in 0..3 { pos.push(rnd() - 0.5); }
            for _ in 0..4 { quat.push(rnd() * 2.0 - 1.0); }
            for _ in 0..2 { scale.push(smin + (smax - smin) * rnd()); }
            opac.push(0.05 + (omax - 0.05) * rnd());
            for _ in 0..5 { feat.push(rnd()); }
        }
        let s = Splats::new(&pos, &quat, &scale, &opac, &feat, 5, &[0.3, 0.4, 0.5]).unwrap();
        for v in 0..3 {
            let cam = Camera::orbit(0.3 - 0.4 * v as f64, v as f64 * 2.0, 1.2 + 0.5 * v as f64, 0.7, 77, 45).unwrap();
            let (img, st) = render_view(&s, &cam);
            for x in [&img.features, &img.alpha, &img.depth, &img.median_depth, &img.normal_cam, &img.normal_world, &img.distortion] { mix(&mut h, x); }
            let g1: Vec<f64> = (0..img.features.len()).map(|_| rnd() - 0.5).collect();
            let g2: Vec<f64> = (0..img.alpha.len()).map(|_| rnd() - 0.5).collect();
            let g3: Vec<f64> = (0..img.normal_cam.len()).map(|_| rnd() - 0.5).collect();
            let g = ViewGrads { features: Some(&g1), alpha: Some(&g2), depth: Some(&g2), median_depth: Some(&g2), normal_cam: Some(&g3), normal_world: Some(&g3), distortion: Some(&g2) };
            let sg = backward_view(&s, &cam, &st, &img, &g);
            for x in [&sg.positions, &sg.quaternions, &sg.scales, &sg.opacity, &sg.features, &sg.background] { mix(&mut h, x); }
            println!("n={n} view={v} entries={} hash={h:016x}", st.bins.entries.len());
        }
    }
}
