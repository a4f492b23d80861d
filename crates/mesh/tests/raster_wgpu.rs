//! `rasterize` on wgpu (lavapipe in CI) against the CPU rasterizer, which `tests/raster.rs` pins to
//! trimesh ray casts: random triangle soups (overlapping, both windings, some triangles behind the
//! near plane, partial edge tiles) and a closed sphere, under random orbit cameras; plus the naga
//! validation of the kernels (no GPU needed), bad input, determinism; and `interpolate`, `texture`
//! and `antialias` on wgpu against the same ops on the CPU (pinned in `tests/raster.rs` to
//! trimesh, finite differences and a torch transcription), forward and every gradient, with the
//! tolerances stated above each test.
//!
//! Tolerances of `rasterize`. Both sides rasterize the same f32 positions; the host sets the triangles up in f64
//! on both paths, the GPU then evaluates the edge values, barycentrics and depth in f32. So a pixel
//! is compared only where the CPU's decision is stable under that rounding, judged from an f64
//! brute force over every triangle: the CPU's triangle has every barycentric > 1e-4, and every
//! other triangle that covers the pixel with a margin (all barycentrics ≥ −1e-4) lies more than
//! 1e-4 relative behind it. There the ids must be equal, the barycentrics within 1e-4 (their
//! scale is 1) and the depth within 1e-4 relative; a pixel no triangle comes near (the margin
//! included) must be background on both. The skipped pixels are counted and must stay a small
//! fraction. The GPU tests print a notice and pass where no wgpu adapter exists.

#![cfg(feature = "wgpu")]

use glam::DVec3;
use lgaa_autodiff::Var;
use lgaa_mesh::raster::{antialias, interpolate, rasterize, texture, Rasterization, NEAR};
use lgaa_render::Camera;
use lgaa_tensor::{Device, Tensor};
use std::sync::Arc;

fn gpu() -> Option<Device> {
    match Device::wgpu() {
        Ok(d) => Some(d),
        Err(e) => {
            eprintln!(
                "NOTICE: no wgpu adapter ({e}); skipping the wgpu rasterizer test. Install a Vulkan \
                 driver (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers`, lavapipe) to run it."
            );
            None
        }
    }
}

