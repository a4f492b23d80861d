//! The tiled 2DGS rasterizer (`lgaa_render::render_splats`) against an independent dense PyTorch
//! float64 implementation of the same rules differentiated by autograd (fixtures from
//! `tests/reference/gs2d_reference.py`): every output image, and the gradients of `Σ out·up` (a
//! random upstream gradient per output) with respect to positions, quaternions, scales, opacity,
//! features and background.
//!
//! The reference redraws its scenes until every (pixel, splat) decision is ≥ 1e-6 (relative) away
//! from its threshold, so both sides take the same discrete branches and differ only by f64 rounding
//! in a different operation order: tolerance 1e-9 on `|ours − ref| / (|ref| + 0.01·max|ref|)`.

mod common;
use common::{compare, fixtures_dir, worst};
use glam::{DMat3, DVec3};
use lgaa_autodiff::Var;
use lgaa_render::{render_splats, Camera};
use lgaa_tensor::{safetensors, Tensor};
use serde_json::Value;

const TOL: f64 = 1e-9;
const INPUTS: [&str; 6] = [
    "positions",
    "quaternions",
    "scales",
    "opacity",
    "features",
    "background",
];
const OUTPUTS: [&str; 7] = [
    "features",
    "alpha",
    "depth",
    "median_depth",
    "normal_cam",
    "normal_world",
    "distortion",
];

fn cameras(get: &dyn Fn(&str) -> Tensor, w: usize, h: usize) -> Vec<Camera> {
    let r = get("cam_r_cw").to_vec_f64().unwrap();
    let t = get("cam_t_cw").to_vec_f64().unwrap();
    let k = get("cam_intrinsics").to_vec_f64().unwrap();
    (0..t.len() / 3)
        .map(|v| {
            // The fixture stores R_cw row-major; glam matrices are built from columns.
            let r = DMat3::from_cols_array(&r[9 * v..9 * v + 9].try_into().unwrap()).transpose();
            let t = DVec3::new(t[3 * v], t[3 * v + 1], t[3 * v + 2]);
            Camera::new(
                r,
                t,
                k[4 * v],
                k[4 * v + 1],
                k[4 * v + 2],
                k[4 * v + 3],
                w,
                h,
            )
            .expect("fixture camera")
        })
        .collect()
}

