//! The batched renderer (`render_splats_batch`, B objects × V views in one call) gives exactly —
//! bit for bit — the images and gradients of one `render_splats` call per object, on any thread
//! count and for any cut of the batch into waves and chunks (`Budget`). The per-object calls are in
//! turn checked against the dense oracle, finite differences and the PyTorch reference by the other
//! tests, so this pins the batch to those references.

mod common;

use common::*;
use lgaa_autodiff::Var;
use lgaa_render::{
    backward_views_with, render_splats, render_splats_batch, render_views_with, Budget, Camera,
    Splats, ViewGrads, ViewJob,
};
use lgaa_tensor::Tensor;

const B: usize = 3;
const N: usize = 60;
const C: usize = 4;
const V: usize = 2;
const W: usize = 40;
const H: usize = 28;

fn scenes() -> Vec<Params> {
    (0..B)
        .map(|b| random_scene(40 + b as u64, N, C, (0.03, 0.25), (0.2, 1.1)))
        .collect()
}

fn cameras() -> Vec<Vec<Camera>> {
    (0..B)
        .map(|b| {
            (0..V)
                .map(|v| orbit(0.4 * v as f64 - 0.3, 1.3 * b as f64 + 2.1 * v as f64, W, H))
                .collect()
        })
        .collect()
}

/// `[B, …]` tensors of the objects' parameters (in input order).
fn batch_inputs(p: &[Params]) -> Vec<Tensor> {
    let cat = |f: &dyn Fn(&Params) -> &Vec<f64>, shape: &[usize]| {
        let data: Vec<f64> = p.iter().flat_map(|x| f(x).iter().copied()).collect();
        Tensor::from_vec(data, shape).unwrap()
    };
    vec![
        cat(&|x| &x.positions, &[B, N, 3]),
        cat(&|x| &x.quaternions, &[B, N, 4]),
        cat(&|x| &x.scales, &[B, N, 2]),
        cat(&|x| &x.opacity, &[B, N, 1]),
        cat(&|x| &x.features, &[B, N, C]),
        cat(&|x| &x.background, &[B, 3]),
    ]
}

fn single_inputs(p: &Params) -> Vec<Tensor> {
    let t = |v: &[f64], s: &[usize]| Tensor::from_slice(v, s).unwrap();
    vec![
        t(&p.positions, &[N, 3]),
        t(&p.quaternions, &[N, 4]),
        t(&p.scales, &[N, 2]),
        t(&p.opacity, &[N, 1]),
        t(&p.features, &[N, C]),
        t(&p.background, &[3]),
    ]
}

/// Channels of the seven outputs, in `RenderOutputs` order.
const CHANNELS: [usize; 7] = [C, 1, 1, 1, 3, 3, 1];

/// Random upstream gradients `[B, V, ch, H, W]` for each output.
fn upstream() -> Vec<Vec<f64>> {
    let mut r = Rng::new(77);
    CHANNELS
        .iter()
        .map(|ch| {
            (0..B * V * ch * H * W)
                .map(|_| r.uniform(-1.0, 1.0))
                .collect()
        })
        .collect()
}

/// Images and input gradients of `Σ_k sum(out_k · up_k)` (inputs' layouts, flattened).
type Run = (Vec<Vec<f64>>, Vec<Vec<f64>>);

fn run_batch(p: &[Params], cams: &[Vec<Camera>], up: &[Vec<f64>]) -> Run {
    run_batch_as(p, cams, up, lgaa_tensor::DType::F64)
}

/// [`run_batch`] with inputs and upstream gradients in `dtype`.
fn run_batch_as(
    p: &[Params],
    cams: &[Vec<Camera>],
    up: &[Vec<f64>],
    dtype: lgaa_tensor::DType,
) -> Run {
    let xs: Vec<Var> = batch_inputs(p)
        .into_iter()
        .map(|t| Var::param(t.to_dtype(dtype).unwrap()))
        .collect();
    let o = render_splats_batch(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], &xs[5], cams).unwrap();
    let mut loss: Option<Var> = None;
    let mut images = vec![];
    for (k, out) in outputs(&o).into_iter().enumerate() {
        assert_eq!(out.shape(), &[B, V, CHANNELS[k], H, W], "output {k} shape");
        images.push(out.value().to_vec_f64().unwrap());
        let u = Tensor::from_slice(&up[k], out.shape()).unwrap();
        let u = Var::constant(u.to_dtype(dtype).unwrap());
        let term = out.mul(&u).unwrap().sum_all().unwrap();
        loss = Some(match loss {
            Some(l) => l.add(&term).unwrap(),
            None => term,
        });
    }
    let g = loss.unwrap().backward().unwrap();
    let grads = xs
        .iter()
        .map(|x| g.get(x).unwrap().to_vec_f64().unwrap())
        .collect();
    (images, grads)
}

