//! The autodiff node `render_splats` against central finite differences in f64 (eps 1e-6), on
//! scenes kept away from the thresholds (moderate opacities, no clamp), every output weighted.

mod common;

use common::*;
use lgaa_autodiff::{gradcheck, Var};
use lgaa_render::render_splats;
use lgaa_tensor::{Result, Tensor};

fn t(v: &[f64], shape: &[usize]) -> Tensor {
    Tensor::from_slice(v, shape).unwrap()
}

#[test]
fn render_splats_gradients_match_finite_differences() {
    let p = random_scene(3, 4, 3, (0.08, 0.25), (0.3, 0.8));
    let n = p.opacity.len();
    let cams = [orbit(0.3, 0.5, 21, 17), orbit(-0.2, 2.5, 21, 17)];
    let inputs = [
        t(&p.positions, &[n, 3]),
        t(&p.quaternions, &[n, 4]),
        t(&p.scales, &[n, 2]),
        t(&p.opacity, &[n, 1]),
        t(&p.features, &[n, 3]),
        t(&p.background, &[3]),
    ];
    let f = |v: &[Var]| -> Result<Var> {
        let o = render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &cams)?;
        let parts = [
            &o.features,
            &o.alpha,
            &o.depth,
            &o.median_depth,
            &o.normal_cam,
            &o.normal_world,
            &o.distortion,
        ];
        let flat: Vec<Var> = parts
            .iter()
            .map(|x| x.flatten_all())
            .collect::<Result<_>>()?;
        Var::cat(&flat.iter().collect::<Vec<_>>(), 0)
    };
    let report = gradcheck(f, &inputs, 1e-6).unwrap();
    assert!(
        report.worst_error < 1e-5,
        "input order: positions, quaternions, scales, opacity, features, background: {report}"
    );
}

#[test]
fn f32_inputs_give_f32_outputs_and_gradients() {
    let p = random_scene(4, 3, 3, (0.1, 0.2), (0.3, 0.8));
    let n = p.opacity.len();
    let f32t = |v: &[f64], s: &[usize]| t(v, s).to_dtype(lgaa_tensor::DType::F32).unwrap();
    let vars = [
        Var::param(f32t(&p.positions, &[n, 3])),
        Var::param(f32t(&p.quaternions, &[n, 4])),
        Var::param(f32t(&p.scales, &[n, 2])),
        Var::param(f32t(&p.opacity, &[n, 1])),
        Var::param(f32t(&p.features, &[n, 3])),
        Var::param(f32t(&p.background, &[3])),
    ];
    let cams = [orbit(0.3, 0.5, 16, 16)];
    let o = render_splats(
        &vars[0], &vars[1], &vars[2], &vars[3], &vars[4], &vars[5], &cams,
    )
    .unwrap();
    assert_eq!(o.features.value().dtype(), lgaa_tensor::DType::F32);
    assert_eq!(o.features.shape(), &[1, 3, 16, 16]);
    assert_eq!(o.normal_world.shape(), &[1, 3, 16, 16]);
    let loss = o
        .features
        .sum_all()
        .unwrap()
        .add(&o.depth.sum_all().unwrap())
        .unwrap();
    let g = loss.backward().unwrap();
    for (k, v) in vars.iter().enumerate() {
        let gv = g
            .get(v)
            .unwrap_or_else(|| panic!("input {k} has no gradient"));
        assert_eq!(gv.dtype(), lgaa_tensor::DType::F32);
        assert_eq!(gv.shape(), v.shape());
        assert!(
            gv.to_vec_f64().unwrap().iter().all(|x| x.is_finite()),
            "input {k}: non-finite gradient"
        );
    }
}