/// A fixed-seed generator (splitmix64).
struct Rng(u64);
impl Rng {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        lo + (hi - lo) * (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `f` random triangles in `[−1, 1]³`, each a centre plus offsets of up to `size` (f32 values).
fn soup(rng: &mut Rng, f: usize, size: f64) -> (Vec<f32>, Vec<[u32; 3]>) {
    let mut pos = vec![];
    let mut faces = vec![];
    for t in 0..f {
        let c = DVec3::new(
            rng.uniform(-0.8, 0.8),
            rng.uniform(-0.8, 0.8),
            rng.uniform(-0.8, 0.8),
        );
        for _ in 0..3 {
            for k in 0..3 {
                pos.push((c[k] + rng.uniform(-size, size)) as f32);
            }
        }
        let b = 3 * t as u32;
        faces.push([b, b + 1, b + 2]);
    }
    (pos, faces)
}

/// A closed UV sphere of radius 0.8 (`rings` × `segments`, poles shared).
fn sphere(rings: usize, segments: usize) -> (Vec<f32>, Vec<[u32; 3]>) {
    let mut pos: Vec<f32> = vec![0.0, 0.0, 0.8];
    for i in 1..rings {
        let th = std::f64::consts::PI * i as f64 / rings as f64;
        for j in 0..segments {
            let ph = 2.0 * std::f64::consts::PI * j as f64 / segments as f64;
            let p = 0.8 * DVec3::new(th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos());
            pos.extend([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    pos.extend([0.0, 0.0, -0.8]);
    let south = (pos.len() / 3 - 1) as u32;
    let ring = |i: usize, j: usize| (1 + (i - 1) * segments + j % segments) as u32;
    let mut faces = vec![];
    for j in 0..segments {
        faces.push([0, ring(1, j), ring(1, j + 1)]);
        faces.push([south, ring(rings - 1, j + 1), ring(rings - 1, j)]);
    }
    for i in 1..rings - 1 {
        for j in 0..segments {
            let (a, b, c, d) = (
                ring(i, j),
                ring(i, j + 1),
                ring(i + 1, j),
                ring(i + 1, j + 1),
            );
            faces.push([a, c, b]);
            faces.push([b, c, d]);
        }
    }
    (pos, faces)
}

fn cameras(rng: &mut Rng, n: usize, radius: (f64, f64), w: usize, h: usize) -> Vec<Camera> {
    (0..n)
        .map(|_| {
            Camera::orbit(
                rng.uniform(-1.4, 1.4),
                rng.uniform(0.0, std::f64::consts::TAU),
                rng.uniform(radius.0, radius.1),
                rng.uniform(0.6, 1.0),
                w,
                h,
            )
            .unwrap()
        })
        .collect()
}

/// Per pixel of every view, the (id, depth) of each triangle covering it with the margin
/// (all barycentrics ≥ −1e-4), by brute force in f64.
fn loose_hits(pts: &[DVec3], faces: &[[u32; 3]], cams: &[Camera]) -> Vec<Vec<(i32, f64)>> {
    let (w, h) = (cams[0].width, cams[0].height);
    let mut out = vec![vec![]; cams.len() * w * h];
    for (v, cam) in cams.iter().enumerate() {
        for (id, f) in faces.iter().enumerate() {
            let p = f.map(|i| cam.to_camera(pts[i as usize]));
            if p.iter().any(|q| q.z < NEAR) {
                continue;
            }
            let c = [p[1].cross(p[2]), p[2].cross(p[0]), p[0].cross(p[1])];
            let det = p[0].dot(c[0]);
            let uv: Vec<(f64, f64)> = p
                .iter()
                .map(|q| (cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy))
                .collect();
            let lo = |k: fn(&(f64, f64)) -> f64| uv.iter().map(k).fold(f64::MAX, f64::min);
            let hi = |k: fn(&(f64, f64)) -> f64| uv.iter().map(k).fold(f64::MIN, f64::max);
            let x0 = (lo(|a| a.0) - 2.0).max(0.0) as usize;
            let y0 = (lo(|a| a.1) - 2.0).max(0.0) as usize;
            let x1 = ((hi(|a| a.0) + 2.0).max(0.0) as usize).min(w - 1);
            let y1 = ((hi(|a| a.1) + 2.0).max(0.0) as usize).min(h - 1);
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let r = DVec3::new(
                        (x as f64 + 0.5 - cam.cx) / cam.fx,
                        (y as f64 + 0.5 - cam.cy) / cam.fy,
                        1.0,
                    );
                    let e = c.map(|ck| r.dot(ck));
                    let s = e[0] + e[1] + e[2];
                    if s != 0.0 && e.iter().all(|&ek| ek / s >= -1e-4) {
                        out[(v * h + y) * w + x].push((id as i32, det / s));
                    }
                }
            }
        }
    }
    out
}

struct Stats {
    compared: usize,
    background: usize,
    skipped: usize,
    covered: usize,
    max_db: f64,
    max_dz: f64,
}

/// Compares the wgpu rasterization with the CPU's under the rules of the module doc; panics
/// naming the first failing pixel.
fn compare(
    name: &str,
    cpu: &Rasterization,
    gpu: &Rasterization,
    loose: &[Vec<(i32, f64)>],
) -> Stats {
    assert_eq!(
        (cpu.views, cpu.height, cpu.width),
        (gpu.views, gpu.height, gpu.width),
        "{name}: sizes"
    );
    let mut st = Stats {
        compared: 0,
        background: 0,
        skipped: 0,
        covered: 0,
        max_db: 0.0,
        max_dz: 0.0,
    };
    for p in 0..cpu.len() {
        let id = cpu.tri_id[p];
        if id < 0 {
            if loose[p].is_empty() {
                assert_eq!(
                    gpu.tri_id[p], -1,
                    "{name}: pixel {p}: background on the CPU"
                );
                st.background += 1;
            } else {
                st.skipped += 1;
            }
            continue;
        }
        st.covered += 1;
        let b = cpu.bary[p];
        let z = cpu.depth[p];
        let stable = [b[0], b[1], 1.0 - b[0] - b[1]].iter().all(|&x| x > 1e-4)
            && loose[p]
                .iter()
                .all(|&(j, zj)| j == id || zj > z * (1.0 + 1e-4));
        assert!(
            loose[p].iter().any(|&(j, _)| j == id),
            "{name}: pixel {p}: the brute force misses the CPU's triangle {id}"
        );
        if !stable {
            st.skipped += 1;
            continue;
        }
        st.compared += 1;
        assert_eq!(
            gpu.tri_id[p], id,
            "{name}: pixel {p}: tri_id (cpu bary {b:?}, depth {z}; loose {:?})",
            loose[p]
        );
        let g = gpu.bary[p];
        let db = (g[0] - b[0]).abs().max((g[1] - b[1]).abs());
        let dz = (gpu.depth[p] - z).abs();
        st.max_db = st.max_db.max(db);
        st.max_dz = st.max_dz.max(dz / z);
        assert!(
            db <= 1e-4 && dz <= 1e-4 * z.abs(),
            "{name}: pixel {p}: cpu bary {b:?} depth {z}, wgpu bary {g:?} depth {}",
            gpu.depth[p]
        );
    }
    println!(
        "{name}: {} covered pixels compared, {} background, {} skipped as unstable ({} covered on \
         the CPU); max |Δb| {:.2e}, max |Δz|/z {:.2e}",
        st.compared, st.background, st.skipped, st.covered, st.max_db, st.max_dz
    );
    st
}

fn points(pos: &[f32]) -> Vec<DVec3> {
    pos.chunks_exact(3)
        .map(|c| DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64))
        .collect()
}

fn both(
    d: &Device,
    pos: &[f32],
    faces: &[[u32; 3]],
    cams: &[Camera],
) -> (Rasterization, Rasterization) {
    let t = Tensor::from_vec(pos.to_vec(), &[pos.len() / 3, 3]).unwrap();
    let cpu = rasterize(&t, faces, cams).unwrap();
    let tg = t.to_device(d).unwrap();
    assert!(matches!(tg.device(), Device::Wgpu(_)));
    let gpu = rasterize(&tg, faces, cams).unwrap_or_else(|e| panic!("wgpu rasterize: {e}"));
    (cpu, gpu)
}

#[test]
fn mesh_raster_shader_validates_with_naga() {
    let failures = lgaa_tensor::wgpu::validate_wgsl(
        "mesh_raster",
        &lgaa_mesh::raster::gpu::family_source(),
        &["mesh_raster"],
    );
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

#[test]
fn random_soups_match_the_cpu_away_from_edges_and_depth_ties() {
    let Some(d) = gpu() else { return };
    for (seed, f, size, radius, (w, h)) in [
        (1u64, 60usize, 0.5, (3.0, 4.0), (80usize, 56usize)),
        (2, 400, 0.3, (2.5, 3.5), (67, 45)),
        // Close cameras: some triangles have a vertex behind the near plane (skipped whole).
        (3, 200, 0.4, (1.0, 1.3), (48, 64)),
        (4, 3000, 0.08, (2.5, 3.0), (128, 96)),
    ] {
        let mut rng = Rng(seed);
        let (pos, faces) = soup(&mut rng, f, size);
        let cams = cameras(&mut rng, 3, radius, w, h);
        let (cpu, gpu) = both(&d, &pos, &faces, &cams);
        let loose = loose_hits(&points(&pos), &faces, &cams);
        let name = format!("soup {seed} ({f} faces, {w}×{h})");
        let st = compare(&name, &cpu, &gpu, &loose);
        assert!(st.compared > 0, "{name}: nothing compared");
        assert!(
            st.skipped * 20 <= st.covered,
            "{name}: {} of {} covered pixels unstable",
            st.skipped,
            st.covered
        );
    }
}

#[test]
fn closed_sphere_matches_the_cpu_and_has_no_holes() {
    let Some(d) = gpu() else { return };
    let mut rng = Rng(7);
    let (pos, faces) = sphere(24, 48);
    let cams = cameras(&mut rng, 4, (2.2, 3.0), 96, 80);
    let (cpu, gpu) = both(&d, &pos, &faces, &cams);
    let loose = loose_hits(&points(&pos), &faces, &cams);
    let st = compare("sphere", &cpu, &gpu, &loose);
    assert!(st.compared > 0 && st.skipped * 5 <= st.covered);
    // Watertight: every pixel inside the CPU's silhouette (it and its 8 neighbours covered) is
    // covered on the GPU too, edge and vertex pixels included.
    let (w, h) = (cpu.width, cpu.height);
    for v in 0..cpu.views {
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let at = |x: usize, y: usize| (v * h + y) * w + x;
                let inner =
                    (y - 1..=y + 1).all(|yy| (x - 1..=x + 1).all(|xx| cpu.tri_id[at(xx, yy)] >= 0));
                if inner {
                    assert!(
                        gpu.tri_id[at(x, y)] >= 0,
                        "sphere: view {v} pixel ({x}, {y}) inside the silhouette is a hole on wgpu"
                    );
                }
            }
        }
    }
}

#[test]
fn wgpu_rasterize_is_deterministic_and_handles_empty_views() {
    let Some(d) = gpu() else { return };
    let mut rng = Rng(11);
    let (pos, faces) = soup(&mut rng, 300, 0.3);
    let mut cams = cameras(&mut rng, 3, (2.5, 3.5), 40, 33);
    // A view looking away from everything (an orbit camera turned half a turn about its y axis):
    // all background.
    let c = Camera::orbit(0.3, 1.0, 3.0, 0.8, 40, 33).unwrap();
    let flip = glam::DMat3::from_diagonal(DVec3::new(-1.0, 1.0, -1.0));
    cams.push(Camera::new(flip * c.r_cw, flip * c.t_cw, c.fx, c.fy, c.cx, c.cy, 40, 33).unwrap());
    let t = Tensor::from_vec(pos.clone(), &[pos.len() / 3, 3])
        .unwrap()
        .to_device(&d)
        .unwrap();
    let a = rasterize(&t, &faces, &cams).unwrap();
    let b = rasterize(&t, &faces, &cams).unwrap();
    assert_eq!(a, b, "two wgpu runs differ");
    let (cpu, _) = both(&d, &pos, &faces, &cams);
    let px = 40 * 33;
    assert!(cpu.tri_id[3 * px..].iter().all(|&i| i == -1));
    assert_eq!(&a.tri_id[3 * px..], &cpu.tri_id[3 * px..]);
    // No faces at all.
    let none = rasterize(&t, &[], &cams).unwrap();
    assert!(none.tri_id.iter().all(|&i| i == -1));
    assert!(none.depth.iter().all(|&z| z == 0.0));
}

#[test]
fn bad_input_errors_as_on_the_cpu() {
    let Some(d) = gpu() else { return };
    let cams = vec![Camera::orbit(0.2, 0.5, 3.0, 0.8, 32, 32).unwrap()];
    let pos: Vec<f32> = vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let cpu_t = Tensor::from_vec(pos.clone(), &[3, 3]).unwrap();
    let gpu_t = cpu_t.to_device(&d).unwrap();
    let err = |t: &Tensor, faces: &[[u32; 3]], cams: &[Camera]| {
        rasterize(t, faces, cams).unwrap_err().to_string()
    };
    for (faces, cams) in [
        (vec![[0u32, 1, 3]], cams.clone()),
        (vec![[0u32, 1, 2]], vec![]),
    ] {
        let (c, g) = (err(&cpu_t, &faces, &cams), err(&gpu_t, &faces, &cams));
        assert_eq!(c, g);
        println!("{g}");
    }
    assert!(err(&gpu_t, &[[0, 1, 3]], &cams).contains("face 0"));
    // Non-finite positions.
    let mut nan = pos.clone();
    nan[4] = f32::NAN;
    let t = Tensor::from_vec(nan, &[3, 3]).unwrap();
    assert_eq!(
        err(&t, &[[0, 1, 2]], &cams),
        err(&t.to_device(&d).unwrap(), &[[0, 1, 2]], &cams)
    );
}

// ----- interpolate, texture, antialias on wgpu ------------------------------------------------

#[test]
fn differentiable_op_shaders_validate_with_naga() {
    let all = lgaa_mesh::raster::gpu::families();
    assert_eq!(all.len(), 4);
    for (name, source, entries) in all {
        let failures = lgaa_tensor::wgpu::validate_wgsl(name, &source, entries);
        assert!(failures.is_empty(), "{}", failures.join("\n\n"));
    }
}

/// A `shape` f32 tensor of uniform values in `[lo, hi)`.
fn rand_tensor(rng: &mut Rng, shape: &[usize], lo: f64, hi: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.uniform(lo, hi) as f32).collect();
    Tensor::from_vec(v, shape).unwrap()
}

/// One evaluation of an op: the output and the gradients of the loss `Σ out·weights` with
/// respect to every input, all read back as f64.
struct Eval {
    out: Vec<f64>,
    grads: Vec<Vec<f64>>,
}

/// Runs `op` on `inputs` (as parameters) moved to `dev`, with the loss `Σ out·weights`.
fn eval(
    dev: &Device,
    inputs: &[Tensor],
    weights: &Tensor,
    op: &dyn Fn(&[Var]) -> lgaa_tensor::Result<Var>,
) -> Eval {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::param(t.to_device(dev).unwrap()))
        .collect();
    let out = op(&vars).unwrap_or_else(|e| panic!("{dev}: forward: {e}"));
    let w = Var::constant(weights.to_device(dev).unwrap());
    let g = out.mul(&w).unwrap().sum_all().unwrap().backward().unwrap();
    Eval {
        out: out.value().to_vec_f64().unwrap(),
        grads: vars
            .iter()
            .map(|v| g.get(v).expect("gradient").to_vec_f64().unwrap())
            .collect(),
    }
}

