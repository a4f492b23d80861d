//! Texture refinement: on "MV images" rendered from a known albedo change, the change is recovered
//! inside the masks; texels that no masked view can see (decided here from the geometry: the
//! point faces away from every camera or projects outside every mask) are bit-identical before
//! and after; a view whose mask disagrees with its image is skipped and reported.

mod common;

use glam::DVec3;
use image::RgbImage;
use lgaa_autodiff::Var;
use lgaa_mesh::bake::cover_texels;
use lgaa_mesh::raster::{interpolate, rasterize, texture};
use lgaa_mesh::refine::{self, RefineLight, RefineSettings, RefineTarget};
use lgaa_mesh::uv::{self, vertex_normals, UvSettings};
use lgaa_render::Camera;
use lgaa_tensor::Tensor;

const N: usize = 128;
const SIZE: usize = 128;

fn cameras() -> Vec<Camera> {
    // The MV images' four cameras: elevation 15°, azimuths 0/90/180/270°, radius 2.
    [0.0f64, 90.0, 180.0, 270.0]
        .iter()
        .map(|&az| Camera::orbit(15f64.to_radians(), az.to_radians(), 2.0, 0.6911, SIZE, SIZE))
        .collect::<Result<_, _>>()
        .unwrap()
}

struct Scene {
    split: uv::SplitMesh,
    normals: Vec<DVec3>,
    atlas: uv::UvAtlas,
    mesh: lgaa_mesh::TriMesh,
}

fn scene() -> Scene {
    let mesh = common::icosphere_mesh(3, 0.4);
    let atlas = uv::unwrap(
        &mesh,
        &UvSettings {
            texture_size: N,
            ..UvSettings::default()
        },
    )
    .unwrap();
    let split = atlas.split_seams(&mesh);
    let vn = vertex_normals(&mesh.vertices, &mesh.faces);
    let normals = split.source.iter().map(|&s| vn[s as usize]).collect();
    Scene {
        split,
        normals,
        atlas,
        mesh,
    }
}

/// The albedo the targets show: grey, red on texels whose point has z > 0.1.
fn textures(s: &Scene, changed: bool) -> (RgbImage, RgbImage) {
    let cover = cover_texels(&s.atlas, N);
    let mut albedo = RgbImage::from_pixel(N as u32, N as u32, image::Rgb([128, 128, 128]));
    for (t, &f) in cover.face.iter().enumerate() {
        if f < 0 || !changed {
            continue;
        }
        let b = cover.bary[t];
        let p: DVec3 = (0..3)
            .map(|k| s.mesh.vertices[s.mesh.faces[f as usize][k] as usize] * b[k])
            .sum();
        if p.z > 0.1 {
            albedo.put_pixel((t % N) as u32, (t / N) as u32, image::Rgb([200, 60, 60]));
        }
    }
    let mr = RgbImage::from_pixel(N as u32, N as u32, image::Rgb([255, 153, 51]));
    (albedo, mr)
}

/// Unshaded "MV images": the sRGB albedo sampled through the mesh's uvs where `alpha_of` is
/// positive, white background elsewhere.
fn targets(
    s: &Scene,
    albedo: &RgbImage,
    alpha_of: impl Fn(usize, usize) -> f32,
) -> Vec<RefineTarget> {
    let cams = cameras();
    let nv = s.split.positions.len();
    let pos = Tensor::from_vec(
        s.split
            .positions
            .iter()
            .flat_map(|p| p.to_array())
            .collect::<Vec<f64>>(),
        &[nv, 3],
    )
    .unwrap();
    let rast = std::sync::Arc::new(rasterize(&pos, &s.split.faces, &cams).unwrap());
    let uv_attr = Tensor::from_vec(
        s.split
            .uvs
            .iter()
            .flat_map(|u| [u.x, u.y])
            .collect::<Vec<f64>>(),
        &[nv, 2],
    )
    .unwrap();
    let uvs = interpolate(
        &Var::constant(uv_attr),
        &Var::constant(pos),
        &s.split.faces,
        &rast,
        &cams,
    )
    .unwrap();
    let tex: Vec<f64> = (0..3)
        .flat_map(|c| albedo.pixels().map(move |p| p.0[c] as f64 / 255.0))
        .collect();
    let img = texture(
        &Var::constant(Tensor::from_vec(tex, &[3, N, N]).unwrap()),
        &uvs,
    )
    .unwrap()
    .value()
    .to_vec_f64()
    .unwrap();
    let hw = SIZE * SIZE;
    cams.iter()
        .enumerate()
        .map(|(v, cam)| {
            let mut image = vec![1f32; 3 * hw];
            let mut alpha = vec![0f32; hw];
            for i in 0..hw {
                // Pixels outside the mask show background, so the image agrees with its mask.
                if rast.tri_id[v * hw + i] >= 0 && alpha_of(v, i) > 0.0 {
                    for c in 0..3 {
                        image[c * hw + i] = img[(v * 3 + c) * hw + i] as f32;
                    }
                    alpha[i] = alpha_of(v, i);
                }
            }
            RefineTarget {
                camera: *cam,
                image,
                alpha,
                background: [1.0; 3],
            }
        })
        .collect()
}

