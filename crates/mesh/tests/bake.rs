//! Texture baking on an object whose material fields are known exactly: the splat sphere of
//! `lgaa_render::scenes::sphere` has albedo `(n + 1)/2` of its outward normal, metallic 0.2 and
//! roughness 0.6. Baked onto a UV-mapped sphere mesh and read back through the UVs at random
//! surface points, the textures must reproduce those fields; with the bottom camera removed, every
//! texel whose point no camera faces must hold the conservative prior byte for byte; points away
//! from the TSDF surface get the prior too.

mod common;

use glam::{DVec2, DVec3};
use image::RgbImage;
use lgaa_mesh::bake::{self, BakeSettings, PRIOR_ALBEDO, PRIOR_MR};
use lgaa_mesh::rig::{self, RigSettings};
use lgaa_mesh::uv::{self, UvSettings};
use lgaa_mesh::TriMesh;

const R: f64 = 0.35;

fn rig_settings(bottom: bool) -> RigSettings {
    RigSettings {
        azimuths: 8,
        size: 256,
        bottom,
        ..RigSettings::default()
    }
}

fn views(settings: &RigSettings) -> Vec<rig::RigView> {
    let asset = lgaa_render::scenes::sphere(65536, R);
    let splats = rig::prepare_splats(&asset, "sphere").unwrap();
    let cams = settings.cameras().unwrap();
    rig::render_views(&splats, &cams, settings, || {}).unwrap()
}

/// Bilinear lookup of an RGB8 texture at glTF uv, as a GLB viewer samples it (texel centres at
/// `(k + 0.5)/N`, clamp to edge), in [0, 1].
fn sample(img: &RgbImage, uv: DVec2) -> [f64; 3] {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (sx, sy) = (uv.x * w as f64 - 0.5, uv.y * h as f64 - 0.5);
    let (x0, y0) = (sx.floor(), sy.floor());
    let (fx, fy) = (sx - x0, sy - y0);
    let at = |x: i64, y: i64| {
        img.get_pixel(x.clamp(0, w - 1) as u32, y.clamp(0, h - 1) as u32)
            .0
    };
    let mut out = [0.0; 3];
    for (dx, dy, wt) in [
        (0, 0, (1.0 - fx) * (1.0 - fy)),
        (1, 0, fx * (1.0 - fy)),
        (0, 1, (1.0 - fx) * fy),
        (1, 1, fx * fy),
    ] {
        let p = at(x0 as i64 + dx, y0 as i64 + dy);
        for c in 0..3 {
            out[c] += wt * p[c] as f64 / 255.0;
        }
    }
    out
}

/// Random points on the mesh's faces, each with its face and barycentrics (own sampler: face by
/// area, uniform in the triangle).
fn surface_points(m: &TriMesh, n: usize, seed: u64) -> Vec<(usize, [f64; 3])> {
    let areas: Vec<f64> = (0..m.faces.len())
        .map(|f| 0.5 * m.face_normal_unnormalised(f).length())
        .collect();
    let total: f64 = areas.iter().sum();
    let mut cdf = Vec::with_capacity(areas.len());
    let mut acc = 0.0;
    for a in &areas {
        acc += a / total;
        cdf.push(acc);
    }
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let f = cdf.partition_point(|&c| c < next()).min(areas.len() - 1);
            let (mut r1, mut r2) = (next(), next());
            if r1 + r2 > 1.0 {
                (r1, r2) = (1.0 - r1, 1.0 - r2);
            }
            (f, [1.0 - r1 - r2, r1, r2])
        })
        .collect()
}

fn point(m: &TriMesh, f: usize, b: [f64; 3]) -> DVec3 {
    (0..3)
        .map(|k| m.vertices[m.faces[f][k] as usize] * b[k])
        .sum()
}

fn uv_at(atlas: &uv::UvAtlas, f: usize, b: [f64; 3]) -> DVec2 {
    (0..3).map(|k| atlas.corner_uv[f][k] * b[k]).sum()
}