/// `max |got − want| / max(max |want|, 1e-30)`, asserted at most `tol`; returns it.
fn rel_max_err(name: &str, got: &[f64], want: &[f64], tol: f64) -> f64 {
    assert_eq!(got.len(), want.len(), "{name}: lengths");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-30);
    let (mut worst, mut at) = (0.0f64, 0);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let e = (g - w).abs();
        assert!(e.is_finite(), "{name}: element {i}: wgpu {g}, cpu {w}");
        if e > worst {
            (worst, at) = (e, i);
        }
    }
    let rel = worst / scale;
    println!("{name}: max |Δ| / max |cpu| = {rel:.2e} (scale {scale:.3e})");
    assert!(
        rel <= tol,
        "{name}: element {at}: wgpu {}, cpu {} (scale {scale:.3e}): {rel:.2e} > {tol:.0e}",
        got[at],
        want[at]
    );
    rel
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

// Tolerances of texture. Both sides sample the same f32 texels at the same f32 uv; the GPU rounds
// `uv·N − 0.5` to f32, so the tap weight is off by up to ~2·2^-24·N, times a texel difference
// (≤ 2 here), plus a few ulp of the sums: the forward within 1e-6 + 2.4e-7·N (N the larger texture
// side) of the largest value. The texel gradients sum up to (here) ~20 weighted output
// gradients each, the uv gradients 3 channels of N·(texel differences): f32 sums, 1e-5 of their
// largest value. The texel sums run in the order the adapter schedules the atomics, so only they
// may differ between two wgpu runs.
#[test]
fn texture_on_wgpu_matches_the_cpu_forward_and_backward() {
    let Some(d) = gpu() else { return };
    let Device::Wgpu(wd) = &d else { unreachable!() };
    use lgaa_mesh::raster::gpu::{set_grad_scatter, uses_float_atomics, GradScatter};
    let mut rng = Rng(21);
    // uv past [0, 1] on both axes: clamp-to-edge is exercised.
    for (tex_shape, uv_shape) in [
        ([3usize, 13, 17], [2usize, 2, 24, 20]),
        ([1, 1, 5], [1, 2, 7, 9]),
        ([4, 64, 48], [3, 2, 31, 33]),
    ] {
        let tex = rand_tensor(&mut rng, &tex_shape, -1.0, 1.0);
        let uv = rand_tensor(&mut rng, &uv_shape, -0.2, 1.2);
        let out_shape = [uv_shape[0], tex_shape[0], uv_shape[2], uv_shape[3]];
        let w = rand_tensor(&mut rng, &out_shape, -1.0, 1.0);
        let op = |v: &[Var]| texture(&v[0], &v[1]);
        let cpu = eval(&Device::Cpu, &[tex.clone(), uv.clone()], &w, &op);
        let mut modes = vec![GradScatter::CompareSwap];
        if wd.has_float32_atomics() {
            modes.push(GradScatter::Auto);
        }
        for mode in modes {
            set_grad_scatter(mode);
            let name = format!(
                "texture {tex_shape:?} at {uv_shape:?} ({} scatter)",
                if uses_float_atomics(wd) {
                    "f32-atomic"
                } else {
                    "CAS"
                }
            );
            let a = eval(&d, &[tex.clone(), uv.clone()], &w, &op);
            let tol = 1e-6 + 2.4e-7 * tex_shape[1].max(tex_shape[2]) as f64;
            rel_max_err(&format!("{name}: forward"), &a.out, &cpu.out, tol);
            rel_max_err(&format!("{name}: d/dtex"), &a.grads[0], &cpu.grads[0], 1e-5);
            rel_max_err(&format!("{name}: d/duv"), &a.grads[1], &cpu.grads[1], 1e-5);
            let b = eval(&d, &[tex.clone(), uv.clone()], &w, &op);
            assert_eq!(
                bits(&a.out),
                bits(&b.out),
                "{name}: forward not deterministic"
            );
            assert_eq!(
                bits(&a.grads[1]),
                bits(&b.grads[1]),
                "{name}: uv gradient not deterministic"
            );
        }
        set_grad_scatter(GradScatter::Auto);
    }
    println!("float atomics on {d}: {}", wd.has_float32_atomics());
}

