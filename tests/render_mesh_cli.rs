//! `lgaa render-mesh` and `lgaa mesh export` end to end through the binary, on a textured box the
//! test builds (unequal sides, each face mapping the whole texture: a 16 × 16 albedo of 4 × 4
//! constant blocks, a uniform metallic-roughness texture):
//!
//! - alpha equals the rasterizer's coverage (`lgaa_mesh::raster::rasterize` on the same mesh and
//!   cameras) and, away from the box's silhouette, a ray-box intersection computed here;
//! - on pixels whose uv (from that intersection) lies inside one albedo block, the albedo PNG holds
//!   the block's bytes; metallic, roughness and depth are the texture's and the hit's;
//! - under a uniform environment `L` the shaded pixel is the split-sum closed form
//!   `L·(a·(1 − m) + F0·A + B)` with the box face's normal and the LUT at `(n·v, r)`;
//! - `--rotate-env θ` is the rotation of the world: the box turned by 90° about z, seen from
//!   cameras turned with it under the environment turned by `--rotate-env 90`, renders what the
//!   unturned scene renders (and `--rotate-env -90` does not);
//! - `mesh export` writes a GLB that the Khronos validator accepts (via tests/reference/check_glb.py)
//!   and that reads back as the OBJ's geometry with the textures;
//! - bad inputs fail naming the file and the fault.

use lgaa_mesh::obj::UvMesh;
use lgaa_mesh::TexturedMesh;
use lgaa_render::Camera;
use std::path::{Path, PathBuf};
use std::process::Command;

const LO: [f64; 3] = [-0.4, -0.35, -0.3];
const HI: [f64; 3] = [0.45, 0.4, 0.35];
const SIZE: usize = 48;
/// The mr texture: R 255, G roughness, B metallic.
const MR: [u8; 3] = [255, 140, 60];

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "lgaa-render-mesh-cli-{}-{name}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn lgaa(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(args)
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .expect("run lgaa")
}

fn block_colour(bx: usize, by: usize) -> [u8; 3] {
    [
        (30 + 55 * bx) as u8,
        (20 + 60 * by) as u8,
        (220 - 25 * (bx + by)) as u8,
    ]
}

/// The faces of the box: (axis, sign), with tangents `t1 = e_{axis+1}`, `t2 = n × t1`.
fn face_frame(axis: usize, sign: f64) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let mut n = [0.0; 3];
    n[axis] = sign;
    let mut t1 = [0.0; 3];
    t1[(axis + 1) % 3] = 1.0;
    let t2 = [
        n[1] * t1[2] - n[2] * t1[1],
        n[2] * t1[0] - n[0] * t1[2],
        n[0] * t1[1] - n[1] * t1[0],
    ];
    (n, t1, t2)
}

const FACES: [(usize, f64); 6] = [
    (0, -1.0),
    (0, 1.0),
    (1, -1.0),
    (1, 1.0),
    (2, -1.0),
    (2, 1.0),
];

/// The uv of face-local coordinates `(a, b)` in [−1, 1]²: `((a + 1)/2, (1 − b)/2)`.
fn face_uv(a: f64, b: f64) -> [f64; 2] {
    [(a + 1.0) / 2.0, (1.0 - b) / 2.0]
}

/// The box, optionally turned by 90° about z (`(x, y, z) ↦ (−y, x, z)`).
fn textured_box(turn: bool) -> TexturedMesh {
    let centre: Vec<f64> = (0..3).map(|k| (LO[k] + HI[k]) / 2.0).collect();
    let half: Vec<f64> = (0..3).map(|k| (HI[k] - LO[k]) / 2.0).collect();
    let rot = |p: [f64; 3]| if turn { [-p[1], p[0], p[2]] } else { p };
    let mut m = TexturedMesh {
        positions: vec![],
        normals: vec![],
        uvs: vec![],
        faces: vec![],
        albedo: image::RgbImage::from_fn(16, 16, |x, y| {
            image::Rgb(block_colour(x as usize / 4, y as usize / 4))
        }),
        mr: image::RgbImage::from_pixel(4, 4, image::Rgb(MR)),
    };
    for (axis, sign) in FACES {
        let (n, t1, t2) = face_frame(axis, sign);
        let base = m.positions.len() as u32;
        for (a, b) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let p: [f64; 3] = std::array::from_fn(|k| {
                centre[k] + n[k] * half[k] + a * t1[k] * half[k] + b * t2[k] * half[k]
            });
            m.positions.push(rot(p).map(|x| x as f32));
            m.normals.push(rot(n).map(|x| x as f32));
            m.uvs.push(face_uv(a, b).map(|x| x as f32));
        }
        m.faces.push([base, base + 1, base + 2]);
        m.faces.push([base, base + 2, base + 3]);
    }
    m
}