#[test]
fn a_known_albedo_change_is_recovered_inside_the_masks() {
    let s = scene();
    let (target_albedo, mr) = textures(&s, true);
    let (start, _) = textures(&s, false);
    let t = targets(&s, &target_albedo, |_, _| 1.0);
    let settings = RefineSettings {
        steps: 150,
        lr: 0.05,
        light: RefineLight::None,
        ..RefineSettings::default()
    };
    let out = refine::refine(&s.split, &s.normals, &start, &mr, &t, &settings, |_, _| {}).unwrap();
    let r = &out.report;
    eprintln!(
        "loss {:.5} → {:.5}, touched {}, masked {}, {:.2} s",
        r.loss[0],
        r.loss.last().unwrap(),
        r.touched_texels,
        r.masked_pixels,
        r.s
    );
    assert!(r.skipped_views.is_empty());
    assert!(
        r.loss.last().unwrap() < &(0.05 * r.loss[0]),
        "{:?}",
        &r.loss[..5]
    );
    // Over texels a camera sees head-on (well inside the views), the recovered albedo is the
    // target's.
    let cover = cover_texels(&s.atlas, N);
    let cams = cameras();
    let (mut err, mut k) = (0.0, 0usize);
    for (ti, &f) in cover.face.iter().enumerate() {
        if f < 0 {
            continue;
        }
        let b = cover.bary[ti];
        let p: DVec3 = (0..3)
            .map(|j| s.mesh.vertices[s.mesh.faces[f as usize][j] as usize] * b[j])
            .sum();
        let seen = cams
            .iter()
            .any(|c| p.normalize().dot((c.centre() - p).normalize()) > 0.5);
        // Texels at the red/grey border mix through bilinear sampling; leave them out.
        if !seen || (p.z - 0.1).abs() < 0.03 {
            continue;
        }
        let (x, y) = ((ti % N) as u32, (ti / N) as u32);
        let a = out.albedo.get_pixel(x, y).0;
        let want = target_albedo.get_pixel(x, y).0;
        err += (0..3)
            .map(|c| (a[c] as f64 - want[c] as f64).abs())
            .sum::<f64>()
            / 3.0;
        k += 1;
    }
    let mean = err / k as f64;
    eprintln!("recovered albedo: mean abs error {mean:.2}/255 over {k} texels");
    assert!(k > 1000 && mean < 4.0, "{mean}/255 over {k}");
}

#[test]
fn texels_no_masked_view_sees_are_bit_identical_and_bad_views_are_skipped() {
    check_invariants(&RefineSettings {
        steps: 30,
        lr: 0.05,
        light: RefineLight::Uniform,
        ..RefineSettings::default()
    });
}

#[test]
fn the_lpips_term_keeps_the_invariants_too() {
    // LPIPS sees whole images; outside the mask they are the MV image's own pixels, so nothing
    // reaches a texel no masked pixel samples (needs `lgaa weights lpips`, which CI runs).
    check_invariants(&RefineSettings {
        steps: 8,
        lr: 0.05,
        light: RefineLight::None,
        lpips_weight: 0.1,
        ..RefineSettings::default()
    });
}