/// A mesh scene for interpolate and antialias: positions, faces, cameras and the CPU's
/// rasterization of them (both devices use it, so only the op under test differs).
struct MeshScene {
    name: String,
    pos: Tensor,
    faces: Vec<[u32; 3]>,
    cams: Vec<Camera>,
    rast: Arc<Rasterization>,
}

fn mesh_scenes() -> Vec<MeshScene> {
    let mut rng = Rng(31);
    let mut out = vec![];
    let (pos, faces) = sphere(24, 48);
    let cams = cameras(&mut rng, 3, (2.2, 3.0), 72, 56);
    out.push(("sphere 24×48", pos, faces, cams));
    let (pos, faces) = soup(&mut rng, 80, 0.5);
    let cams = cameras(&mut rng, 2, (3.0, 4.0), 50, 41);
    out.push(("soup of 80", pos, faces, cams));
    out.into_iter()
        .map(|(name, pos, faces, cams)| {
            let pos = Tensor::from_vec(pos.clone(), &[pos.len() / 3, 3]).unwrap();
            let rast = Arc::new(rasterize(&pos, &faces, &cams).unwrap());
            MeshScene {
                name: name.to_string(),
                pos,
                faces,
                cams,
                rast,
            }
        })
        .collect()
}

/// Per pixel of every view, |cos| of the angle between the pixel's ray and its triangle's normal
/// (1 on the background), in f64.
fn ray_cosines(sc: &MeshScene) -> Vec<f64> {
    let r = &sc.rast;
    let pts = points(&sc.pos.to_vec::<f32>().unwrap());
    (0..r.len())
        .map(|p| {
            let t = r.tri_id[p];
            if t < 0 {
                return 1.0;
            }
            let (v, q) = (p / (r.width * r.height), p % (r.width * r.height));
            let cam = &sc.cams[v];
            let pc = sc.faces[t as usize].map(|k| cam.to_camera(pts[k as usize]));
            let n = (pc[1] - pc[0]).cross(pc[2] - pc[0]).normalize();
            let ray = DVec3::new(
                ((q % r.width) as f64 + 0.5 - cam.cx) / cam.fx,
                ((q / r.width) as f64 + 0.5 - cam.cy) / cam.fy,
                1.0,
            );
            n.dot(ray.normalize()).abs()
        })
        .collect()
}

