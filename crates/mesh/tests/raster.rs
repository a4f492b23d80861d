//! The triangle rasterizer against independent references: trimesh ray casts (forward), a dense
//! PyTorch transcription of nvdiffrast's antialiasing (output and autograd gradients), f64 central
//! finite differences (interpolate, texture, antialias, the normals renderer, vertex normals),
//! an exact tetrahedron, and 1-vs-2-thread bit identity. Fixture: `tests/fixtures/mesh_raster.safetensors`
//! from `tests/reference/mesh_raster_reference.py`.

use glam::{DMat3, DVec3};
use lgaa_autodiff::{gradcheck, Var};
use lgaa_mesh::raster::{
    antialias, interpolate, rasterize, render_normals_alpha, texture, vertex_normals, Rasterization,
};
use lgaa_render::Camera;
use lgaa_tensor::{safetensors, DType, Device, Tensor};
use std::sync::Arc;

struct Scene {
    positions: Tensor,
    faces: Vec<[u32; 3]>,
    cameras: Vec<Camera>,
}

fn fixture() -> safetensors::SafeTensors {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/fixtures/mesh_raster.safetensors"
    );
    safetensors::load(path).unwrap_or_else(|e| panic!("{e}"))
}

fn get(st: &safetensors::SafeTensors, name: &str) -> Tensor {
    st.get(name).unwrap_or_else(|e| panic!("{e}")).clone()
}

fn scene(st: &safetensors::SafeTensors, name: &str) -> Scene {
    let positions = get(st, &format!("{name}/positions"));
    let f = get(st, &format!("{name}/faces")).to_vec::<i64>().unwrap();
    let faces = f
        .chunks_exact(3)
        .map(|c| [c[0] as u32, c[1] as u32, c[2] as u32])
        .collect();
    let size = get(st, &format!("{name}/size")).to_vec::<i64>().unwrap();
    let cams = get(st, &format!("{name}/cameras")).to_vec_f64().unwrap();
    let cameras = cams
        .chunks_exact(16)
        .map(|c| {
            // Row-major R: read as columns, then transposed.
            let r = DMat3::from_cols_array(&[c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]])
                .transpose();
            let t = DVec3::new(c[9], c[10], c[11]);
            Camera::new(
                r,
                t,
                c[12],
                c[13],
                c[14],
                c[15],
                size[0] as usize,
                size[1] as usize,
            )
            .unwrap()
        })
        .collect();
    Scene {
        positions,
        faces,
        cameras,
    }
}

/// A fixed-seed generator for test inputs (splitmix64).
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
    fn tensor(&mut self, shape: &[usize], lo: f64, hi: f64) -> Tensor {
        let n = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| self.uniform(lo, hi)).collect();
        Tensor::from_vec(v, shape).unwrap()
    }
}

/// Largest `|a − b| / (1 + |b|)` with its index, asserted below `tol`.
fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let (mut worst, mut at) = (0.0f64, 0);
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        let e = (a - b).abs() / (1.0 + b.abs());
        if !(e <= worst) {
            worst = e;
            at = i;
        }
    }
    assert!(
        worst <= tol,
        "{what}: worst error {worst:.3e} at {at}: got {}, want {}",
        got[at],
        want[at]
    );
}

#[test]
fn rasterize_matches_trimesh_ray_casts_away_from_edges() {
    let st = fixture();
    for name in ["fwd_random", "fwd_sphere"] {
        let sc = scene(&st, name);
        let r = rasterize(&sc.positions, &sc.faces, &sc.cameras).unwrap();
        let tri = get(&st, &format!("{name}/tri_id")).to_vec::<i64>().unwrap();
        let bary = get(&st, &format!("{name}/bary")).to_vec_f64().unwrap();
        let depth = get(&st, &format!("{name}/depth")).to_vec_f64().unwrap();
        let mask = get(&st, &format!("{name}/mask")).to_vec::<i64>().unwrap();
        assert_eq!(r.tri_id.len(), tri.len(), "{name}: pixel count");
        let (mut covered, mut background) = (0, 0);
        for p in 0..tri.len() {
            if mask[p] == 0 {
                continue;
            }
            assert_eq!(r.tri_id[p] as i64, tri[p], "{name}: tri_id at pixel {p}");
            if tri[p] < 0 {
                background += 1;
                continue;
            }
            covered += 1;
            let b = r.bary[p];
            let want = &bary[3 * p..3 * p + 3];
            let got = [b[0], b[1], 1.0 - b[0] - b[1]];
            for k in 0..3 {
                assert!(
                    (got[k] - want[k]).abs() < 1e-9,
                    "{name}: b{k} at pixel {p}: got {}, want {}",
                    got[k],
                    want[k]
                );
            }
            assert!(
                (r.depth[p] - depth[p]).abs() < 1e-10 * depth[p],
                "{name}: depth at pixel {p}: got {}, want {}",
                r.depth[p],
                depth[p]
            );
        }
        assert!(
            covered > 500 && background > 500,
            "{name}: only {covered} covered and {background} background pixels compared"
        );
    }
}

