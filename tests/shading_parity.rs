//! Deferred shading (`lgaa_shading`) against the independent PyTorch/NumPy implementation in
//! `tests/reference/shading_reference.py` (f64): environment preprocessing, trilinear seamless cube
//! sampling (values and gradients to directions, level coordinate and texels), the generated BRDF
//! LUT against Gauss–Legendre quadrature, and the full shading formula with every gradient. Plus
//! finite-difference checks, analytic cases and bad inputs.

mod common;
use common::{compare, fixtures_dir};
use lgaa_autodiff::{gradcheck, Var};
use lgaa_shading::{
    cube_sample, lut_lookup, shade, BrdfLut, CubeMap, EnvLight, EnvOptions, Frame, GBuffer,
    LatLong, LUT_SAMPLES, LUT_SIZE,
};
use lgaa_tensor::{safetensors, DType, Device, Tensor};
use std::sync::Arc;

fn fixture() -> safetensors::SafeTensors {
    safetensors::load(fixtures_dir().join("shading.safetensors"))
        .expect("run tests/reference/shading_reference.py")
}

fn opts(resolution: usize, min_resolution: usize, frame: Frame) -> EnvOptions {
    EnvOptions {
        resolution,
        min_resolution,
        cutoff: 0.99,
        frame,
        dtype: DType::F64,
    }
}

fn reference_env(st: &safetensors::SafeTensors) -> EnvLight {
    let ll = st.get("env/latlong").unwrap();
    let (h, w) = (ll.shape()[0], ll.shape()[1]);
    let ll = LatLong::new(w, h, ll.to_vec_f64().unwrap(), "fixture").unwrap();
    EnvLight::from_latlong(&ll, &opts(32, 4, Frame::ZUp)).unwrap()
}