// Tolerances of interpolate. The GPU recomputes each pixel's barycentrics from the f32 positions in
// f32 (relative to the triangle's first vertex, see mesh_interp.wgsl): camera-space points carry
// ~1e-7 of the camera distance, so the barycentrics ~1e-7 × (focal length / triangle size, both in
// pixels) / cos(ray, normal). Attributes are of scale 1: where the ray meets the triangle at a
// cosine ≥ 0.05 the forward agrees within 5e-5 (25 × 20 × 1e-7 for the sphere's 3-pixel triangles
// at cosine 0.05); everywhere, sliver triangles seen edge-on
// included (measured: 3e-4 at cosine 4e-3 on a 0.02 px² triangle), within 1e-3. The attribute
// gradients sum b·(output gradient) over pixels: 1e-4 of the largest. The position gradients carry
// 1/Σe, largest (and least accurate) on those edge-on slivers: 1e-3 of the largest.
#[test]
fn interpolate_on_wgpu_matches_the_cpu_forward_and_backward() {
    let Some(d) = gpu() else { return };
    let mut rng = Rng(41);
    for sc in mesh_scenes() {
        let n = sc.pos.shape()[0];
        let attr = rand_tensor(&mut rng, &[n, 4], -1.0, 1.0);
        let r = &sc.rast;
        let w = rand_tensor(&mut rng, &[r.views, 4, r.height, r.width], -1.0, 1.0);
        let op = |v: &[Var]| interpolate(&v[0], &v[1], &sc.faces, &sc.rast, &sc.cams);
        let inputs = [attr, sc.pos.clone()];
        let cpu = eval(&Device::Cpu, &inputs, &w, &op);
        let a = eval(&d, &inputs, &w, &op);
        let name = &sc.name;
        assert!(cpu.out.iter().filter(|v| **v != 0.0).count() > 1000);
        rel_max_err(
            &format!("interpolate {name}: forward"),
            &a.out,
            &cpu.out,
            1e-3,
        );
        // Where the pixel's ray meets its triangle at more than ~3° from the plane, the tight
        // bound holds.
        let cos = ray_cosines(&sc);
        let hw = r.width * r.height;
        let (mut worst, mut kept) = (0.0f64, 0);
        for (i, (g, c)) in a.out.iter().zip(&cpu.out).enumerate() {
            if cos[(i / (4 * hw)) * hw + i % hw] >= 0.05 {
                worst = worst.max((g - c).abs());
                kept += 1;
            }
        }
        println!(
            "interpolate {name}: forward, ray–plane cosine ≥ 0.05 ({kept} of {} values): max \
             |Δ| = {worst:.2e}",
            a.out.len()
        );
        assert!(worst <= 5e-5, "{name}: {worst:.2e}");
        rel_max_err(
            &format!("interpolate {name}: d/dattr"),
            &a.grads[0],
            &cpu.grads[0],
            1e-4,
        );
        rel_max_err(
            &format!("interpolate {name}: d/dpositions"),
            &a.grads[1],
            &cpu.grads[1],
            1e-3,
        );
        // Gathered per vertex in a fixed order: bit-identical from run to run.
        let b = eval(&d, &inputs, &w, &op);
        assert_eq!(bits(&a.out), bits(&b.out), "{name}: forward");
        assert_eq!(bits(&a.grads[0]), bits(&b.grads[0]), "{name}: d/dattr");
        assert_eq!(bits(&a.grads[1]), bits(&b.grads[1]), "{name}: d/dpositions");
    }
}