/// Exact cases: a face given twice goes to the lower id; both windings draw; the near plane keeps a
/// triangle with every vertex at z ≥ 0.2 and skips one with a vertex at z < 0.2.
#[test]
fn depth_ties_go_to_the_lower_id_both_windings_draw_and_the_near_plane_skips() {
    let cam = Camera::new(DMat3::IDENTITY, DVec3::ZERO, 20.0, 20.0, 8.0, 8.0, 16, 16).unwrap();
    let p = Tensor::from_vec(
        vec![
            -1.0, -1.0, 2.0, 1.0, -1.0, 2.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.19,
        ],
        &[5, 3],
    )
    .unwrap();
    // The same face twice (exact depth ties), in either winding.
    for faces in [[[0, 1, 2], [0, 1, 2]], [[0, 2, 1], [0, 2, 1]]] {
        let r = rasterize(&p, &faces, &[cam]).unwrap();
        let covered = r.tri_id.iter().filter(|&&t| t >= 0).count();
        assert!(covered > 20, "{covered} pixels covered");
        assert!(r.tri_id.iter().all(|&t| t <= 0), "{:?}", r.tri_id);
        // The plane z = 2: depth 2 at every covered pixel.
        for (t, d) in r.tri_id.iter().zip(&r.depth) {
            if *t >= 0 {
                assert!((d - 2.0).abs() < 1e-14, "depth {d}");
            }
        }
    }
    // Both windings cover the same pixels.
    let ccw = rasterize(&p, &[[0, 1, 2]], &[cam]).unwrap();
    let cw = rasterize(&p, &[[0, 2, 1]], &[cam]).unwrap();
    assert_eq!(ccw.tri_id, cw.tri_id);
    // A vertex at z = 0.2 (kept: in front of everything) vs z = 0.19 (skipped).
    let kept = rasterize(&p, &[[0, 1, 3]], &[cam]).unwrap();
    assert!(kept.tri_id.contains(&0));
    let skipped = rasterize(&p, &[[0, 1, 4]], &[cam]).unwrap();
    assert!(skipped.tri_id.iter().all(|&t| t < 0));
}

/// The fixture's rasterization of the sphere scene (every pixel), as the reference used it.
fn reference_rasterization(st: &safetensors::SafeTensors, sc: &Scene) -> Arc<Rasterization> {
    let tri = get(st, "fwd_sphere/tri_id").to_vec::<i64>().unwrap();
    let depth = get(st, "fwd_sphere/depth").to_vec_f64().unwrap();
    Arc::new(Rasterization {
        width: sc.cameras[0].width,
        height: sc.cameras[0].height,
        views: sc.cameras.len(),
        tri_id: tri.iter().map(|&t| t as i32).collect(),
        bary: vec![[0.0; 2]; tri.len()],
        depth,
    })
}

#[test]
fn antialias_matches_dense_torch_transcription() {
    let st = fixture();
    let sc = scene(&st, "fwd_sphere");
    let rast = reference_rasterization(&st, &sc);
    let color = Var::param(get(&st, "aa/color"));
    let pos = Var::param(sc.positions.clone());
    let out = antialias(&color, &pos, &sc.faces, &rast, &sc.cameras).unwrap();
    let want = get(&st, "aa/out").to_vec_f64().unwrap();
    let got = out.value().to_vec_f64().unwrap();
    let input = get(&st, "aa/color").to_vec_f64().unwrap();
    let changed = got.iter().zip(&input).filter(|(a, b)| a != b).count();
    assert!(changed > 100, "only {changed} pixels antialiased");
    assert_close("antialias output", &got, &want, 1e-9);
    let up = Var::constant(get(&st, "aa/up"));
    let g = out.mul(&up).unwrap().sum_all().unwrap().backward().unwrap();
    assert_close(
        "antialias d/dcolor",
        &g.get(&color).unwrap().to_vec_f64().unwrap(),
        &get(&st, "aa/grad_color").to_vec_f64().unwrap(),
        1e-9,
    );
    let gp = g.get(&pos).unwrap().to_vec_f64().unwrap();
    let want_gp = get(&st, "aa/grad_positions").to_vec_f64().unwrap();
    assert!(
        want_gp.iter().filter(|v| **v != 0.0).count() > 10,
        "reference has too few position gradients"
    );
    assert_close("antialias d/dpositions", &gp, &want_gp, 1e-9);
}