/// The ray-box hit of the unturned box: (distance, face index in FACES, point), or None.
fn hit(o: [f64; 3], d: [f64; 3]) -> Option<(f64, usize, [f64; 3])> {
    let (mut t0, mut t1, mut face) = (f64::NEG_INFINITY, f64::INFINITY, 0);
    for k in 0..3 {
        let (a, b) = ((LO[k] - o[k]) / d[k], (HI[k] - o[k]) / d[k]);
        let (near, far, f) = if a < b {
            (a, b, 2 * k)
        } else {
            (b, a, 2 * k + 1)
        };
        if near > t0 {
            t0 = near;
            face = f;
        }
        t1 = t1.min(far);
    }
    (t0 <= t1 && t0 > 0.0).then(|| (t0, face, std::array::from_fn(|k| o[k] + t0 * d[k])))
}

fn ray(cam: &Camera, x: f64, y: f64) -> ([f64; 3], [f64; 3]) {
    let o = cam.centre();
    let d = (cam.unproject(x, y, 1.0) - o).normalize();
    (o.to_array(), d.to_array())
}

fn orbit(v: usize, n: usize) -> Camera {
    let az = 2.0 * std::f64::consts::PI * v as f64 / n as f64;
    Camera::orbit(
        20f64.to_radians(),
        az,
        2.0,
        39.6f64.to_radians(),
        SIZE,
        SIZE,
    )
    .unwrap()
}

fn decode(v: f32) -> f32 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