#[test]
fn environment_preprocessing_matches_reference() {
    let st = fixture();
    let ll = st.get("env/latlong").unwrap();
    let (h, w) = (ll.shape()[0], ll.shape()[1]);
    let ll = LatLong::new(w, h, ll.to_vec_f64().unwrap(), "fixture").unwrap();
    let base = ll.to_cube(32);
    let base_t = Tensor::from_vec(base.data.clone(), &[6, 32, 32, 3]).unwrap();
    let mut failures = vec![];
    failures.extend(compare(
        "base cube",
        &base_t,
        st.get("env/base").unwrap(),
        1e-12,
    ));
    let env = EnvLight::from_cube(&base, &opts(32, 4, Frame::ZUp)).unwrap();
    assert_eq!(env.specular.len(), 4);
    for (i, s) in env.specular.iter().enumerate() {
        failures.extend(compare(
            &format!("specular level {i}"),
            s.value(),
            st.get(&format!("env/specular{i}")).unwrap(),
            1e-10,
        ));
    }
    failures.extend(compare(
        "irradiance",
        env.irradiance.value(),
        st.get("env/irradiance").unwrap(),
        1e-10,
    ));
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn cube_sampling_matches_reference() {
    let st = fixture();
    let levels: Vec<Var> = (0..4)
        .map(|i| Var::param(st.get(&format!("env/specular{i}")).unwrap().clone()))
        .collect();
    let dirs = Var::param(st.get("sample/dirs").unwrap().clone());
    let lod = Var::param(st.get("sample/lod").unwrap().clone());
    let out = cube_sample(&levels, &dirs, Some(&lod), Frame::YUp.world_to_env()).unwrap();
    let mut failures = vec![];
    failures.extend(compare(
        "sample value",
        out.value(),
        st.get("sample/out").unwrap(),
        1e-12,
    ));
    let g = out
        .mul(&Var::constant(st.get("sample/up").unwrap().clone()))
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    failures.extend(compare(
        "grad dirs",
        g.get(&dirs).unwrap(),
        st.get("sample/grad_dirs").unwrap(),
        1e-10,
    ));
    failures.extend(compare(
        "grad lod",
        g.get(&lod).unwrap(),
        st.get("sample/grad_lod").unwrap(),
        1e-10,
    ));
    for (i, l) in levels.iter().enumerate() {
        failures.extend(compare(
            &format!("grad level {i}"),
            g.get(l).unwrap(),
            st.get(&format!("sample/grad_level{i}")).unwrap(),
            1e-12,
        ));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Largest |ours − quadrature| over the reference texels (A and B lie in [0, 1]).
fn lut_error(lut: &BrdfLut, st: &safetensors::SafeTensors) -> (f64, usize) {
    let idx = st.get("lut/idx").unwrap().to_vec::<i64>().unwrap();
    let val = st.get("lut/val").unwrap().to_vec_f64().unwrap();
    let mut worst = (0.0, 0);
    for (k, &i) in idx.iter().enumerate() {
        let (row, col) = (i as usize / LUT_SIZE, i as usize % LUT_SIZE);
        let ours = lut.get(row, col);
        for c in 0..2 {
            let e = (ours[c] - val[k * 2 + c]).abs();
            if e > worst.0 {
                worst = (e, i as usize);
            }
        }
    }
    worst
}

/// The generator itself (not `BrdfLut::global()`, which may read a table cached on disk by an earlier
/// run) against the reference's quadrature.
#[test]
fn brdf_lut_matches_quadrature() {
    let st = fixture();
    let (e, i) = lut_error(&BrdfLut::generate(LUT_SAMPLES), &st);
    eprintln!(
        "LUT ({LUT_SAMPLES} Hammersley samples): worst |error| {e:.3e} at row {} col {}",
        i / LUT_SIZE,
        i % LUT_SIZE
    );
    assert!(
        e < 2e-3,
        "LUT error {e:.3e} at row {} col {}",
        i / LUT_SIZE,
        i % LUT_SIZE
    );
}

/// The table every user gets (`BrdfLut::global()`: the disk cache when present, else generated and
/// cached) is the generator's, bit for bit: a cache written by another version of the generator
/// under the same name would fail here.
#[test]
fn brdf_lut_global_table_is_the_generators() {
    let fresh = BrdfLut::generate(LUT_SAMPLES);
    let global = BrdfLut::global();
    let i =
        (0..LUT_SIZE * LUT_SIZE * 2).find(|&i| fresh.data[i].to_bits() != global.data[i].to_bits());
    if let Some(i) = i {
        panic!(
            "{}: element {i} is {} but the generator gives {}",
            BrdfLut::cache_path().display(),
            global.data[i],
            fresh.data[i]
        );
    }
}

fn var(st: &safetensors::SafeTensors, k: &str) -> Var {
    Var::param(st.get(&format!("shade/{k}")).unwrap().clone())
}

#[test]
fn shading_matches_reference() {
    let st = fixture();
    let mut env = reference_env(&st);
    env.specular = env
        .specular
        .iter()
        .map(|v| Var::param(v.value().clone()))
        .collect();
    env.irradiance = Var::param(env.irradiance.value().clone());
    // The reference integrates the LUT texels it needs by quadrature; use exactly those values so
    // this test checks the shading (the LUT's own accuracy is `brdf_lut_matches_quadrature`).
    let mut lut = (*BrdfLut::global()).clone();
    let idx = st.get("lut/idx").unwrap().to_vec::<i64>().unwrap();
    let val = st.get("lut/val").unwrap().to_vec_f64().unwrap();
    for (k, &i) in idx.iter().enumerate() {
        lut.data[i as usize * 2] = val[k * 2];
        lut.data[i as usize * 2 + 1] = val[k * 2 + 1];
    }
    let lut = Arc::new(lut);
    let g = GBuffer {
        albedo: var(&st, "albedo"),
        metallic: var(&st, "metallic"),
        roughness: var(&st, "roughness"),
        normal: var(&st, "normal"),
        view_dir: var(&st, "view_dir"),
        alpha: Some(var(&st, "alpha")),
        occlusion: Some(var(&st, "occlusion")),
        indirect: Some(var(&st, "indirect")),
    };
    let bg = st.get("shade/background").unwrap().to_vec_f64().unwrap();
    let out = shade(&g, &env, &lut, [bg[0], bg[1], bg[2]]).unwrap();
    let mut failures = vec![];
    failures.extend(compare(
        "shade value",
        out.value(),
        st.get("shade/out").unwrap(),
        1e-10,
    ));
    let grads = out
        .mul(&Var::constant(st.get("shade/up").unwrap().clone()))
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let inputs = [
        ("albedo", &g.albedo),
        ("metallic", &g.metallic),
        ("roughness", &g.roughness),
        ("normal", &g.normal),
        ("view_dir", &g.view_dir),
        ("alpha", g.alpha.as_ref().unwrap()),
        ("occlusion", g.occlusion.as_ref().unwrap()),
        ("indirect", g.indirect.as_ref().unwrap()),
    ];
    for (k, v) in inputs {
        failures.extend(compare(
            &format!("grad {k}"),
            grads.get(v).unwrap(),
            st.get(&format!("shade/grad_{k}")).unwrap(),
            1e-9,
        ));
    }
    for (i, s) in env.specular.iter().enumerate() {
        failures.extend(compare(
            &format!("grad specular {i}"),
            grads.get(s).unwrap(),
            st.get(&format!("shade/grad_specular{i}")).unwrap(),
            1e-10,
        ));
    }
    failures.extend(compare(
        "grad irradiance",
        grads.get(&env.irradiance).unwrap(),
        st.get("shade/grad_irradiance").unwrap(),
        1e-10,
    ));
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// A small smooth environment (lat-long 32×16) with a bright lobe.
fn synthetic_latlong(sun: [f64; 3]) -> LatLong {
    let (w, h) = (32, 16);
    let mut data = vec![];
    for j in 0..h {
        for i in 0..w {
            let (th, ph) = (
                (j as f64 + 0.5) / h as f64 * std::f64::consts::PI,
                ((i as f64 + 0.5) / w as f64 - 0.5) * 2.0 * std::f64::consts::PI,
            );
            let d = [th.sin() * ph.sin(), th.cos(), -th.sin() * ph.cos()];
            let c = d[0] * sun[0] + d[1] * sun[1] + d[2] * sun[2];
            let lobe = 20.0 * (8.0 * (c - 1.0)).exp();
            data.extend([0.3 + 0.2 * d[1] + lobe, 0.4 + 0.1 * d[0] + lobe, 0.5 + lobe]);
        }
    }
    LatLong::new(w, h, data, "synthetic").unwrap()
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|x| x / n)
}

#[test]
fn shade_gradients_match_finite_differences() {
    // f64, away from the kinks: roughness not near 0.08 or 0.5, n·v well above the 1e-4 clamp.
    let ll = synthetic_latlong(unit([0.3, 0.8, -0.5]));
    let env = EnvLight::from_latlong(&ll, &opts(8, 2, Frame::ZUp)).unwrap();
    let lut = BrdfLut::global();
    let t = |v: &[f64], c: usize| Tensor::from_vec(v.to_vec(), &[1, c, 2, 3]).unwrap();
    let albedo = t(
        &[
            0.8, 0.2, 0.5, 0.3, 0.9, 0.1, 0.4, 0.6, 0.7, 0.2, 0.5, 0.3, 0.6, 0.1, 0.9, 0.4, 0.2,
            0.8,
        ],
        3,
    );
    let metallic = t(&[0.1, 0.9, 0.5, 0.3, 0.7, 0.0], 1);
    let rough = t(&[0.2, 0.35, 0.7, 0.9, 0.62, 0.3], 1);
    let normal = t(
        &[
            0.2, -0.4, 0.7, 0.1, 0.5, -0.3, 0.1, 0.8, -0.2, 0.6, 0.3, 0.5, 0.9, 0.3, 0.5, 0.7, 0.2,
            0.8,
        ],
        3,
    );
    let view = t(
        &[
            0.5, -0.2, 0.9, 0.4, 0.9, -0.1, 0.3, 0.6, 0.1, 0.8, 0.2, 0.7, 1.0, 0.4, 0.6, 0.5, 0.6,
            0.9,
        ],
        3,
    );
    let alpha = t(&[0.9, 0.5, 1.0, 0.3, 0.7, 0.8], 1);
    let occl = t(&[0.2, 0.5, 0.1, 0.7, 0.4, 0.9], 1);
    let indirect = t(
        &[
            0.5, 1.2, 0.3, 0.8, 0.2, 1.1, 0.4, 0.9, 0.6, 0.3, 1.0, 0.7, 0.2, 0.5, 0.8, 1.3, 0.1,
            0.6,
        ],
        3,
    );
    // Irrational offsets keep directions off texel centres (e.g. a face coordinate of exactly 0.5 is a
    // texel centre of a 2² face, where bilinear interpolation has a kink).
    let jitter = |t: Tensor, k: f64| {
        let v: Vec<f64> = t
            .to_vec_f64()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(i, x)| x + 0.0137 * ((i as f64 + k) * 1.618).sin())
            .collect();
        Tensor::from_vec(v, t.shape()).unwrap()
    };
    let (normal, view) = (jitter(normal, 1.0), jitter(view, 2.0));
    let mut inputs = vec![albedo, metallic, rough, normal, view, alpha, occl, indirect];
    inputs.extend(env.specular.iter().map(|v| v.value().clone()));
    inputs.push(env.irradiance.value().clone());
    let m = env.specular.len();
    let w2e = env.world_to_env;
    let report = gradcheck(
        |x: &[Var]| {
            let g = GBuffer {
                albedo: x[0].clone(),
                metallic: x[1].clone(),
                roughness: x[2].clone(),
                normal: x[3].clone(),
                view_dir: x[4].clone(),
                alpha: Some(x[5].clone()),
                occlusion: Some(x[6].clone()),
                indirect: Some(x[7].clone()),
            };
            let env = EnvLight {
                specular: x[8..8 + m].to_vec(),
                irradiance: x[8 + m].clone(),
                world_to_env: w2e,
            };
            shade(&g, &env, &lut, [0.1, 0.2, 0.3])
        },
        &inputs,
        1e-6,
    )
    .unwrap();
    assert!(report.worst_error < 1e-6, "{report}");
}

#[test]
fn lut_lookup_gradients_match_finite_differences() {
    let lut = BrdfLut::global();
    let nv = Tensor::from_vec(vec![0.3, 0.71, 0.05, 0.93], &[1, 1, 2, 2]).unwrap();
    let r = Tensor::from_vec(vec![0.4, 0.12, 0.8, 0.55], &[1, 1, 2, 2]).unwrap();
    let report = gradcheck(|x: &[Var]| lut_lookup(&lut, &x[0], &x[1]), &[nv, r], 1e-7).unwrap();
    assert!(report.worst_error < 1e-6, "{report}");
}

#[test]
fn uniform_environment_gives_its_value_for_any_direction() {
    let value = [0.5, 1.0, 2.0];
    let ll = LatLong::new(16, 8, (0..16 * 8).flat_map(|_| value).collect(), "uniform").unwrap();
    let env = EnvLight::from_latlong(&ll, &opts(16, 4, Frame::ZUp)).unwrap();
    let dirs = Tensor::randn(5, 0.0, 1.0, &[2, 3, 7], DType::F64, &Device::Cpu).unwrap();
    let rough = Tensor::rand(6, 0.0, 1.0, &[2, 1, 7], DType::F64, &Device::Cpu).unwrap();
    let irr = env.irradiance(&Var::constant(dirs.clone())).unwrap();
    let spec = env
        .specular(&Var::constant(dirs), &Var::constant(rough))
        .unwrap();
    for (what, t) in [("irradiance", irr), ("specular", spec)] {
        let v = t.value().to_vec_f64().unwrap();
        for (i, x) in v.iter().enumerate() {
            let want = value[(i / 7) % 3];
            assert!(
                (x - want).abs() < 1e-12,
                "{what} element {i}: {x} vs {want}"
            );
        }
    }
}

#[test]
fn metallic_mirror_reflects_the_environment_direction() {
    let sun = unit([0.4, 0.7, -0.6]);
    let env = EnvLight::from_latlong(&synthetic_latlong(sun), &opts(16, 4, Frame::YUp)).unwrap();
    let lut = BrdfLut::global();
    // Pixel 0 reflects the view into the sun (n = ‖v + s‖); pixel 1 into the opposite direction.
    let v = unit([0.1, 0.2, 0.9]);
    let n0 = unit([v[0] + sun[0], v[1] + sun[1], v[2] + sun[2]]);
    let n1 = unit([v[0] - sun[0], v[1] - sun[1], v[2] - sun[2]]);
    let img = |a: [f64; 3], b: [f64; 3]| {
        Var::constant(
            Tensor::from_vec(vec![a[0], b[0], a[1], b[1], a[2], b[2]], &[1, 3, 1, 2]).unwrap(),
        )
    };
    let ones = |c: usize, x: f64| {
        Var::constant(Tensor::full(x, &[1, c, 1, 2], DType::F64, &Device::Cpu).unwrap())
    };
    let g = GBuffer {
        albedo: ones(3, 1.0),
        metallic: ones(1, 1.0),
        roughness: ones(1, 0.0),
        normal: img(n0, n1),
        view_dir: img(v, v),
        alpha: None,
        occlusion: None,
        indirect: None,
    };
    let rgb = shade(&g, &env, &lut, [0.0; 3])
        .unwrap()
        .value()
        .to_vec_f64()
        .unwrap();
    let direct = cube_sample(
        &env.specular[..1],
        &img(sun, sun.map(|x| -x)),
        None,
        Frame::YUp.world_to_env(),
    )
    .unwrap()
    .value()
    .to_vec_f64()
    .unwrap();
    for c in 0..3 {
        for p in 0..2 {
            // F0 = albedo = 1 and r = 0: rgb = (A + B)·L₀(R) with A + B within 0.5% of 1 at this n·v.
            let (ours, want) = (rgb[c * 2 + p], direct[c * 2 + p]);
            assert!(
                (ours / want - 1.0).abs() < 5e-3,
                "channel {c} pixel {p}: {ours} vs level-0 radiance {want}"
            );
        }
        assert!(
            rgb[c * 2] > 10.0 * rgb[c * 2 + 1],
            "the sun reflection {} is not brighter than the opposite {}",
            rgb[c * 2],
            rgb[c * 2 + 1]
        );
    }
}

#[test]
fn real_hdr_environment_loads_and_preprocesses() {
    let path = fixtures_dir().join("envmaps/mud_road_puresky_1k.hdr");
    let ll = LatLong::load(&path).unwrap();
    assert_eq!((ll.width, ll.height, ll.clamped), (1024, 512, 0));
    assert!(ll.data.iter().all(|v| v.is_finite() && *v >= 0.0));
    let env = EnvLight::from_latlong(&ll, &opts(32, 8, Frame::ZUp)).unwrap();
    // A sky environment: in the z-up world, light from +z (up) exceeds light from −z (the ground).
    let dirs = Var::constant(
        Tensor::from_vec(vec![0.0, 0.0, 1.0, -1.0, 0.0, 0.0], &[1, 3, 1, 2])
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap(),
    );
    let e = env.irradiance(&dirs).unwrap().value().to_vec_f64().unwrap();
    assert!(
        e[0] > e[1] && e[2] > e[3] && e[4] > e[5],
        "irradiance up {:?} vs down {:?}",
        [e[0], e[2], e[4]],
        [e[1], e[3], e[5]]
    );
}

fn write_exr(path: &std::path::Path, w: u32, h: u32, f: impl Fn(usize) -> f32) {
    let data: Vec<f32> = (0..(w * h * 3) as usize).map(f).collect();
    image::Rgb32FImage::from_raw(w, h, data)
        .unwrap()
        .save(path)
        .unwrap();
}

#[test]
fn bad_environment_files_are_refused_with_clear_errors() {
    let dir = std::env::temp_dir().join(format!("lgaa-shading-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let err = |p: &std::path::Path| {
        LatLong::load(p)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };

    let png = dir.join("ldr.png");
    image::RgbImage::from_pixel(8, 4, image::Rgb([10, 20, 30]))
        .save(&png)
        .unwrap();
    assert!(err(&png).contains("must be HDR"), "{}", err(&png));

    let square = dir.join("square.exr");
    write_exr(&square, 6, 6, |_| 1.0);
    assert!(err(&square).contains("2:1"), "{}", err(&square));

    let nan = dir.join("nan.exr");
    write_exr(&nan, 8, 4, |i| if i == 3 * 9 + 1 { f32::NAN } else { 1.0 });
    let e = err(&nan);
    assert!(e.contains("non-finite") && e.contains("x 1, y 1"), "{e}");

    let neg = dir.join("negative.exr");
    write_exr(&neg, 8, 4, |i| if i % 7 == 0 { -0.5 } else { 2.0 });
    let ll = LatLong::load(&neg).unwrap();
    assert_eq!(ll.clamped, (0..96).filter(|i| i % 7 == 0).count());
    assert!(ll.data.iter().all(|v| *v >= 0.0));

    assert!(err(&dir.join("missing.hdr")).contains("missing.hdr"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn shade_rejects_bad_inputs() {
    let env = EnvLight::from_cube(
        &CubeMap::from_fn(8, 3, |_, o| o.fill(1.0)),
        &opts(8, 2, Frame::YUp),
    )
    .unwrap();
    let lut = BrdfLut::global();
    let c = |ch: usize, x: f64| {
        Var::constant(Tensor::full(x, &[1, ch, 2, 2], DType::F64, &Device::Cpu).unwrap())
    };
    let good = GBuffer {
        albedo: c(3, 0.5),
        metallic: c(1, 0.0),
        roughness: c(1, 0.5),
        normal: c(3, 1.0),
        view_dir: c(3, 1.0),
        alpha: None,
        occlusion: None,
        indirect: None,
    };
    assert!(shade(&good, &env, &lut, [0.0; 3]).is_ok());
    let msg = |g: GBuffer| {
        shade(&g, &env, &lut, [0.0; 3])
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    let wrong = Var::constant(Tensor::zeros(&[1, 1, 3, 2], DType::F64, &Device::Cpu).unwrap());
    assert!(msg(GBuffer {
        roughness: wrong,
        ..good.clone()
    })
    .contains("roughness must be"));
    assert!(msg(GBuffer {
        occlusion: Some(c(1, 0.5)),
        ..good.clone()
    })
    .contains("occlusion and indirect"));
    assert!(msg(GBuffer {
        normal: c(3, 0.0),
        ..good.clone()
    })
    .contains("zero or not finite"));
    let few = EnvOptions {
        resolution: 8,
        min_resolution: 4,
        ..opts(8, 4, Frame::YUp)
    };
    assert!(EnvLight::from_cube(&CubeMap::from_fn(8, 3, |_, o| o.fill(1.0)), &few).is_err());
}

#[test]
fn spherical_filters_have_exact_adjoints() {
    // <F x, y> = <x, Fᵀ y> for random x, y: the backward of the preprocessing is the exact transpose.
    use lgaa_shading::cube::SphericalFilter;
    let s = 8;
    let n = 6 * s * s * 3;
    let x = Tensor::randn(11, 0.0, 1.0, &[n], DType::F64, &Device::Cpu)
        .unwrap()
        .to_vec_f64()
        .unwrap();
    let y = Tensor::randn(12, 0.0, 1.0, &[n], DType::F64, &Device::Cpu)
        .unwrap()
        .to_vec_f64()
        .unwrap();
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).sum::<f64>();
    for (name, f) in [
        ("irradiance", SphericalFilter::irradiance(s)),
        ("ggx 0.08", SphericalFilter::ggx(s, 0.08, 0.99).unwrap()),
        ("ggx 0.4", SphericalFilter::ggx(s, 0.4, 0.99).unwrap()),
        ("ggx 1.0", SphericalFilter::ggx(s, 1.0, 0.99).unwrap()),
        (
            "cached ggx 0.4",
            SphericalFilter::ggx(s, 0.4, 0.99).unwrap().cached(),
        ),
        ("cached irradiance", SphericalFilter::irradiance(s).cached()),
    ] {
        let lhs = dot(&f.apply(&x, 3), &y);
        let rhs = dot(&x, &f.apply_transpose(&y, 3));
        assert!(
            (lhs - rhs).abs() <= 1e-12 * lhs.abs().max(1.0),
            "{name}: <Fx, y> = {lhs}, <x, Fᵀy> = {rhs}"
        );
    }
}

#[test]
fn shading_gradients_reach_the_base_cube() {
    // Finite differences of a shaded image with respect to the texels of the base cube, through the
    // mips, the GGX prefilter and the irradiance convolution.
    use lgaa_shading::EnvBuilder;
    let lut = BrdfLut::global();
    let builder = EnvBuilder::new(&opts(8, 2, Frame::ZUp)).unwrap();
    assert_eq!(builder.levels(), 3);
    let base = Tensor::rand(21, 0.2, 2.0, &[6, 8, 8, 3], DType::F64, &Device::Cpu).unwrap();
    let cpu = |seed, lo, hi, shape: &[usize]| {
        Tensor::rand(seed, lo, hi, shape, DType::F64, &Device::Cpu).unwrap()
    };
    let albedo = cpu(1, 0.1, 0.9, &[1, 3, 3, 4]);
    let metallic = cpu(2, 0.1, 0.9, &[1, 1, 3, 4]);
    // Roughness away from the mip kinks at 0.08 and 0.5.
    let rough = cpu(3, 0.15, 0.45, &[1, 1, 3, 4]);
    let normal = Tensor::randn(4, 0.0, 1.0, &[1, 3, 3, 4], DType::F64, &Device::Cpu).unwrap();
    let view = Tensor::randn(5, 0.0, 1.0, &[1, 3, 3, 4], DType::F64, &Device::Cpu).unwrap();
    let g = GBuffer {
        albedo: Var::constant(albedo),
        metallic: Var::constant(metallic),
        roughness: Var::constant(rough),
        normal: Var::constant(normal),
        view_dir: Var::constant(view),
        alpha: None,
        occlusion: None,
        indirect: None,
    };
    let report = gradcheck(
        |x: &[Var]| shade(&g, &builder.build(&x[0])?, &lut, [0.0; 3]),
        &[base],
        1e-6,
    )
    .unwrap();
    assert!(report.worst_error < 1e-7, "{report}");
}

#[test]
fn srgb_transfer_functions_invert_each_other_and_have_correct_gradients() {
    use lgaa_shading::{srgb_decode, srgb_encode};
    // Away from the kinks (0.0031308 encoded side, 0.04045 decoded side) and the clamps.
    let x = Tensor::from_vec(vec![0.001, 0.002, 0.01, 0.2, 0.5, 0.93], &[1, 1, 2, 3]).unwrap();
    let enc = gradcheck(
        |v: &[Var]| srgb_encode(&v[0]),
        std::slice::from_ref(&x),
        1e-7,
    )
    .unwrap();
    assert!(enc.worst_error < 1e-6, "{enc}");
    let dec = gradcheck(
        |v: &[Var]| srgb_decode(&v[0]),
        std::slice::from_ref(&x),
        1e-7,
    )
    .unwrap();
    assert!(dec.worst_error < 1e-6, "{dec}");
    let round = srgb_decode(&srgb_encode(&Var::constant(x.clone())).unwrap()).unwrap();
    for (a, b) in round
        .value()
        .to_vec_f64()
        .unwrap()
        .iter()
        .zip(x.to_vec_f64().unwrap())
    {
        assert!((a - b).abs() < 1e-6, "decode(encode({b})) = {a}");
    }
    // The published constants: encode(0.5) = 0.735357…, decode(0.5) = 0.214041….
    let half = Var::constant(Tensor::from_vec(vec![0.5], &[1]).unwrap());
    let e = srgb_encode(&half).unwrap().value().to_vec_f64().unwrap()[0];
    let d = srgb_decode(&half).unwrap().value().to_vec_f64().unwrap()[0];
    assert!(
        (e - 0.735_356_983).abs() < 1e-8 && (d - 0.214_041_14).abs() < 1e-8,
        "{e} {d}"
    );
}

#[test]
fn cached_filters_match_the_direct_ones() {
    use lgaa_shading::cube::SphericalFilter;
    let s = 8;
    let x = Tensor::rand(13, 0.0, 2.0, &[6 * s * s * 3], DType::F64, &Device::Cpu)
        .unwrap()
        .to_vec_f64()
        .unwrap();
    for r in [0.08, 0.3, 1.0] {
        let direct = SphericalFilter::ggx(s, r, 0.99).unwrap();
        let (a, b) = (direct.apply(&x, 3), direct.cached().apply(&x, 3));
        let worst = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs() / p.abs().max(1e-3))
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "roughness {r}: relative difference {worst}");
    }
}