#[test]
fn baked_textures_reproduce_the_known_material_fields() {
    let settings = rig_settings(true);
    let views = views(&settings);
    let mesh = common::icosphere_mesh(4, R);
    let atlas = uv::unwrap(
        &mesh,
        &UvSettings {
            texture_size: 512,
            ..UvSettings::default()
        },
    )
    .unwrap();
    let baked = bake::bake(
        &mesh,
        &atlas,
        &views,
        Some(&mesh),
        512,
        &BakeSettings::default(),
    )
    .unwrap();
    eprintln!("{:?}", baked.report);
    assert!(baked.report.seen_fraction > 0.99, "{:?}", baked.report);
    assert_eq!(baked.report.new_surface_texels, 0);

    let pts = surface_points(&mesh, 20_000, 7);
    let (mut e_alb, mut e_met, mut e_rough, mut worst) = (0.0, 0.0, 0.0, (0.0, DVec3::ZERO));
    for &(f, b) in &pts {
        let p = point(&mesh, f, b);
        let uv = uv_at(&atlas, f, b);
        let n = p.normalize();
        let truth = [0, 1, 2].map(|c| 0.5 * (n[c] + 1.0));
        let a = sample(&baked.albedo, uv);
        let m = sample(&baked.mr, uv);
        let e = (0..3).map(|c| (a[c] - truth[c]).abs()).sum::<f64>() / 3.0;
        if e > worst.0 {
            worst = (e, p);
        }
        e_alb += e;
        e_rough += (m[1] - 0.6).abs();
        e_met += (m[2] - 0.2).abs();
    }
    let k = pts.len() as f64;
    let (e_alb, e_rough, e_met) = (e_alb / k, e_rough / k, e_met / k);
    eprintln!(
        "mean abs error: albedo {:.2}/255, roughness {e_rough:.4}, metallic {e_met:.4}; worst albedo \
         {:.1}/255 at {}",
        e_alb * 255.0,
        worst.0 * 255.0,
        worst.1
    );
    assert!(
        e_alb < 3.0 / 255.0,
        "albedo mean error {}/255",
        e_alb * 255.0
    );
    assert!(e_rough < 0.01 && e_met < 0.01, "{e_rough} {e_met}");
}

#[test]
fn texels_no_camera_faces_hold_the_prior_bytes_and_so_does_new_surface() {
    let settings = rig_settings(false);
    let views = views(&settings);
    let mesh = common::icosphere_mesh(4, R);
    let atlas = uv::unwrap(
        &mesh,
        &UvSettings {
            texture_size: 256,
            ..UvSettings::default()
        },
    )
    .unwrap();
    let cover = bake::cover_texels(&atlas, 256);
    let cams = settings.cameras().unwrap();
    // A texel's point that faces away from every camera (exact sphere normal) cannot be seen.
    let faced = |p: DVec3| cams.iter().any(|c| p.normalize().dot(c.centre() - p) > 0.0);

    let baked = bake::bake(
        &mesh,
        &atlas,
        &views,
        Some(&mesh),
        256,
        &BakeSettings::default(),
    )
    .unwrap();
    let mut hidden = 0;
    for (t, &f) in cover.face.iter().enumerate() {
        if f < 0 {
            continue;
        }
        let p = point(&mesh, f as usize, cover.bary[t]);
        let (x, y) = ((t % 256) as u32, (t / 256) as u32);
        if !faced(p) {
            hidden += 1;
            assert_eq!(
                baked.albedo.get_pixel(x, y).0,
                PRIOR_ALBEDO,
                "texel {t} at {p}"
            );
            assert_eq!(baked.mr.get_pixel(x, y).0, PRIOR_MR, "texel {t} at {p}");
            assert_eq!(baked.valid_mask.get_pixel(x, y).0, [0]);
        }
    }
    assert!(
        hidden > 100,
        "only {hidden} hidden texels: the test would not see much"
    );
    assert!(baked.report.unseen_texels >= hidden, "{:?}", baked.report);

    // New surface: with a "TSDF surface" that is only the upper half of the sphere, every texel
    // whose point is more than 0.016 from it gets the prior even where cameras see it.
    let upper: Vec<[u32; 3]> = mesh
        .faces
        .iter()
        .copied()
        .filter(|f| f.iter().all(|&i| mesh.vertices[i as usize].z >= 0.0))
        .collect();
    let cap = TriMesh::new(mesh.vertices.clone(), upper);
    let baked = bake::bake(
        &mesh,
        &atlas,
        &views,
        Some(&cap),
        256,
        &BakeSettings::default(),
    )
    .unwrap();
    let mut far = 0;
    for (t, &f) in cover.face.iter().enumerate() {
        if f < 0 {
            continue;
        }
        let p = point(&mesh, f as usize, cover.bary[t]);
        // The cap's boundary is the equator polygon, so the distance from lower points is at least
        // their height below it, minus the polygon's sag.
        if p.z < -0.02 {
            far += 1;
            let (x, y) = ((t % 256) as u32, (t / 256) as u32);
            assert_eq!(
                baked.albedo.get_pixel(x, y).0,
                PRIOR_ALBEDO,
                "texel {t} at {p}"
            );
            assert_eq!(baked.mr.get_pixel(x, y).0, PRIOR_MR);
        }
    }
    assert!(
        baked.report.new_surface_texels >= far && far > 1000,
        "{far} {:?}",
        baked.report
    );
}