/// The same through one `render_splats` call per object, stacked like the batch.
fn run_per_object(p: &[Params], cams: &[Vec<Camera>], up: &[Vec<f64>]) -> Run {
    let mut images = vec![vec![]; 7];
    let mut grads = vec![vec![]; 6];
    for b in 0..B {
        let xs: Vec<Var> = single_inputs(&p[b]).into_iter().map(Var::param).collect();
        let o = render_splats(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], &xs[5], &cams[b]).unwrap();
        let mut loss: Option<Var> = None;
        for (k, out) in outputs(&o).into_iter().enumerate() {
            images[k].extend(out.value().to_vec_f64().unwrap());
            let per = V * CHANNELS[k] * H * W;
            let u = Tensor::from_slice(&up[k][b * per..(b + 1) * per], out.shape()).unwrap();
            let term = out.mul(&Var::constant(u)).unwrap().sum_all().unwrap();
            loss = Some(match loss {
                Some(l) => l.add(&term).unwrap(),
                None => term,
            });
        }
        let g = loss.unwrap().backward().unwrap();
        for (k, x) in xs.iter().enumerate() {
            grads[k].extend(g.get(x).unwrap().to_vec_f64().unwrap());
        }
    }
    (images, grads)
}

/// Asserts bit-identical values, naming the first difference.
fn assert_bits(what: &str, a: &[f64], b: &[f64]) {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    if let Some(i) = (0..a.len()).find(|&i| a[i].to_bits() != b[i].to_bits()) {
        panic!(
            "{what}: element {i} differs: {:.17e} vs {:.17e}",
            a[i], b[i]
        );
    }
}

