//! End to end: losses on the rendered images (colour, alpha, depth, plus the regularisers) train the
//! splat parameters through `render_splats` with plain gradient descent.

mod common;

use common::*;
use lgaa_autodiff::Var;
use lgaa_render::regularisers::{distortion_loss, normal_consistency};
use lgaa_render::render_splats;
use lgaa_tensor::{Result, Tensor};

fn t(v: &[f64], s: &[usize]) -> Tensor {
    Tensor::from_slice(v, s).unwrap()
}

const POS_LR: f64 = 0.2;
const FEAT_LR: f64 = 50.0;

#[test]
fn gradient_descent_on_rendered_images_recovers_a_perturbed_scene() {
    let target = random_scene(31, 12, 3, (0.1, 0.25), (0.4, 0.9));
    let n = target.opacity.len();
    let cams = [
        orbit(0.3, 0.2, 24, 24),
        orbit(0.1, 1.8, 24, 24),
        orbit(0.6, 3.5, 24, 24),
    ];
    let constant = |v: &[f64], s: &[usize]| Var::constant(t(v, s));
    let tv = [
        constant(&target.positions, &[n, 3]),
        constant(&target.quaternions, &[n, 4]),
        constant(&target.scales, &[n, 2]),
        constant(&target.opacity, &[n, 1]),
        constant(&target.features, &[n, 3]),
        constant(&target.background, &[3]),
    ];
    let goal = render_splats(&tv[0], &tv[1], &tv[2], &tv[3], &tv[4], &tv[5], &cams).unwrap();
    let mut r = Rng::new(8);
    let start_pos: Vec<f64> = target
        .positions
        .iter()
        .map(|p| p + 0.03 * r.normal())
        .collect();
    let start_feat: Vec<f64> = target
        .features
        .iter()
        .map(|f| f + 0.3 * r.normal())
        .collect();
    let mut pos = Var::param(t(&start_pos, &[n, 3]));
    let mut feat = Var::param(t(&start_feat, &[n, 3]));
    // (training loss, image-matching part alone): the regularisers have a constant floor.
    let loss_at = |pos: &Var, feat: &Var| -> Result<(Var, f64)> {
        let o = render_splats(pos, &tv[1], &tv[2], &tv[3], feat, &tv[5], &cams)?;
        let mse = |a: &Var, b: &Var| a.sub(b)?.powf(2.0)?.mean_all();
        let mut l = mse(&o.features, &goal.features)?;
        l = l.add(&mse(&o.alpha, &goal.alpha)?)?;
        l = l.add(&mse(&o.depth, &goal.depth)?.scale(0.1)?)?;
        let data = l.value().to_scalar_f64()?;
        l = l.add(&distortion_loss(&o.distortion)?.scale(1e-2)?)?;
        Ok((
            l.add(&normal_consistency(&o.normal_cam, &o.depth, &o.alpha, &cams)?.scale(1e-3)?)?,
            data,
        ))
    };
    let first = loss_at(&pos, &feat).unwrap().1;
    let mut last = first;
    for it in 0..60 {
        let (l, data) = loss_at(&pos, &feat).unwrap();
        last = data;
        if std::env::var("LGAA_TRACE").is_ok() {
            eprintln!("iter {it}: data loss {data:.4e}");
        }
        let g = l.backward().unwrap();
        let step = |v: &mut Var, lr: f64| {
            let new = v
                .value()
                .sub(&g.get(v).unwrap().affine(lr, 0.0).unwrap())
                .unwrap();
            v.set_value(new).unwrap();
        };
        step(&mut pos, POS_LR);
        step(&mut feat, FEAT_LR);
    }
    assert!(
        last < 0.2 * first,
        "image loss went from {first:.4e} to {last:.4e}: expected at least a 5× decrease"
    );
}