#[test]
fn bad_bake_inputs_are_named() {
    let mesh = common::icosphere_mesh(2, R);
    let atlas = uv::unwrap(&mesh, &UvSettings::default()).unwrap();
    let e = bake::bake(&mesh, &atlas, &[], None, 256, &BakeSettings::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("no rig views"), "{e}");
    let views = views(&RigSettings {
        elevations_deg: vec![15.0],
        azimuths: 1,
        top: false,
        bottom: false,
        size: 32,
        ..RigSettings::default()
    });
    let e = bake::bake(&mesh, &atlas, &views, None, 300, &BakeSettings::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("300") && e.contains("power of two"), "{e}");
    let other = common::icosphere_mesh(1, R);
    let e = bake::bake(&other, &atlas, &views, None, 256, &BakeSettings::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("UV atlas"), "{e}");
    let bad = BakeSettings {
        visibility_eps: 0.0,
        ..BakeSettings::default()
    };
    let e = bake::bake(&mesh, &atlas, &views, None, 256, &bad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bake.visibility_eps"), "{e}");
}

#[test]
fn charts_smaller_than_a_texel_still_get_their_own_colour() {
    // A finely tessellated sphere with jittered vertices: noisy face normals cut Smart UV's axis
    // groups into many charts of a few faces, some smaller than a texel. Every surface point must
    // read its own colour back (no outliers from a neighbouring chart's texels).
    let settings = rig_settings(true);
    let views = views(&settings);
    let mut mesh = common::icosphere_mesh(5, R);
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    for v in &mut mesh.vertices {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let j = ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.004;
        *v *= 1.0 + j / R;
    }
    let atlas = uv::unwrap(
        &mesh,
        &UvSettings {
            texture_size: 256,
            ..UvSettings::default()
        },
    )
    .unwrap();
    let baked = bake::bake(
        &mesh,
        &atlas,
        &views,
        Some(&mesh),
        256,
        &BakeSettings::default(),
    )
    .unwrap();
    let mut errs: Vec<f64> = surface_points(&mesh, 20_000, 3)
        .iter()
        .map(|&(f, b)| {
            let p = point(&mesh, f, b);
            let n = p.normalize();
            let a = sample(&baked.albedo, uv_at(&atlas, f, b));
            (0..3)
                .map(|c| (a[c] - 0.5 * (n[c] + 1.0)).abs())
                .fold(0.0, f64::max)
        })
        .collect();
    errs.sort_by(f64::total_cmp);
    let q = |p: f64| errs[((errs.len() - 1) as f64 * p) as usize] * 255.0;
    eprintln!(
        "{} charts; albedo error per point: median {:.1}/255, 99.9th percentile {:.1}/255, max {:.1}/255",
        atlas.charts,
        q(0.5),
        q(0.999),
        q(1.0)
    );
    assert!(
        atlas.charts > 200,
        "{} charts: the case is not fragmented",
        atlas.charts
    );
    assert!(
        q(0.999) < 20.0 && q(1.0) < 30.0,
        "outliers: {:.1} {:.1}",
        q(0.999),
        q(1.0)
    );
}