fn assert_same_run(label: &str, a: &Run, b: &Run) {
    for (k, name) in OUT_NAMES.iter().enumerate() {
        assert_bits(&format!("{label}: image {name}"), &a.0[k], &b.0[k]);
    }
    for (k, name) in IN_NAMES.iter().enumerate() {
        assert_bits(&format!("{label}: gradient {name}"), &a.1[k], &b.1[k]);
    }
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn batch_equals_one_call_per_object_bit_for_bit_on_any_thread_count() {
    let (p, cams, up) = (scenes(), cameras(), upstream());
    let single = in_pool(2, || run_per_object(&p, &cams, &up));
    let covered = single.0[1].iter().filter(|a| **a > 0.0).count();
    assert!(covered > W * H, "the scenes must cover pixels: {covered}");
    assert!(
        single.1[0].iter().filter(|g| **g != 0.0).count() > B * N,
        "position gradients must be non-trivial"
    );
    for threads in [1, 2, 3, 5] {
        let batch = in_pool(threads, || run_batch(&p, &cams, &up));
        assert_same_run(&format!("{threads} threads"), &batch, &single);
    }
}

#[test]
fn waves_and_chunks_do_not_change_images_or_gradients() {
    let p = scenes();
    let splats: Vec<Splats> = p.iter().map(|x| x.splats()).collect();
    let objects: Vec<&Splats> = splats.iter().collect();
    let cams = cameras();
    let jobs: Vec<ViewJob> = cams
        .iter()
        .enumerate()
        .flat_map(|(object, cs)| cs.iter().map(move |camera| ViewJob { object, camera }))
        .collect();
    let up = upstream();
    let grads = ViewGrads {
        features: Some(&up[0]),
        alpha: Some(&up[1]),
        depth: Some(&up[2]),
        median_depth: Some(&up[3]),
        normal_cam: Some(&up[4]),
        normal_world: Some(&up[5]),
        distortion: Some(&up[6]),
    };
    let run = |budget: Budget| {
        let (img, states) = render_views_with(&objects, &jobs, &budget);
        let g = backward_views_with(&objects, &jobs, &states, &grads, &budget);
        (img, g)
    };
    let (img0, g0) = run(Budget::default());
    // One view per wave and one tile per chunk; two views per wave and a few tiles per chunk.
    for budget in [
        Budget {
            wave_splats: 1,
            chunk_entries: 1,
        },
        Budget {
            wave_splats: 2 * N,
            chunk_entries: 40,
        },
    ] {
        let (img, g) = run(budget);
        assert!(img == img0, "{budget:?}: images differ");
        for (b, (x, y)) in g.iter().zip(&g0).enumerate() {
            for (name, u, v) in [
                ("positions", &x.positions, &y.positions),
                ("quaternions", &x.quaternions, &y.quaternions),
                ("scales", &x.scales, &y.scales),
                ("opacity", &x.opacity, &y.opacity),
                ("features", &x.features, &y.features),
                ("background", &x.background, &y.background),
            ] {
                assert_bits(&format!("{budget:?}: object {b} {name}"), u, v);
            }
        }
    }
}

#[test]
fn batch_errors_name_the_object() {
    let p = scenes();
    let cams = cameras();
    let mut xs = batch_inputs(&p);
    let mut pos = xs[0].to_vec_f64().unwrap();
    pos[(N + 5) * 3 + 1] = f64::NAN; // object 1, splat 5
    xs[0] = Tensor::from_vec(pos, &[B, N, 3]).unwrap();
    let v: Vec<Var> = xs.into_iter().map(Var::param).collect();
    let e = render_splats_batch(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &cams)
        .unwrap_err()
        .to_string();
    assert!(e.contains("object 1, splat 5: position[1] is NaN"), "{e}");

    let v: Vec<Var> = batch_inputs(&p).into_iter().map(Var::param).collect();
    let e = render_splats_batch(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &cams[..2])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("3 objects") && e.contains("cameras for 2"),
        "{e}"
    );
    let mut ragged = cams.clone();
    ragged[2].pop();
    let e = render_splats_batch(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &ragged)
        .unwrap_err()
        .to_string();
    assert!(e.contains("object 2 has 1 cameras"), "{e}");
    let mut sizes = cams.clone();
    sizes[1][1] = orbit(0.1, 0.2, W, H + 1);
    let e = render_splats_batch(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &sizes)
        .unwrap_err()
        .to_string();
    assert!(e.contains("object 1 camera 1"), "{e}");
    let flat = Var::param(Tensor::from_slice(&p[0].positions, &[N, 3]).unwrap());
    let e = render_splats_batch(&flat, &v[1], &v[2], &v[3], &v[4], &v[5], &cams)
        .unwrap_err()
        .to_string();
    assert!(e.contains("[B, N, 3]"), "{e}");
}

#[test]
fn f32_batch_matches_the_f64_batch_to_f32_precision() {
    // f32 inputs: the renderer still works in f64, but reads the f32 image gradients in place (no
    // f64 copy); the result must agree with the f64 run up to the inputs' and outputs' rounding.
    let (p, cams, up) = (scenes(), cameras(), upstream());
    let wide = run_batch(&p, &cams, &up);
    let narrow = run_batch_as(&p, &cams, &up, lgaa_tensor::DType::F32);
    for (k, name) in OUT_NAMES.iter().enumerate() {
        let scale = wide.0[k]
            .iter()
            .fold(0.0f64, |m, v| m.max(v.abs()))
            .max(1e-3);
        assert_close(
            &format!("f32 image {name}"),
            &narrow.0[k],
            &wide.0[k],
            1e-5 * scale,
            1e-5,
        );
    }
    for (k, name) in IN_NAMES.iter().enumerate() {
        let scale = wide.1[k]
            .iter()
            .fold(0.0f64, |m, v| m.max(v.abs()))
            .max(1e-3);
        assert_close(
            &format!("f32 gradient {name}"),
            &narrow.1[k],
            &wide.1[k],
            1e-5 * scale,
            1e-5,
        );
    }
}