fn encode(v: f32) -> f32 {
    let v = v.clamp(0.0, 1.0);
    if v <= 0.0031308 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

fn uniform_env(dir: &Path, l: f32) -> PathBuf {
    let env = dir.join("uniform.exr");
    image::DynamicImage::from(image::Rgb32FImage::from_pixel(64, 32, image::Rgb([l; 3])))
        .save_with_format(&env, image::ImageFormat::OpenExr)
        .unwrap();
    env
}

#[test]
fn coverage_textures_and_uniform_environment_closed_form() {
    use lgaa_autodiff::Var;
    use lgaa_shading::{lut_lookup, BrdfLut};
    use lgaa_tensor::Tensor;
    let dir = tmp("box");
    let glb = dir.join("box.glb");
    let mesh = textured_box(false);
    lgaa_mesh::glb::save_glb(&glb, &mesh).unwrap();
    let l = 0.6f32;
    let env = uniform_env(&dir, l);
    let out = dir.join("out");
    let views = 3;
    let o = lgaa(&[
        "render-mesh",
        "--mesh",
        glb.to_str().unwrap(),
        "--orbit",
        &views.to_string(),
        "--size",
        &SIZE.to_string(),
        "--env",
        env.to_str().unwrap(),
        "--env-res",
        "64",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lut = BrdfLut::global();
    let (m, r) = (MR[2] as f32 / 255.0, MR[1] as f64 / 255.0);
    let positions: Vec<f64> = mesh.positions.iter().flatten().map(|&x| x as f64).collect();
    let positions = Tensor::from_vec(positions, &[mesh.positions.len(), 3]).unwrap();
    let (mut covered, mut textured, mut worst) = (0, 0, 0.0f32);
    for v in 0..views {
        let file = |n: &str| out.join(format!("{v:03}_{n}"));
        let png = |n: &str| image::open(file(n)).unwrap();
        let (albedo, shaded) = (png("albedo.png").to_rgb8(), png("shaded.png").to_rgb8());
        let (metallic, rough, alpha) = (
            png("metallic.png").to_luma8(),
            png("roughness.png").to_luma8(),
            png("alpha.png").to_luma8(),
        );
        let depth = png("depth.exr").to_rgba32f();
        let cam = orbit(v, views);
        // The camera file is the one `lgaa render` writes.
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join(format!("{v:03}.json"))).unwrap())
                .unwrap();
        let back = Camera::from_gobjaverse_value(&json, SIZE, SIZE).unwrap();
        assert!((back.centre() - cam.centre()).length() < 1e-9);
        // Alpha is the rasterizer's coverage, pixel for pixel.
        let rast =
            lgaa_mesh::raster::rasterize(&positions, &mesh.faces, std::slice::from_ref(&cam))
                .unwrap();
        for y in 0..SIZE as u32 {
            for x in 0..SIZE as u32 {
                let i = y as usize * SIZE + x as usize;
                let a = alpha.get_pixel(x, y)[0];
                assert_eq!(a == 255, rast.tri_id[i] >= 0, "view {v} pixel ({x}, {y})");
                assert!(a == 0 || a == 255);
                let (o, d) = ray(&cam, x as f64 + 0.5, y as f64 + 0.5);
                let h = hit(o, d);
                // Unambiguous: rays a tenth of a pixel away agree on the face hit (or the miss).
                let agree = [(-0.1, 0.0), (0.1, 0.0), (0.0, -0.1), (0.0, 0.1)]
                    .iter()
                    .all(|&(dx, dy)| {
                        let (o2, d2) = ray(&cam, x as f64 + 0.5 + dx, y as f64 + 0.5 + dy);
                        hit(o2, d2).map(|h| h.1) == h.map(|h| h.1)
                    });
                if !agree {
                    continue;
                }
                assert_eq!(a == 255, h.is_some(), "view {v} pixel ({x}, {y}): ray-box");
                let Some((_, f, p)) = h else { continue };
                covered += 1;
                assert_eq!(metallic.get_pixel(x, y)[0], MR[2]);
                assert_eq!(rough.get_pixel(x, y)[0], MR[1]);
                let zc = cam.to_camera(glam::DVec3::from_array(p)).z;
                let got = depth.get_pixel(x, y)[0] as f64;
                assert!((got - zc).abs() < 1e-4 * zc, "depth {got} vs {zc}");
                // The uv of the hit: face-local (a, b) along the tangents.
                let (axis, sign) = FACES[f];
                let (n, t1, t2) = face_frame(axis, sign);
                let local = |t: [f64; 3]| -> f64 {
                    (0..3)
                        .map(|k| t[k] * (2.0 * p[k] - LO[k] - HI[k]) / (HI[k] - LO[k]))
                        .sum()
                };
                let uv = face_uv(local(t1), local(t2));
                // Inside one block, at least 0.6 texel from where a bilinear tap leaves it.
                let within = |u: f64| {
                    let s = u * 16.0;
                    let w = s - 4.0 * (s / 4.0).floor();
                    (0.6..=3.4).contains(&w)
                };
                if !(within(uv[0]) && within(uv[1])) {
                    continue;
                }
                textured += 1;
                let want = block_colour(
                    ((uv[0] * 4.0) as usize).min(3),
                    ((uv[1] * 4.0) as usize).min(3),
                );
                assert_eq!(
                    albedo.get_pixel(x, y).0,
                    want,
                    "view {v} pixel ({x}, {y}) uv {uv:?}"
                );
                // Split-sum under a uniform environment, with the face's normal.
                let nv = -(0..3).map(|k| n[k] * d[k]).sum::<f64>();
                let t = |v: f64| Var::constant(Tensor::from_vec(vec![v], &[1, 1, 1, 1]).unwrap());
                let ab = lut_lookup(&lut, &t(nv.max(1e-4)), &t(r))
                    .unwrap()
                    .value()
                    .to_vec_f64()
                    .unwrap();
                for c in 0..3 {
                    let a = decode(want[c] as f32 / 255.0);
                    let f0 = 0.04 * (1.0 - m) + m * a;
                    let want = encode(l * (a * (1.0 - m) + f0 * ab[0] as f32 + ab[1] as f32));
                    let got = shaded.get_pixel(x, y)[c] as f32 / 255.0;
                    worst = worst.max((got - want).abs());
                }
            }
        }
    }
    assert!(
        covered > 600 && textured > 250,
        "{covered} covered, {textured} textured"
    );
    // 8-bit output: within a level or two of 1/255.
    assert!(worst <= 2.0 / 255.0, "worst shading error {worst}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn rotate_env_turns_the_environment_with_the_world() {
    let dir = tmp("rotate");
    // An environment that changes with longitude (and so with azimuth): one bright quarter.
    let env = dir.join("quarter.exr");
    image::DynamicImage::from(image::Rgb32FImage::from_fn(64, 32, |x, _| {
        if x < 16 {
            image::Rgb([4.0, 3.0, 1.0])
        } else {
            image::Rgb([0.1, 0.15, 0.3])
        }
    }))
    .save_with_format(&env, image::ImageFormat::OpenExr)
    .unwrap();
    let render = |turn: bool, rotate: &str, name: &str| -> Vec<image::RgbImage> {
        let glb = dir.join(format!("{name}.glb"));
        lgaa_mesh::glb::save_glb(&glb, &textured_box(turn)).unwrap();
        let out = dir.join(name);
        let o = lgaa(&[
            "render-mesh",
            "--mesh",
            glb.to_str().unwrap(),
            "--orbit",
            "4",
            "--size",
            "32",
            "--env",
            env.to_str().unwrap(),
            "--env-res",
            "64",
            "--rotate-env",
            rotate,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (0..4)
            .map(|v| {
                image::open(out.join(format!("{v:03}_shaded.png")))
                    .unwrap()
                    .to_rgb8()
            })
            .collect()
    };
    let base = render(false, "0", "base");
    let turned = render(true, "90", "turned");
    let wrong = render(true, "-90", "wrong");
    // Camera k of the turned run (azimuth 90°·k) is camera k − 1 of the base run turned by 90°.
    let diff = |a: &image::RgbImage, b: &image::RgbImage| -> (u8, f64) {
        let d: Vec<u8> = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| x.abs_diff(*y))
            .collect();
        let mean = d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64;
        (*d.iter().max().unwrap(), mean)
    };
    for k in 0..4 {
        let (max, mean) = diff(&turned[k], &base[(k + 3) % 4]);
        // Rasterization ties on the silhouette may flip a few pixels; the shading agrees.
        assert!(mean < 0.5, "view {k}: mean {mean}, max {max}");
        let (_, wrong_mean) = diff(&wrong[k], &base[(k + 3) % 4]);
        eprintln!("view {k}: mean {mean} (max {max}), opposite rotation {wrong_mean}");
        assert!(
            wrong_mean > 5.0,
            "view {k}: the opposite rotation is as close ({wrong_mean} vs {mean})"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

fn python() -> PathBuf {
    let venv = std::env::var_os("LGAA_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("HOME").expect("HOME")).join(".cache/lgaa/venv")
        });
    let py = venv.join("bin/python");
    assert!(
        py.exists(),
        "{} is missing: create the reference venv (tests/reference/requirements.txt) or run \
         .ci/run; set LGAA_VENV to use another",
        py.display()
    );
    py
}

#[test]
fn mesh_export_writes_a_valid_glb_of_the_obj() {
    let dir = tmp("export");
    let mesh = textured_box(false);
    let obj = dir.join("box.obj");
    lgaa_mesh::obj::save_obj(&obj, &UvMesh::from(&mesh)).unwrap();
    let (albedo, mr) = (dir.join("albedo.png"), dir.join("mr.png"));
    mesh.albedo.save(&albedo).unwrap();
    mesh.mr.save(&mr).unwrap();
    let glb = dir.join("box.glb");
    let args = |albedo: &Path, out: &Path| {
        lgaa(&[
            "mesh",
            "export",
            "--mesh",
            obj.to_str().unwrap(),
            "--albedo",
            albedo.to_str().unwrap(),
            "--mr",
            mr.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let o = args(&albedo, &glb);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let back = lgaa_mesh::glb::load_glb(&glb).unwrap();
    assert_eq!(back.positions, mesh.positions);
    assert_eq!(back.faces, mesh.faces);
    assert_eq!((&back.albedo, &back.mr), (&mesh.albedo, &mesh.mr));
    for (u, w) in back.uvs.iter().zip(&mesh.uvs) {
        // Through OBJ's 1 − v and back.
        assert!((u[0] - w[0]).abs() < 1e-6 && (u[1] - w[1]).abs() < 1e-6);
    }
    let o = Command::new(python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference/check_glb.py"))
        .arg("--glb")
        .arg(&glb)
        .arg("--validator")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/js/validate_glb.mjs"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && stdout.contains("\"errors\": 0, \"warnings\": 0"),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // A texture whose sides are not powers of two is refused by name.
    let npot = dir.join("npot.png");
    image::RgbImage::new(24, 16).save(&npot).unwrap();
    let bad = dir.join("bad.glb");
    let o = args(&npot, &bad);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("albedo") && err.contains("24×16"),
        "{err}"
    );
    assert!(
        err.contains("power-of-two") && err.contains("npot.png"),
        "{err}"
    );
    assert!(!bad.exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// The GLB with its JSON chunk edited.
fn edit_glb(glb: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let u32_at = |i: usize| u32::from_le_bytes(glb[i..i + 4].try_into().unwrap()) as usize;
    let jl = u32_at(12);
    let mut v: serde_json::Value = serde_json::from_slice(&glb[20..20 + jl]).unwrap();
    edit(&mut v);
    let mut js = serde_json::to_vec(&v).unwrap();
    while js.len() % 4 != 0 {
        js.push(b' ');
    }
    let bin = &glb[20 + jl..];
    let mut out = b"glTF".to_vec();
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&((12 + 8 + js.len() + bin.len()) as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&js);
    out.extend_from_slice(bin);
    out
}

#[test]
fn render_mesh_reports_bad_files() {
    let dir = tmp("bad");
    let good = lgaa_mesh::glb::write_glb(&textured_box(false)).unwrap();
    let no_uv = dir.join("no_uv.glb");
    std::fs::write(
        &no_uv,
        edit_glb(&good, |v| {
            v["meshes"][0]["primitives"][0]["attributes"]
                .as_object_mut()
                .unwrap()
                .remove("TEXCOORD_0");
        }),
    )
    .unwrap();
    let lines = dir.join("lines.glb");
    std::fs::write(
        &lines,
        edit_glb(&good, |v| {
            v["meshes"][0]["primitives"][0]["mode"] = 1.into()
        }),
    )
    .unwrap();
    let not_glb = dir.join("mesh.obj.glb");
    std::fs::write(&not_glb, "v 0 0 0\n").unwrap();
    let missing = dir.join("missing.glb");
    let out = dir.join("out");
    for (file, needle) in [
        (&no_uv, "no TEXCOORD_0"),
        (&lines, "TRIANGLES"),
        (&not_glb, "not a GLB"),
        (&missing, "reading"),
    ] {
        let o = lgaa(&[
            "render-mesh",
            "--mesh",
            file.to_str().unwrap(),
            "--orbit",
            "1",
            "--size",
            "8",
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{file:?} accepted");
        assert!(
            err.contains(needle) && err.contains(file.file_name().unwrap().to_str().unwrap()),
            "{file:?}: expected {needle:?} and the file name in: {err}"
        );
    }
    let o = lgaa(&["render-mesh", "--mesh", "x.glb", "--out", "o"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--camera or --orbit"));
    std::fs::remove_dir_all(&dir).ok();
}