/// The sphere scene at a smaller size (finite differences evaluate it many times).
fn small_sphere(st: &safetensors::SafeTensors, w: usize, h: usize) -> Scene {
    let mut sc = scene(st, "fwd_sphere");
    let (sx, sy) = (
        w as f64 / sc.cameras[0].width as f64,
        h as f64 / sc.cameras[0].height as f64,
    );
    for c in &mut sc.cameras {
        *c = Camera::new(
            c.r_cw,
            c.t_cw,
            c.fx * sx,
            c.fy * sy,
            c.cx * sx,
            c.cy * sy,
            w,
            h,
        )
        .unwrap();
    }
    sc
}

#[test]
fn interpolate_gradients_match_finite_differences() {
    let st = fixture();
    let sc = small_sphere(&st, 24, 20);
    let rast = Arc::new(rasterize(&sc.positions, &sc.faces, &sc.cameras).unwrap());
    assert!(rast.tri_id.iter().filter(|&&t| t >= 0).count() > 100);
    let n = sc.positions.shape()[0];
    let attr = Rng(3).tensor(&[n, 3], -1.0, 1.0);
    let rep = gradcheck(
        |x| interpolate(&x[0], &x[1], &sc.faces, &rast, &sc.cameras),
        &[attr, sc.positions.clone()],
        1e-6,
    )
    .unwrap();
    assert!(rep.worst_error < 1e-6, "{rep}");
}

#[test]
fn texture_gradients_match_finite_differences() {
    let (c, th, tw) = (2, 5, 7);
    let mut rng = Rng(11);
    let tex = rng.tensor(&[c, th, tw], -1.0, 1.0);
    // uv over [−0.15, 1.15] (the clamped border included), away from texel-centre lines where
    // the bilinear weights' derivative jumps.
    let mut uv = Vec::new();
    let (v, h, w) = (2, 4, 5);
    for plane in 0..v * 2 {
        let n = if plane % 2 == 0 { tw } else { th };
        for _ in 0..h * w {
            loop {
                let t = rng.uniform(-0.15, 1.15);
                let s = t * n as f64 - 0.5;
                if (s - s.round()).abs() > 1e-3 {
                    uv.push(t);
                    break;
                }
            }
        }
    }
    let uv = Tensor::from_vec(uv, &[v, 2, h, w]).unwrap();
    let rep = gradcheck(|x| texture(&x[0], &x[1]), &[tex.clone(), uv.clone()], 1e-6).unwrap();
    assert!(rep.worst_error < 1e-7, "{rep}");
    // Exact values at texel centres and clamped outside.
    let tv = tex.to_vec_f64().unwrap();
    let uv0 = Tensor::from_vec(
        vec![0.5 / tw as f64, -3.0, 2.5 / th as f64, 9.0],
        &[1, 2, 1, 2],
    )
    .unwrap();
    let s = texture(&Var::constant(tex), &Var::constant(uv0))
        .unwrap()
        .value()
        .to_vec_f64()
        .unwrap();
    // Pixel 0: texel (row 2, col 0); pixel 1: u clamped to col 0, v clamped to the last row.
    assert_eq!(s[0], tv[2 * tw]);
    assert_eq!(s[1], tv[(th - 1) * tw]);
}

#[test]
fn antialias_gradients_match_finite_differences() {
    let st = fixture();
    let sc = small_sphere(&st, 32, 26);
    let rast = Arc::new(rasterize(&sc.positions, &sc.faces, &sc.cameras).unwrap());
    let color = Rng(5).tensor(&[sc.cameras.len(), 2, 26, 32], 0.0, 1.0);
    let rep = gradcheck(
        |x| antialias(&x[0], &x[1], &sc.faces, &rast, &sc.cameras),
        &[color, sc.positions.clone()],
        1e-6,
    )
    .unwrap();
    assert!(rep.worst_error < 1e-6, "{rep}");
}