// Tolerances of antialias. The blending pairs, their weights and the weights' derivatives with
// respect to the positions come from the same f64 host analysis on both devices; the GPU applies
// them in f32 in the CPU's order. Output and colour gradients: a few f32 roundings of values of
// scale 1 (1e-6 of the largest). Position gradients: f32 products and sums of those f64
// derivatives (1e-5 of the largest).
#[test]
fn antialias_on_wgpu_matches_the_cpu_forward_and_backward() {
    let Some(d) = gpu() else { return };
    let mut rng = Rng(51);
    for sc in mesh_scenes() {
        let r = &sc.rast;
        let shape = [r.views, 3, r.height, r.width];
        let color = rand_tensor(&mut rng, &shape, 0.0, 1.0);
        let w = rand_tensor(&mut rng, &shape, -1.0, 1.0);
        let op = |v: &[Var]| antialias(&v[0], &v[1], &sc.faces, &sc.rast, &sc.cams);
        let inputs = [color.clone(), sc.pos.clone()];
        let cpu = eval(&Device::Cpu, &inputs, &w, &op);
        let a = eval(&d, &inputs, &w, &op);
        let name = &sc.name;
        let input = color.to_vec_f64().unwrap();
        let changed = cpu.out.iter().zip(&input).filter(|(a, b)| a != b).count();
        assert!(changed > 50, "{name}: only {changed} values antialiased");
        assert!(cpu.grads[1].iter().filter(|v| **v != 0.0).count() > 30);
        rel_max_err(
            &format!("antialias {name}: forward"),
            &a.out,
            &cpu.out,
            1e-6,
        );
        rel_max_err(
            &format!("antialias {name}: d/dcolor"),
            &a.grads[0],
            &cpu.grads[0],
            1e-6,
        );
        rel_max_err(
            &format!("antialias {name}: d/dpositions"),
            &a.grads[1],
            &cpu.grads[1],
            1e-5,
        );
        let b = eval(&d, &inputs, &w, &op);
        assert_eq!(bits(&a.out), bits(&b.out), "{name}: forward");
        assert_eq!(bits(&a.grads[0]), bits(&b.grads[0]), "{name}: d/dcolor");
        assert_eq!(bits(&a.grads[1]), bits(&b.grads[1]), "{name}: d/dpositions");
    }
}