fn check_invariants(settings: &RefineSettings) {
    let s = scene();
    let (target_albedo, mr) = textures(&s, true);
    let (start, _) = textures(&s, false);
    // Masks: only the left half of each image.
    let mask = |_v: usize, i: usize| if i % SIZE < SIZE / 2 { 1.0 } else { 0.0 };
    let mut t = targets(&s, &target_albedo, mask);
    // View 3's image shows nothing: its mask cannot match, so it must be skipped.
    t[3].image.fill(1.0);
    let out = refine::refine(&s.split, &s.normals, &start, &mr, &t, settings, |_, _| {}).unwrap();
    let r = &out.report;
    assert_eq!(r.skipped_views.len(), 1, "{:?}", r.skipped_views);
    assert_eq!(r.skipped_views[0].0, 3);

    // From the geometry: a texel's point can be in a used view's mask only if it faces that
    // camera and projects into the mask's half (one pixel of slack).
    let cover = cover_texels(&s.atlas, N);
    let cams = cameras();
    let mut maybe = vec![false; N * N];
    for (ti, &f) in cover.face.iter().enumerate() {
        if f < 0 {
            continue;
        }
        let b = cover.bary[ti];
        let p: DVec3 = (0..3)
            .map(|j| s.mesh.vertices[s.mesh.faces[f as usize][j] as usize] * b[j])
            .sum();
        maybe[ti] = cams[..3].iter().any(|c| {
            let facing = p.normalize().dot(c.centre() - p) > -1e-3;
            let x = c.project(p).map(|q| q.x).unwrap_or(f64::INFINITY);
            facing && x < (SIZE / 2) as f64 + 1.0
        });
    }
    // Bilinear taps reach one texel around a sampled uv: texels with no "maybe" texel in their
    // 5×5 neighbourhood cannot change.
    let (mut fixed, mut changed_outside) = (0, vec![]);
    for y in 0..N {
        for x in 0..N {
            let near = (y.saturating_sub(2)..(y + 3).min(N))
                .any(|yy| (x.saturating_sub(2)..(x + 3).min(N)).any(|xx| maybe[yy * N + xx]));
            if near {
                continue;
            }
            fixed += 1;
            let (a0, a1) = (
                start.get_pixel(x as u32, y as u32),
                out.albedo.get_pixel(x as u32, y as u32),
            );
            let (m0, m1) = (
                mr.get_pixel(x as u32, y as u32),
                out.mr.get_pixel(x as u32, y as u32),
            );
            if a0 != a1 || m0 != m1 {
                changed_outside.push((x, y));
            }
        }
    }
    assert!(
        fixed > 2000,
        "only {fixed} texels outside every mask: the test would not see much"
    );
    assert!(
        changed_outside.is_empty(),
        "{} texels changed outside, e.g. {:?}",
        changed_outside.len(),
        &changed_outside[..changed_outside.len().min(5)]
    );
    // And something inside did change.
    let changed = (0..N * N)
        .filter(|&i| {
            start.get_pixel((i % N) as u32, (i / N) as u32)
                != out.albedo.get_pixel((i % N) as u32, (i / N) as u32)
        })
        .count();
    assert!(changed > 200, "{changed}");
}