/// Σ out·r and its gradient by central differences for every position, checking that no pixel
/// changes triangle under any perturbation (so the finite difference sees no discrete event).
#[test]
fn render_normals_alpha_gradients_match_finite_differences() {
    let st = fixture();
    let sc = small_sphere(&st, 26, 22);
    let base = rasterize(&sc.positions, &sc.faces, &sc.cameras).unwrap();
    let r = Rng(9).tensor(&[sc.cameras.len(), 4, 22, 26], -1.0, 1.0);
    let loss = |p: &Var| -> Var {
        render_normals_alpha(p, &sc.faces, &sc.cameras)
            .unwrap()
            .mul(&Var::constant(r.clone()))
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let p = Var::param(sc.positions.clone());
    let g = loss(&p).backward().unwrap();
    let analytic = g.get(&p).unwrap().to_vec_f64().unwrap();
    let x0 = sc.positions.to_vec_f64().unwrap();
    let eps = 1e-7;
    let mut worst = (0.0f64, 0, 0.0, 0.0);
    for j in 0..x0.len() {
        let eval = |d: f64| {
            let mut x = x0.clone();
            x[j] += d;
            let t = Tensor::from_vec(x, sc.positions.shape()).unwrap();
            let rr = rasterize(&t, &sc.faces, &sc.cameras).unwrap();
            let moved = rr.tri_id.iter().zip(&base.tri_id).position(|(a, b)| a != b);
            assert!(
                moved.is_none(),
                "element {j} ± {eps} changes the triangle of pixel {moved:?}"
            );
            lgaa_autodiff::no_grad(|| loss(&Var::constant(t)))
                .value()
                .to_scalar_f64()
                .unwrap()
        };
        let num = (eval(eps) - eval(-eps)) / (2.0 * eps);
        let e = (analytic[j] - num).abs() / num.abs().max(1.0);
        if e > worst.0 {
            worst = (e, j, analytic[j], num);
        }
    }
    assert!(
        worst.0 < 1e-6,
        "worst {:.3e} at element {}: analytic {}, numeric {}",
        worst.0,
        worst.1,
        worst.2,
        worst.3
    );
    assert!(analytic.iter().any(|v| v.abs() > 1e-3));
}

fn run_pipeline(threads: usize, sc: &Scene) -> Vec<Vec<u64>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let p = Var::param(sc.positions.clone());
        let img = render_normals_alpha(&p, &sc.faces, &sc.cameras).unwrap();
        let tex = Var::param(Rng(2).tensor(&[3, 9, 11], 0.0, 1.0));
        // uv from the rendered image's first two channels: texture on top of the renderer.
        let uv = img.narrow(1, 0, 2).unwrap();
        let t = texture(&tex, &uv).unwrap();
        let r = Var::constant(Rng(4).tensor(t.shape(), -1.0, 1.0));
        let r2 = Var::constant(Rng(6).tensor(img.shape(), -1.0, 1.0));
        let l = t
            .mul(&r)
            .unwrap()
            .sum_all()
            .unwrap()
            .add(&img.mul(&r2).unwrap().sum_all().unwrap())
            .unwrap();
        let g = l.backward().unwrap();
        let bits = |t: &Tensor| -> Vec<u64> {
            t.to_vec_f64()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        vec![
            bits(img.value()),
            bits(t.value()),
            bits(g.get(&p).unwrap()),
            bits(g.get(&tex).unwrap()),
        ]
    })
}

#[test]
fn outputs_and_gradients_are_bit_identical_on_one_and_two_threads() {
    let st = fixture();
    let sc = scene(&st, "fwd_sphere");
    let a = run_pipeline(1, &sc);
    let b = run_pipeline(2, &sc);
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(x == y, "result {k} differs between 1 and 2 threads");
    }
}

fn tetrahedron() -> (Tensor, Vec<[u32; 3]>) {
    // Faces CCW from outside; vertex 4 is in no face.
    let v = vec![
        0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 5.0, 5.0, 5.0,
    ];
    let faces = vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
    (Tensor::from_vec(v, &[5, 3]).unwrap(), faces)
}