// The remeshing renderer end to end on wgpu: vertex normals (engine ops), the wgpu rasterizer,
// interpolate and antialias. The two rasterizers may disagree at pixels within f32 rounding of an
// edge (see the rasterize tolerances), which changes those pixels and the blending pairs around
// them; so values are compared where a pixel and its 4 neighbours have the same triangle on both
// (1e-3: interpolate's bound plus the f32 normals), and the position gradients only where the two
// rasterizations are identical (else the test says so).
#[test]
fn render_normals_alpha_on_wgpu_matches_the_cpu() {
    let Some(d) = gpu() else { return };
    let mut rng = Rng(71);
    let (pos, faces) = sphere(16, 32);
    let cams = cameras(&mut rng, 2, (2.2, 3.0), 48, 40);
    let t = Tensor::from_vec(pos.clone(), &[pos.len() / 3, 3]).unwrap();
    let w = rand_tensor(&mut rng, &[2, 4, 40, 48], -1.0, 1.0);
    let op = |v: &[Var]| lgaa_mesh::raster::render_normals_alpha(&v[0], &faces, &cams);
    let cpu = eval(&Device::Cpu, std::slice::from_ref(&t), &w, &op);
    let a = eval(&d, std::slice::from_ref(&t), &w, &op);
    let (rc, rg) = both(&d, &pos, &faces, &cams);
    let (wd, ht, hw) = (48, 40, 48 * 40);
    let stable = |p: usize| {
        let (v, q) = (p / hw, p % hw);
        let (x, y) = ((q % wd) as i64, (q / wd) as i64);
        [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
            .iter()
            .all(|&(dx, dy)| {
                let (xx, yy) = (x + dx, y + dy);
                if xx < 0 || yy < 0 || xx >= wd as i64 || yy >= ht as i64 {
                    return true;
                }
                let k = v * hw + (yy as usize) * wd + xx as usize;
                rc.tri_id[k] == rg.tri_id[k]
            })
    };
    let (mut worst, mut kept) = (0.0f64, 0);
    for (i, (g, c)) in a.out.iter().zip(&cpu.out).enumerate() {
        let p = (i / (4 * hw)) * hw + i % hw;
        if stable(p) {
            worst = worst.max((g - c).abs());
            kept += 1;
        }
    }
    println!(
        "render_normals_alpha: {kept} of {} values compared, max |Δ| {worst:.2e}",
        a.out.len()
    );
    assert!(kept * 100 >= a.out.len() * 98, "too few stable pixels");
    assert!(worst <= 1e-3, "{worst:.2e}");
    if rc.tri_id == rg.tri_id {
        rel_max_err(
            "render_normals_alpha: d/dpositions",
            &a.grads[0],
            &cpu.grads[0],
            1e-3,
        );
    } else {
        println!(
            "render_normals_alpha: the rasterizations differ; position gradients not compared"
        );
    }
}

#[test]
fn differentiable_ops_on_wgpu_report_bad_input() {
    let Some(_) = gpu() else { return };
    // A device of its own: the kernels' findings are reported at the next synchronisation of
    // their device, which on the shared one could be another test's.
    let d = Device::Wgpu(lgaa_tensor::wgpu::WgpuDevice::new().unwrap());
    let on = |t: Tensor| Var::param(t.to_device(&d).unwrap());
    let mut rng = Rng(61);
    // Shapes: checked on the host, the CPU's errors.
    let tex = rand_tensor(&mut rng, &[3, 4, 4], 0.0, 1.0);
    let bad_uv = rand_tensor(&mut rng, &[1, 3, 8, 8], 0.0, 1.0);
    let cpu_err = texture(&Var::param(tex.clone()), &Var::param(bad_uv.clone()))
        .map(|_| ())
        .unwrap_err()
        .to_string();
    let gpu_err = texture(&on(tex.clone()), &on(bad_uv))
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert_eq!(cpu_err, gpu_err);
    // Operands on two devices.
    let uv = rand_tensor(&mut rng, &[1, 2, 8, 8], 0.0, 1.0);
    let msg = texture(&Var::param(tex.clone()), &on(uv.clone()))
        .map(|_| ())
        .unwrap_err()
        .to_string();
    println!("{msg}");
    assert!(msg.contains("texture"), "{msg}");
    // Non-finite uv: found by the kernel, reported at the next read.
    let mut v = uv.to_vec::<f32>().unwrap();
    v[70] = f32::NAN;
    v[90] = f32::INFINITY;
    let nan_uv = Tensor::from_vec(v, &[1, 2, 8, 8]).unwrap();
    let out = texture(&on(tex.clone()), &on(nan_uv)).unwrap();
    let msg = out.value().to_vec_f64().unwrap_err().to_string();
    println!("{msg}");
    assert!(
        msg.contains("texture") && msg.contains("uv: element 70 is not finite"),
        "{msg}"
    );
    // The device is usable afterwards.
    let ok = texture(&on(tex.clone()), &on(uv)).unwrap();
    assert!(ok.value().to_vec_f64().is_ok());
    // Non-finite positions in interpolate (the rasterization from finite ones).
    let sc = &mesh_scenes()[0];
    let mut p = sc.pos.to_vec::<f32>().unwrap();
    p[3 * 17 + 1] = f32::NAN;
    p[3 * 40] = f32::NEG_INFINITY;
    let bad = Tensor::from_vec(p, sc.pos.shape()).unwrap();
    let attr = on(rand_tensor(&mut rng, &[sc.pos.shape()[0], 2], 0.0, 1.0));
    let out = interpolate(&attr, &on(bad), &sc.faces, &sc.rast, &sc.cams).unwrap();
    let msg = out.value().to_vec_f64().unwrap_err().to_string();
    println!("{msg}");
    assert!(
        msg.contains("interpolate") && msg.contains("positions: vertex 17 is not finite"),
        "{msg}"
    );
    // A rasterization of another size: the CPU's error.
    let attr_cpu = Var::param(rand_tensor(&mut rng, &[sc.pos.shape()[0], 2], 0.0, 1.0));
    let other = vec![Camera::orbit(0.2, 0.5, 3.0, 0.8, 16, 16).unwrap()];
    let e = |a: &Var, p: &Var| {
        interpolate(a, p, &sc.faces, &sc.rast, &other)
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    assert_eq!(
        e(&attr_cpu, &Var::param(sc.pos.clone())),
        e(&on(attr_cpu.value().clone()), &on(sc.pos.clone()))
    );
}

/// Timing only (`--ignored --nocapture`): a ~50k-face sphere into 8 views of 256², CPU vs wgpu.
#[test]
#[ignore]
fn timing_50k_faces_8_views_256() {
    let Some(d) = gpu() else { return };
    let (pos, faces) = sphere(101, 250);
    let mut rng = Rng(5);
    let cams = cameras(&mut rng, 8, (2.0, 2.5), 256, 256);
    let t = Tensor::from_vec(pos.clone(), &[pos.len() / 3, 3]).unwrap();
    let tg = t.to_device(&d).unwrap();
    rasterize(&tg, &faces, &cams).unwrap(); // compile the kernel
    let time = |t: &Tensor| {
        let start = std::time::Instant::now();
        for _ in 0..3 {
            rasterize(t, &faces, &cams).unwrap();
        }
        start.elapsed().as_secs_f64() / 3.0
    };
    let (c, g) = (time(&t), time(&tg));
    println!(
        "{} faces, 8×256²: cpu {:.1} ms, wgpu ({}) {:.1} ms",
        faces.len(),
        c * 1e3,
        d,
        g * 1e3
    );
}