#[test]
fn render_splats_matches_dense_torch_reference_outputs_and_gradients() {
    let st = safetensors::load(fixtures_dir().join("gs2d.safetensors"))
        .expect("run tests/reference/gs2d_reference.py");
    let cases: Value = serde_json::from_str(&st.metadata["cases"]).expect("cases metadata");
    let mut failures = vec![];
    let mut checked = 0;
    let mut worst_seen = (0.0f64, String::new());
    let mut track = |what: String, ours: &Tensor, theirs: &Tensor| {
        let (e, _) = worst(&ours.to_vec_f64().unwrap(), &theirs.to_vec_f64().unwrap());
        if e > worst_seen.0 {
            worst_seen = (e, what);
        }
    };
    for c in cases.as_array().expect("case list") {
        let name = c["name"].as_str().unwrap();
        let get = |k: &str| {
            st.get(&format!("{name}/{k}"))
                .unwrap_or_else(|e| panic!("{e}"))
                .clone()
        };
        let (w, h) = (
            c["width"].as_u64().unwrap() as usize,
            c["height"].as_u64().unwrap() as usize,
        );
        let cams = cameras(&get, w, h);
        let xs: Vec<Var> = INPUTS.iter().map(|k| Var::param(get(k))).collect();
        let out = render_splats(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], &xs[5], &cams).unwrap();
        let outs = [
            &out.features,
            &out.alpha,
            &out.depth,
            &out.median_depth,
            &out.normal_cam,
            &out.normal_world,
            &out.distortion,
        ];
        let mut loss: Option<Var> = None;
        for (k, o) in OUTPUTS.iter().zip(outs) {
            failures.extend(compare(
                &format!("{name} {k}"),
                o.value(),
                &get(&format!("out_{k}")),
                TOL,
            ));
            track(format!("{name} {k}"), o.value(), &get(&format!("out_{k}")));
            let term = o
                .mul(&Var::constant(get(&format!("up_{k}"))))
                .unwrap()
                .sum_all()
                .unwrap();
            loss = Some(match loss {
                Some(l) => l.add(&term).unwrap(),
                None => term,
            });
            checked += 1;
        }
        let g = loss.unwrap().backward().unwrap();
        for (k, x) in INPUTS.iter().zip(&xs) {
            let ours = g
                .get(x)
                .unwrap_or_else(|| panic!("{name}: no gradient for {k}"));
            failures.extend(compare(
                &format!("{name} grad {k}"),
                ours,
                &get(&format!("grad_{k}")),
                TOL,
            ));
            track(format!("{name} grad {k}"), ours, &get(&format!("grad_{k}")));
            checked += 1;
        }
        // The reference asserts its scenes exercise these regimes; check the metadata says so.
        println!("{name}: {c}");
    }
    println!(
        "worst relative error {:.2e} ({})",
        worst_seen.0, worst_seen.1
    );
    assert_eq!(
        checked,
        3 * (OUTPUTS.len() + INPUTS.len()),
        "expected the three fixture scenes"
    );
    let covered = |k: &str| {
        cases
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c[k].as_u64().unwrap_or(0))
            .sum::<u64>()
    };
    for k in ["low_pass", "splat_branch", "clamped", "early_stop"] {
        assert!(covered(k) > 0, "the fixture scenes exercise no `{k}` pixel");
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

// `.ply` against plyfile (fixtures from `tests/reference/ply_reference.py`; its doc explains the
// two directions). Values pass through float32 in the file: tolerance 1e-6 relative.

const PLY_TOL: f64 = 1e-6;

fn f32s(v: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_vec(v.iter().map(|&x| x as f64).collect::<Vec<f64>>(), shape).unwrap()
}

#[test]
fn ply_written_by_plyfile_decodes_to_the_reference_values() {
    let st = safetensors::load(fixtures_dir().join("ply.safetensors"))
        .expect("run tests/reference/ply_reference.py");
    let path = fixtures_dir().join("splats_plyfile.ply");
    let a = lgaa_render::SplatAsset::read_ply(&path).unwrap_or_else(|e| panic!("{e}"));
    let get = |k: &str| st.get(&format!("plyfile/{k}")).unwrap().clone();
    let n = get("opacity").shape()[0];
    assert_eq!(a.len(), n, "{}: splat count", path.display());
    let fields: [(&str, Tensor); 8] = [
        ("positions", f32s(a.positions.as_flattened(), &[n, 3])),
        ("quaternions", f32s(a.quaternions.as_flattened(), &[n, 4])),
        ("scales", f32s(a.scales.as_flattened(), &[n, 2])),
        ("opacity", f32s(&a.opacity, &[n])),
        ("colour", f32s(a.colour.as_flattened(), &[n, 3])),
        ("albedo", f32s(a.albedo.as_flattened(), &[n, 3])),
        ("metallic", f32s(&a.metallic, &[n])),
        ("roughness", f32s(&a.roughness, &[n])),
    ];
    let failures: Vec<String> = fields
        .iter()
        .filter_map(|(k, ours)| compare(&format!("plyfile {k}"), ours, &get(k), PLY_TOL))
        .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn lgaa_ply_writer_output_is_the_committed_fixture() {
    let st = safetensors::load(fixtures_dir().join("ply.safetensors"))
        .expect("run tests/reference/ply_reference.py");
    let get = |k: &str| {
        st.get(&format!("lgaa/{k}"))
            .unwrap()
            .to_vec_f64()
            .unwrap()
            .into_iter()
            .map(|x| x as f32)
            .collect::<Vec<f32>>()
    };
    let rows3 = |v: Vec<f32>| {
        v.chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect::<Vec<_>>()
    };
    let asset = lgaa_render::SplatAsset {
        positions: rows3(get("positions")),
        quaternions: get("quaternions")
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect(),
        scales: get("scales")
            .chunks_exact(2)
            .map(|c| [c[0], c[1]])
            .collect(),
        opacity: get("opacity"),
        colour: rows3(get("colour")),
        albedo: rows3(get("albedo")),
        metallic: get("metallic"),
        roughness: get("roughness"),
    };
    let mut bytes = Vec::new();
    asset.write_ply_to(&mut bytes).unwrap();
    // Always the committed file: ply_reference.py checks this one with plyfile.
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/splats_lgaa.ply");
    if std::env::var("LGAA_BLESS").is_ok() {
        std::fs::write(&path, &bytes).unwrap();
    }
    let committed = std::fs::read(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (LGAA_BLESS=1 writes it)", path.display()));
    assert!(
        committed == bytes,
        "the .ply writer's output changed: {} is {} bytes, the writer gives {}; if intended, rerun with LGAA_BLESS=1 \
         and then tests/reference/ply_reference.py to check the new file with plyfile",
        path.display(),
        committed.len(),
        bytes.len()
    );
    // And our reader reads it back.
    let back = lgaa_render::SplatAsset::read_ply(&path).unwrap();
    assert_eq!(back.len(), asset.len());
}
