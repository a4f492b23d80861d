//! Closed-form cases: a fronto-parallel splat's alpha profile, and a plane tiled with splats
//! rendering the plane's exact depth and normal.

use glam::{DMat3, DQuat, DVec3};
use lgaa_render::{render_view, Camera, Splats};

#[test]
fn fronto_parallel_splat_alpha_is_opacity_times_gaussian_of_splat_coordinates() {
    // Camera at the origin looking along +z; splat at depth 3, rotated by θ about the view axis,
    // anisotropic scales. Its σ is 4.8 px and 8 px, so the screen-space low-pass never wins
    // (ρ3d ≤ ρ2d everywhere when s ≥ z / (fx·√2)).
    let (fx, z, o) = (40.0, 3.0, 0.8);
    let cam = Camera::new(DMat3::IDENTITY, DVec3::ZERO, fx, fx, 32.0, 24.0, 64, 48).unwrap();
    let theta: f64 = 0.6;
    let (su, sv) = (0.36, 0.6);
    let q = [(theta / 2.0).cos(), 0.0, 0.0, (theta / 2.0).sin()];
    let s = Splats::new(&[0.0, 0.0, z], &q, &[su, sv], &[o], &[1.0], 1, &[]).unwrap();
    let (img, _) = render_view(&s, &cam);
    let (mut worst, mut at) = (0.0f64, (0, 0, 0.0, 0.0));
    let mut lit = 0;
    for py in 0..48 {
        for px in 0..64 {
            // World point of the pixel centre's ray on the plane z = 3, in the splat's axes.
            let (xw, yw) = (
                (px as f64 + 0.5 - 32.0) / fx * z,
                (py as f64 + 0.5 - 24.0) / fx * z,
            );
            let u = (xw * theta.cos() + yw * theta.sin()) / su;
            let v = (-xw * theta.sin() + yw * theta.cos()) / sv;
            let a = o * (-0.5 * (u * u + v * v)).exp();
            let want = if a >= 1.0 / 255.0 { a } else { 0.0 };
            let got = img.alpha[py * 64 + px];
            if got > 0.0 {
                lit += 1;
                let i = py * 64 + px;
                assert!(
                    (img.depth[i] - z).abs() < 1e-12,
                    "pixel ({px},{py}): depth {} != {z}",
                    img.depth[i]
                );
                assert!(
                    (img.median_depth[i] - z).abs() < 1e-12,
                    "pixel ({px},{py}): median depth {}",
                    img.median_depth[i]
                );
                // The normal R[:,2] = +z is flipped to face the camera: (0, 0, −1), weighted by alpha.
                let n = [
                    img.normal_cam[i],
                    img.normal_cam[3072 + i],
                    img.normal_cam[2 * 3072 + i],
                ];
                assert!(
                    n[0].abs() < 1e-12 && n[1].abs() < 1e-12 && (n[2] + got).abs() < 1e-12,
                    "pixel ({px},{py}): normal {n:?}"
                );
                assert!(
                    img.distortion[i].abs() < 1e-15,
                    "one splat has no distortion"
                );
                assert!(
                    (img.features[i] - got).abs() < 1e-12,
                    "feature 1 blends to alpha"
                );
            }
            if (got - want).abs() > worst {
                worst = (got - want).abs();
                at = (px, py, got, want);
            }
        }
    }
    assert!(lit > 300, "the splat must light many pixels, lit {lit}");
    assert!(
        worst < 1e-12,
        "alpha at pixel ({}, {}): got {:.15e}, expected {:.15e}",
        at.0,
        at.1,
        at.2,
        at.3
    );
}