#[test]
fn bad_refine_inputs_are_named() {
    let s = scene();
    let (albedo, mr) = textures(&s, false);
    let mut t = targets(&s, &albedo, |_, _| 1.0);
    let e = refine::refine(
        &s.split,
        &s.normals,
        &albedo,
        &mr,
        &[],
        &RefineSettings::default(),
        |_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no MV images"), "{e}");
    t[1].alpha.pop();
    let e = refine::refine(
        &s.split,
        &s.normals,
        &albedo,
        &mr,
        &t,
        &RefineSettings::default(),
        |_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("view 1"), "{e}");
    let bad = RefineSettings {
        lr: f64::NAN,
        ..RefineSettings::default()
    };
    let e = refine::refine(&s.split, &s.normals, &albedo, &mr, &t, &bad, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("refine.lr"), "{e}");
}

/// "MV images" shaded by `lgaa-shading` under an environment brighter from above (sRGB, white
/// background), from the true textures.
fn shaded_targets(s: &Scene, albedo: &RgbImage, mr: &RgbImage) -> Vec<RefineTarget> {
    let cams = cameras();
    let nv = s.split.positions.len();
    let pos = Tensor::from_vec(
        s.split
            .positions
            .iter()
            .flat_map(|p| p.to_array())
            .collect::<Vec<f64>>(),
        &[nv, 3],
    )
    .unwrap();
    let rast = std::sync::Arc::new(rasterize(&pos, &s.split.faces, &cams).unwrap());
    let attr = |d: Vec<f64>, c: usize| Var::constant(Tensor::from_vec(d, &[nv, c]).unwrap());
    let pv = Var::constant(pos);
    let uvs = interpolate(
        &attr(s.split.uvs.iter().flat_map(|u| [u.x, u.y]).collect(), 2),
        &pv,
        &s.split.faces,
        &rast,
        &cams,
    )
    .unwrap();
    let nrm = interpolate(
        &attr(s.normals.iter().flat_map(|n| n.to_array()).collect(), 3),
        &pv,
        &s.split.faces,
        &rast,
        &cams,
    )
    .unwrap();
    let planes = |img: &RgbImage, ch: &[usize]| -> Vec<f64> {
        ch.iter()
            .flat_map(|&c| img.pixels().map(move |p| p.0[c] as f64 / 255.0))
            .collect()
    };
    let sample = |d: Vec<f64>, c: usize| {
        texture(
            &Var::constant(Tensor::from_vec(d, &[c, N, N]).unwrap()),
            &uvs,
        )
        .unwrap()
    };
    let alb = sample(planes(albedo, &[0, 1, 2]), 3);
    let rm = sample(planes(mr, &[1, 2]), 2);
    let hw = SIZE * SIZE;
    let mut view = vec![0f64; cams.len() * 3 * hw];
    for (v, cam) in cams.iter().enumerate() {
        for i in 0..hw {
            let (x, y) = ((i % SIZE) as f64 + 0.5, (i / SIZE) as f64 + 0.5);
            let d = (cam.centre() - cam.unproject(x, y, 1.0)).normalize();
            for c in 0..3 {
                view[(v * 3 + c) * hw + i] = d[c];
            }
        }
    }
    // Background pixels have no normal; any unit vector will do there (the test masks them out).
    let mut nrm = nrm.value().to_vec_f64().unwrap();
    for (k, n) in nrm.iter_mut().enumerate() {
        let (v, i) = (k / (3 * hw), k % hw);
        if rast.tri_id[v * hw + i] < 0 {
            *n = view[k];
        }
    }
    let nrm = Var::constant(Tensor::from_vec(nrm, &[cams.len(), 3, SIZE, SIZE]).unwrap());
    let view = Var::constant(Tensor::from_vec(view, &[cams.len(), 3, SIZE, SIZE]).unwrap());
    // Radiance 0.3 + 1.2·max(0, up) in the environment's y-up frame: light from above.
    let cube = lgaa_shading::CubeMap::from_fn(32, 3, |d, out| out.fill(0.3 + 1.2 * d[1].max(0.0)));
    let env = lgaa_shading::EnvLight::from_cube(
        &cube,
        &lgaa_shading::EnvOptions {
            resolution: 32,
            min_resolution: 8,
            dtype: lgaa_tensor::DType::F64,
            ..lgaa_shading::EnvOptions::default()
        },
    )
    .unwrap();
    let g = lgaa_shading::GBuffer {
        albedo: lgaa_shading::srgb_decode(&alb).unwrap(),
        roughness: rm.narrow(1, 0, 1).unwrap(),
        metallic: rm.narrow(1, 1, 1).unwrap(),
        normal: nrm,
        view_dir: view,
        alpha: None,
        occlusion: None,
        indirect: None,
    };
    let lut = lgaa_shading::BrdfLut::global();
    let rgb = lgaa_shading::shade_srgb(&g, &env, &lut, [1.0; 3])
        .unwrap()
        .value()
        .to_vec_f64()
        .unwrap();
    cams.iter()
        .enumerate()
        .map(|(v, cam)| {
            let mut image = vec![1f32; 3 * hw];
            let mut alpha = vec![0f32; hw];
            for i in 0..hw {
                if rast.tri_id[v * hw + i] >= 0 {
                    alpha[i] = 1.0;
                    for c in 0..3 {
                        image[c * hw + i] = rgb[(v * 3 + c) * hw + i] as f32;
                    }
                }
            }
            RefineTarget {
                camera: *cam,
                image,
                alpha,
                background: [1.0; 3],
            }
        })
        .collect()
}

#[test]
fn recovering_the_light_explains_images_a_white_environment_cannot() {
    // Starting from the true textures, images lit from above: under uniform white light the only
    // way to lower the loss is to paint the lighting into the textures; recovering the environment
    // reaches a much lower loss.
    let s = scene();
    let (albedo, mr) = textures(&s, true);
    let t = shaded_targets(&s, &albedo, &mr);
    let run = |light| {
        let settings = RefineSettings {
            steps: 40,
            lr: 0.02,
            light,
            ..RefineSettings::default()
        };
        refine::refine(&s.split, &s.normals, &albedo, &mr, &t, &settings, |_, _| {}).unwrap()
    };
    let uniform = run(RefineLight::Uniform);
    let recover = run(RefineLight::Recover);
    let (lu, lr) = (
        *uniform.report.loss.last().unwrap(),
        *recover.report.loss.last().unwrap(),
    );
    let env = recover.report.recovered_env_mean.unwrap();
    eprintln!(
        "final loss: uniform {lu:.5} (from {:.5}), recover {lr:.5} (from {:.5}); recovered mean \
         radiance {env:?}",
        uniform.report.loss[0], recover.report.loss[0]
    );
    assert_eq!(
        uniform.report.loss[0], recover.report.loss[0],
        "both start under white light"
    );
    assert!(lr < 0.5 * lu, "recover {lr} vs uniform {lu}");
    assert!(uniform.report.recovered_env_mean.is_none());
}
