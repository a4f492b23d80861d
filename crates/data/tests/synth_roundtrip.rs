//! The reader reads back what `synth` wrote, and the G-buffers match independently computed analytic
//! values; the camera JSON round-trips through `render::Camera`.

mod common;

use common::Scratch;
use glam::{DVec2, DVec3, Vec3};
use lgaa_data::gobjaverse::{Object, ViewConfig};
use lgaa_data::synth::{self, Material, Part, Scene, Shape};
use lgaa_render::camera::Camera;

const SPHERE_R: f64 = 0.4;

/// The split-sum shading under the built-in environment, built once for all tests.
fn lighting() -> std::sync::Arc<synth::SplitSum> {
    synth::SplitSum::builtin().unwrap()
}

fn write_sphere_object(root: &std::path::Path, res: usize, ss: usize) -> Vec<Camera> {
    let scene = Scene {
        parts: vec![Part {
            shape: Shape::Sphere {
                centre: DVec3::ZERO,
                radius: SPHERE_R,
            },
            material: Material::solid(Vec3::new(0.8, 0.2, 0.1), 1.0, 0.3),
        }],
    };
    let cams = synth::object_cameras(11, res).unwrap();
    for (rel, bytes) in synth::encode_object(&scene, &cams, ss, &|b| lighting().shade(b)).unwrap() {
        let p = root.join("0/sphere").join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
    cams
}

/// Independent ray–sphere intersection (origin-centred): the nearest `t` or `None`.
fn sphere_hit(o: DVec3, d: DVec3) -> Option<f64> {
    let b = o.dot(d);
    let h = b * b - (o.length_squared() - SPHERE_R * SPHERE_R);
    (h >= 0.0).then(|| -b - h.sqrt())
}

#[test]
fn sphere_gbuffers_read_back_as_the_analytic_values() {
    let dir = Scratch::new("sphere");
    let res = 24;
    let cams = write_sphere_object(dir.path(), res, 1);
    let obj = Object::open(dir.path(), "0/sphere", &[0, 25, 30]).unwrap();
    for v in [0, 25, 30] {
        let view = obj
            .read_view(
                v,
                &ViewConfig {
                    resolution: res,
                    mr_srgb: false,
                },
            )
            .unwrap();
        let cam = &cams[v];
        let o = cam.centre();
        let forward = cam.r_cw.row(2);
        let (mut hits, mut worst_depth, mut worst_normal) = (0, 0.0f64, 0.0f64);
        for y in 0..res {
            for x in 0..res {
                let d = (cam.unproject(x as f64 + 0.5, y as f64 + 0.5, 1.0) - o).normalize();
                let a = view.alpha.get(x, y, 0);
                match sphere_hit(o, d) {
                    None => {
                        assert_eq!(a, 0.0, "view {v} pixel ({x},{y}): ray misses but alpha {a}")
                    }
                    Some(t) => {
                        assert_eq!(a, 1.0, "view {v} pixel ({x},{y}): ray hits but alpha {a}");
                        hits += 1;
                        let depth = t * d.dot(forward);
                        worst_depth =
                            worst_depth.max((view.depth.get(x, y, 0) as f64 - depth).abs());
                        let n = (o + t * d) / SPHERE_R;
                        let got = DVec3::new(
                            view.normal.get(x, y, 0) as f64,
                            view.normal.get(x, y, 1) as f64,
                            view.normal.get(x, y, 2) as f64,
                        );
                        worst_normal = worst_normal.max((got - n).abs().max_element());
                        assert_eq!(view.depth_mask.get(x, y, 0), 1.0);
                        assert_eq!(view.normal_mask.get(x, y, 0), 1.0);
                        let albedo = [
                            view.albedo.get(x, y, 0),
                            view.albedo.get(x, y, 1),
                            view.albedo.get(x, y, 2),
                        ];
                        for (g, e) in albedo.iter().zip([0.8, 0.2, 0.1]) {
                            assert!(
                                (g - e).abs() <= 0.5 / 255.0 + 1e-6,
                                "view {v} ({x},{y}) albedo {albedo:?}"
                            );
                        }
                        assert!((view.metallic.get(x, y, 0) - 1.0).abs() < 1e-6);
                        // The RGB is the split-sum shading of the exact G-buffer, sRGB-encoded.
                        let lin = |c: f32| lgaa_shading::srgb::decode_f32(c);
                        let batch = synth::ShadeBatch {
                            albedo: vec![[lin(0.8), lin(0.2), lin(0.1)]],
                            metallic: vec![1.0],
                            roughness: vec![0.3],
                            normal: vec![n.as_vec3().to_array()],
                            view: vec![(-d).as_vec3().to_array()],
                        };
                        let want = lighting().shade(&batch).unwrap()[0];
                        for k in 0..3 {
                            let (g, e) = (
                                view.rgb.get(x, y, k),
                                lgaa_shading::srgb::encode_f32(want[k]),
                            );
                            assert!(
                                (g - e).abs() <= 0.5 / 255.0 + 1e-4,
                                "view {v} ({x},{y}) rgb[{k}] {g} vs shaded {e}"
                            );
                        }
                        assert!((view.roughness.get(x, y, 0) - 0.3).abs() <= 0.5 / 255.0 + 1e-6);
                    }
                }
            }
        }
        assert!(hits > res * res / 10, "view {v}: only {hits} hit pixels");
        // f32 EXR: depth ≈ 2 needs ~1e-6; the normal is unit-renormalised f32.
        assert!(
            worst_depth < 1e-5,
            "view {v}: worst depth error {worst_depth}"
        );
        assert!(
            worst_normal < 1e-5,
            "view {v}: worst normal error {worst_normal}"
        );
    }
}

#[test]
fn downsampled_views_are_area_filtered_and_finite() {
    let dir = Scratch::new("resize");
    write_sphere_object(dir.path(), 32, 2);
    let obj = Object::open(dir.path(), "0/sphere", &[3]).unwrap();
    let full = obj
        .read_view(
            3,
            &ViewConfig {
                resolution: 32,
                mr_srgb: false,
            },
        )
        .unwrap();
    let half = obj
        .read_view(
            3,
            &ViewConfig {
                resolution: 16,
                mr_srgb: true,
            },
        )
        .unwrap();
    for y in 0..16 {
        for x in 0..16 {
            let box_mean = (0..4)
                .map(|k| full.alpha.get(2 * x + k % 2, 2 * y + k / 2, 0))
                .sum::<f32>()
                / 4.0;
            assert!(
                (half.alpha.get(x, y, 0) - box_mean).abs() < 1e-6,
                "alpha at ({x},{y})"
            );
            let a = half.alpha.get(x, y, 0);
            let n = half.normal.pixel(x, y);
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            assert!(
                (len - a).abs() < 1e-4,
                "|normal| = {len} should equal alpha {a} at ({x},{y})"
            );
            // sRGB-decoded roughness 0.3 → 0.3^2.2, re-masked.
            assert!(
                (half.roughness.get(x, y, 0) - a * 0.3f32.powf(2.2)).abs() < 5e-3,
                "roughness at ({x},{y})"
            );
        }
    }
    for img in [
        &half.rgb,
        &half.albedo,
        &half.normal,
        &half.depth,
        &half.metallic,
    ] {
        assert!(img.data.iter().all(|v| v.is_finite()));
    }
    assert!((half.camera.project(DVec3::ZERO).unwrap() - DVec2::new(8.0, 8.0)).length() < 1e-9);
}

#[test]
fn camera_json_round_trips_through_render_camera() {
    let cams = synth::object_cameras(5, 64).unwrap();
    for (v, cam) in cams.iter().enumerate() {
        let text = serde_json::to_string(&synth::camera_json(cam)).unwrap();
        let back = Camera::from_gobjaverse_json(&text, 64, 64).unwrap();
        let err = (back.r_cw - cam.r_cw)
            .to_cols_array()
            .iter()
            .chain((back.t_cw - cam.t_cw).to_array().iter())
            .fold(0.0f64, |m, x| m.max(x.abs()));
        assert!(err < 1e-12, "view {v}: pose differs by {err}");
        assert!((back.fx - cam.fx).abs() < 1e-9 && (back.fy - cam.fy).abs() < 1e-9);
        let c = back.project(DVec3::ZERO).unwrap();
        assert!(
            (c - DVec2::new(32.0, 32.0)).length() < 1e-9,
            "view {v}: centre projects to {c:?}"
        );
        let d = back.centre().length();
        assert!((1.4..=2.2).contains(&d), "view {v}: distance {d}");
    }
    // docs/facts.md §5 rings: 0–23 one elevation in 5–30°, 15° steps; 25 top, 26 bottom; 27–38 within ±5°.
    let elev = |c: &Camera| (c.centre().z / c.centre().length()).asin().to_degrees();
    let azim = |c: &Camera| c.centre().y.atan2(c.centre().x).to_degrees();
    assert!((5.0..=30.0).contains(&elev(&cams[0])));
    for v in 1..24 {
        assert!((elev(&cams[v]) - elev(&cams[0])).abs() < 1e-9);
        assert!(((azim(&cams[v]) - azim(&cams[v - 1])).rem_euclid(360.0) - 15.0).abs() < 1e-9);
    }
    assert!(elev(&cams[25]) > 89.999 && elev(&cams[26]) < -89.999);
    for v in 27..39 {
        assert!(elev(&cams[v]).abs() <= 5.0);
    }
    assert_eq!(cams[24], cams[0]);
    assert_eq!(cams[39], cams[27]);
}

#[test]
fn random_objects_fit_the_unit_cube_and_every_primitive_kind_renders() {
    let mut kinds = std::collections::HashSet::new();
    for s in 0..40 {
        let (scene, caption) = synth::random_object(s);
        let (lo, hi) = scene.bounds();
        assert!(
            lo.min_element() >= -0.5 && hi.max_element() <= 0.5,
            "object {s}: bounds {lo:?} {hi:?}"
        );
        assert!(!caption.is_empty());
        for p in &scene.parts {
            kinds.insert(std::mem::discriminant(&p.shape));
        }
    }
    assert_eq!(
        kinds.len(),
        4,
        "all four primitive kinds should appear in 40 objects"
    );
}

#[test]
fn torus_and_capsule_hits_lie_on_their_surfaces() {
    let rot = glam::DMat3::from_rotation_x(0.7);
    let shapes = [
        Shape::Torus {
            centre: DVec3::new(0.05, 0.0, 0.1),
            major: 0.3,
            minor: 0.1,
            rot,
        },
        Shape::Capsule {
            a: DVec3::new(-0.2, 0.1, 0.0),
            b: DVec3::new(0.25, -0.1, 0.1),
            radius: 0.12,
        },
        Shape::Box {
            centre: DVec3::ZERO,
            half: DVec3::new(0.2, 0.1, 0.3),
            rot,
        },
    ];
    let cam = Camera::orbit(0.3, 0.4, 1.8, synth::FOV, 32, 32).unwrap();
    for (k, s) in shapes.iter().enumerate() {
        let mut hits = 0;
        for y in 0..32 {
            for x in 0..32 {
                let o = cam.centre();
                let d = (cam.unproject(x as f64 + 0.5, y as f64 + 0.5, 1.0) - o).normalize();
                let Some((t, n)) = s.intersect(o, d) else {
                    continue;
                };
                hits += 1;
                let p = o + t * d;
                let dist = match *s {
                    Shape::Torus {
                        centre,
                        major,
                        minor,
                        rot,
                    } => {
                        let q = rot.transpose() * (p - centre);
                        ((q.x * q.x + q.y * q.y).sqrt() - major).hypot(q.z) - minor
                    }
                    Shape::Capsule { a, b, radius } => {
                        let h = ((p - a).dot(b - a) / (b - a).length_squared()).clamp(0.0, 1.0);
                        (p - a - h * (b - a)).length() - radius
                    }
                    Shape::Box { centre, half, rot } => {
                        let q = (rot.transpose() * (p - centre)).abs() - half;
                        q.max_element()
                    }
                    _ => unreachable!(),
                };
                assert!(
                    dist.abs() < 1e-9,
                    "shape {k} pixel ({x},{y}): hit is {dist} off the surface"
                );
                assert!(
                    (n.length() - 1.0).abs() < 1e-9 && n.dot(d) < 0.0,
                    "shape {k}: normal {n:?} must be unit and face the ray"
                );
            }
        }
        assert!(hits > 20, "shape {k}: {hits} hits");
    }
}

/// Every caption describes its scene part by part — shape, finish (roughness), material
/// (metallic) and colour words that match the part's own values — and over many objects every
/// word of the vocabulary is used.
#[test]
fn captions_name_each_parts_shape_colour_finish_and_material() {
    let words = synth::caption_words();
    let mut used = std::collections::HashSet::new();
    let mut singles = 0;
    for s in 0..300 {
        let (scene, caption) = synth::random_object(s);
        let parts: Vec<&str> = caption.split(" and a ").collect();
        assert_eq!(parts.len(), scene.parts.len(), "object {s}: `{caption}`");
        singles += (parts.len() == 1) as usize;
        for (text, part) in parts.iter().zip(&scene.parts) {
            let toks: Vec<&str> = text.trim_start_matches("a ").split(' ').collect();
            used.extend(toks.iter().map(|t| t.to_string()));
            let shape = *toks.last().unwrap();
            let want = match part.shape {
                Shape::Sphere { .. } => vec!["sphere"],
                Shape::Box { half, .. } if half.x == half.y && half.y == half.z => vec!["cube"],
                Shape::Box { .. } => vec!["box"],
                Shape::Torus { .. } => vec!["torus"],
                Shape::Capsule { .. } => vec!["capsule"],
            };
            assert!(
                want.contains(&shape),
                "object {s}: `{text}` for {:?}",
                part.shape
            );
            let m = &part.material;
            let stuff = toks[toks.len() - 2];
            assert_eq!(
                stuff == "metal",
                m.metallic == [1.0, 1.0],
                "object {s}: `{text}`"
            );
            assert!(stuff == "metal" || (stuff == "plastic" && m.metallic == [0.0, 0.0]));
            let rough = 0.5 * (m.roughness[0] + m.roughness[1]);
            match toks[0] {
                "glossy" => assert!(rough < 0.4, "object {s}: `{text}` roughness {rough}"),
                "matte" => assert!(rough > 0.6, "object {s}: `{text}` roughness {rough}"),
                f => panic!("object {s}: finish `{f}`"),
            }
            let palette = &words[1].1;
            let colour = |name: &str| {
                assert!(palette.contains(&name), "object {s}: colour `{name}`");
            };
            colour(toks[1]);
            match m.pattern {
                synth::Pattern::Solid => assert_eq!(toks.len(), 4, "`{text}`"),
                p => {
                    colour(toks[3]);
                    let word = if p == synth::Pattern::Checker {
                        "checkered"
                    } else {
                        "striped"
                    };
                    assert_eq!(toks[4], word, "`{text}`");
                    assert_ne!(m.colours[0], m.colours[1]);
                }
            }
        }
    }
    assert!(
        (150..=210).contains(&singles),
        "{singles} of 300 objects have one part (60% expected)"
    );
    for (kind, ws) in &words {
        for w in ws {
            assert!(
                used.contains(*w),
                "the {kind} word `{w}` never appears in 300 captions"
            );
        }
    }
}