/// Renders a 17×17 grid of splats on the plane through the origin with normal `rot·z`, and checks
/// depth (to `depth_tol`), median depth, normals (exactly) and distortion where alpha > 0.95.
fn check_plane(cam: &Camera, rot: DQuat, depth_tol: f64, dist_tol: f64) {
    let (ex, ey, nrm) = (rot * DVec3::X, rot * DVec3::Y, rot * DVec3::Z);
    let (mut pos, mut quat, mut scale, mut opac) = (vec![], vec![], vec![], vec![]);
    let steps = 17;
    for i in 0..steps {
        for j in 0..steps {
            let (a, b) = (
                -0.4 + 0.8 * i as f64 / (steps - 1) as f64,
                -0.4 + 0.8 * j as f64 / (steps - 1) as f64,
            );
            pos.extend_from_slice(&(a * ex + b * ey).to_array());
            quat.extend_from_slice(&[rot.w, rot.x, rot.y, rot.z]);
            scale.extend_from_slice(&[0.09, 0.09]);
            opac.push(0.6);
        }
    }
    let n = opac.len();
    let s = Splats::new(&pos, &quat, &scale, &opac, &vec![0.0; n], 1, &[]).unwrap();
    let (img, _) = render_view(&s, cam);
    let (w, h) = (cam.width, cam.height);
    let hw = w * h;
    let n_cam = cam.r_cw * nrm;
    // The camera-facing normal points from the plane towards the camera centre.
    let facing = if n_cam.dot(cam.t_cw) < 0.0 {
        n_cam
    } else {
        -n_cam
    };
    let mut checked = 0;
    for py in 0..h {
        for px in 0..w {
            let i = py * w + px;
            let a = img.alpha[i];
            if a < 0.95 {
                continue;
            }
            checked += 1;
            let dir = DVec3::new(
                (px as f64 + 0.5 - cam.cx) / cam.fx,
                (py as f64 + 0.5 - cam.cy) / cam.fy,
                1.0,
            );
            let z = n_cam.dot(cam.t_cw) / n_cam.dot(dir);
            assert!(
                (img.depth[i] - z).abs() < depth_tol,
                "pixel ({px},{py}): expected depth {} vs plane {z}",
                img.depth[i]
            );
            assert!(
                (img.median_depth[i] - z).abs() < depth_tol,
                "pixel ({px},{py}): median depth {} vs plane {z}",
                img.median_depth[i]
            );
            let nc = DVec3::new(
                img.normal_cam[i],
                img.normal_cam[hw + i],
                img.normal_cam[2 * hw + i],
            ) / a;
            let nw = DVec3::new(
                img.normal_world[i],
                img.normal_world[hw + i],
                img.normal_world[2 * hw + i],
            ) / a;
            assert!(
                (nc - facing).length() < 1e-9,
                "pixel ({px},{py}): camera normal {nc:?} vs {facing:?}"
            );
            assert!(
                (nw - cam.r_cw.transpose() * facing).length() < 1e-9,
                "pixel ({px},{py}): world normal {nw:?}"
            );
            assert!(
                img.distortion[i].abs() < dist_tol,
                "pixel ({px},{py}): distortion {}",
                img.distortion[i]
            );
        }
    }
    assert!(
        checked > 200,
        "the plane must cover many pixels with alpha > 0.95, got {checked}"
    );
}

#[test]
fn fronto_parallel_plane_of_splats_renders_its_exact_depth_and_normal() {
    // Normal along the optical axis, generic in-plane rotation; off-axis splats see perspective.
    let cam = Camera::orbit(0.35, 0.7, 2.2, 0.7, 48, 40).unwrap();
    let axis = cam.r_cw.transpose() * DVec3::Z;
    let rot = DQuat::from_axis_angle(axis, 0.4) * DQuat::from_rotation_arc(DVec3::Z, axis);
    check_plane(&cam, rot, 1e-9, 1e-12);
}

#[test]
fn tilted_plane_of_splats_renders_its_depth_and_exact_normal() {
    // Tilted ~25°. Where the screen-space low-pass wins (a small neighbourhood of each splat's
    // bounding-box centre, which under perspective is not the projection of its position), the
    // official rule takes the splat's centre depth `Tw.z`: the depth is then off by the plane's
    // depth change over that neighbourhood (up to ≈ 5e-4 here, 0.03 %); normals stay exact.
    let cam = Camera::orbit(0.35, 0.7, 2.2, 0.7, 48, 40).unwrap();
    let nrm = (cam.centre().normalize() + DVec3::new(0.3, -0.2, 0.1)).normalize();
    let rot = DQuat::from_axis_angle(nrm, 0.4) * DQuat::from_rotation_arc(DVec3::Z, nrm);
    check_plane(&cam, rot, 2e-3, 1e-5);
}