#[test]
fn vertex_normals_of_a_tetrahedron_are_exact() {
    let (p, faces) = tetrahedron();
    let n = vertex_normals(&Var::constant(p.clone()), &faces)
        .unwrap()
        .value()
        .to_vec_f64()
        .unwrap();
    // At the origin the three axis faces (normals −x, −y, −z, each |cross| = 1); at (1, 0, 0) the
    // faces −y, −z and the slanted (1, 1, 1): sum (1, 0, 0); likewise for the others.
    let s = 1.0 / 3f64.sqrt();
    let want = [
        -s, -s, -s, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
    ];
    assert_close("tetrahedron normals", &n, &want, 1e-15);
    let rep = gradcheck(
        |x| vertex_normals(&x[0], &faces),
        &[p.narrow(0, 0, 4).unwrap().contiguous().unwrap()],
        1e-6,
    );
    assert!(rep.unwrap().worst_error < 1e-7);
    // A general mesh: the sphere scene.
    let st = fixture();
    let sc = scene(&st, "fwd_sphere");
    let rep = gradcheck(
        |x| vertex_normals(&x[0], &sc.faces),
        std::slice::from_ref(&sc.positions),
        1e-6,
    )
    .unwrap();
    assert!(rep.worst_error < 1e-7, "{rep}");
}

#[test]
fn bad_inputs_are_errors_naming_the_argument() {
    let st = fixture();
    let sc = scene(&st, "fwd_sphere");
    let err = |r: lgaa_tensor::Result<Rasterization>| r.expect_err("expected an error").to_string();
    let mut bad_faces = sc.faces.clone();
    bad_faces[3][1] = 9999;
    assert!(err(rasterize(&sc.positions, &bad_faces, &sc.cameras)).contains("faces: face 3"));
    let mut v = sc.positions.to_vec_f64().unwrap();
    v[7] = f64::NAN;
    let nan = Tensor::from_vec(v, sc.positions.shape()).unwrap();
    assert!(err(rasterize(&nan, &sc.faces, &sc.cameras)).contains("positions: vertex 2"));
    let flat = sc.positions.reshape(&[sc.positions.numel()]).unwrap();
    assert!(err(rasterize(&flat, &sc.faces, &sc.cameras)).contains("positions"));
    let mut cams = sc.cameras.clone();
    cams[1] = Camera::new(cams[1].r_cw, cams[1].t_cw, 50.0, 50.0, 10.0, 10.0, 20, 20).unwrap();
    assert!(err(rasterize(&sc.positions, &sc.faces, &cams)).contains("cameras: camera 1"));
    assert!(err(rasterize(&sc.positions, &sc.faces, &[])).contains("cameras"));
    let rast = Arc::new(rasterize(&sc.positions, &sc.faces, &sc.cameras).unwrap());
    let pos = Var::constant(sc.positions.clone());
    let wrong = Var::constant(Tensor::zeros(&[2, 3, 5, 5], DType::F64, &Device::Cpu).unwrap());
    let e = antialias(&wrong, &pos, &sc.faces, &rast, &sc.cameras).unwrap_err();
    assert!(e.to_string().contains("color"), "{e}");
    let attr = Var::constant(Tensor::zeros(&[3, 2], DType::F64, &Device::Cpu).unwrap());
    let e = interpolate(&attr, &pos, &sc.faces, &rast, &sc.cameras).unwrap_err();
    assert!(e.to_string().contains("attr"), "{e}");
    let e = interpolate(&pos, &pos, &sc.faces, &rast, &sc.cameras[..1]).unwrap_err();
    assert!(e.to_string().contains("rasterization"), "{e}");
    let uv =
        Var::constant(Tensor::full(f64::NAN, &[1, 2, 2, 2], DType::F64, &Device::Cpu).unwrap());
    let tex = Var::constant(Tensor::zeros(&[1, 2, 2], DType::F64, &Device::Cpu).unwrap());
    let e = texture(&tex, &uv).unwrap_err();
    assert!(e.to_string().contains("uv"), "{e}");
    let e = texture(&tex, &tex).unwrap_err();
    assert!(e.to_string().contains("uv"), "{e}");
}

#[test]
fn f32_inputs_give_f32_outputs_close_to_f64() {
    let st = fixture();
    let sc = small_sphere(&st, 24, 20);
    // The same geometry in both: the f32 values, widened for the f64 run.
    let p32 = Var::param(sc.positions.to_dtype(DType::F32).unwrap());
    let p64 = Var::param(p32.value().to_dtype(DType::F64).unwrap());
    let a = render_normals_alpha(&p64, &sc.faces, &sc.cameras).unwrap();
    let b = render_normals_alpha(&p32, &sc.faces, &sc.cameras).unwrap();
    assert_eq!(b.value().dtype(), DType::F32);
    assert_close(
        "f32 vs f64 image",
        &b.value().to_vec_f64().unwrap(),
        &a.value().to_vec_f64().unwrap(),
        1e-5,
    );
    let g = b.sum_all().unwrap().backward().unwrap();
    assert_eq!(g.get(&p32).unwrap().dtype(), DType::F32);
}
