use lgaa_render::{backward_view, render_view, scenes, Camera, ViewGrads};
use std::time::Instant;
fn main() {
    let s = scenes::sphere(262_144, 0.5).to_splats(&[1.0, 1.0, 1.0]).unwrap();
    let cam = Camera::orbit(0.3, 0.0, 1.5, 39.6f64.to_radians(), 256, 256).unwrap();
    let (img, st) = render_view(&s, &cam);
    let g1 = vec![0.1; img.features.len()]; let g2 = vec![0.2; img.alpha.len()]; let g3 = vec![0.3; img.normal_cam.len()];
    let g = ViewGrads { features: Some(&g1), alpha: Some(&g2), depth: Some(&g2), median_depth: None, normal_cam: None, normal_world: Some(&g3), distortion: Some(&g2) };
    for _ in 0..6 {
        let t = Instant::now();
        std::hint::black_box(render_view(&s, &cam));
        let t1 = t.elapsed().as_secs_f64();
        std::hint::black_box(backward_view(&s, &cam, &st, &img, &g));
        println!("fwd {:.0} ms bwd {:.0} ms", t1 * 1e3, (t.elapsed().as_secs_f64() - t1) * 1e3);
    }
}
