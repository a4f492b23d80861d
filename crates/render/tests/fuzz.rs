//! Degenerate inputs: nothing panics, finite inputs give finite images and gradients, non-finite
//! parameters are rejected with an error naming the splat and the field.

// Quaternion literals such as 0.7071 are test inputs, not attempts at 1/√2.
#![allow(clippy::approx_constant)]

mod common;

use common::*;
use lgaa_autodiff::Var;
use lgaa_render::{render_splats, Camera};
use lgaa_tensor::{Result, Tensor};

struct Case {
    name: &'static str,
    position: [f64; 3],
    quaternion: [f64; 4],
    scale: [f64; 2],
    opacity: f64,
}

fn cases() -> Vec<Case> {
    let q = [0.9, 0.1, -0.3, 0.2];
    let c = |name, position, quaternion, scale, opacity| Case {
        name,
        position,
        quaternion,
        scale,
        opacity,
    };
    vec![
        c("ordinary", [0.0, 0.0, 0.0], q, [0.1, 0.2], 0.7),
        c("zero scales", [0.1, 0.0, 0.0], q, [0.0, 0.0], 0.7),
        c("one zero scale", [0.0, 0.1, 0.0], q, [0.0, 0.2], 0.7),
        c("tiny scales", [0.0, 0.0, 0.1], q, [1e-12, 1e-12], 0.9),
        c("huge scales", [0.0, 0.0, 0.0], q, [1e6, 1e6], 0.5),
        c("absurd scales", [0.0, 0.0, 0.0], q, [1e150, 1e150], 0.5),
        c("negative scales", [0.1, 0.1, 0.0], q, [-0.1, 0.2], 0.7),
        c(
            "zero quaternion",
            [-0.1, 0.0, 0.0],
            [0.0; 4],
            [0.1, 0.1],
            0.7,
        ),
        c(
            "tiny quaternion",
            [-0.1, 0.1, 0.0],
            [1e-300, 0.0, 1e-300, 0.0],
            [0.1, 0.1],
            0.7,
        ),
        c(
            "huge quaternion",
            [-0.1, -0.1, 0.0],
            [1e300, 1e300, 0.0, -1e300],
            [0.1, 0.1],
            0.7,
        ),
        // Identity rotation: normal +z is edge-on to an equatorial orbit camera.
        c(
            "edge-on",
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.2, 0.2],
            0.8,
        ),
        c(
            "nearly edge-on",
            [0.0, 0.0, -0.05],
            [1.0, 1e-9, 0.0, 0.0],
            [0.2, 0.2],
            0.8,
        ),
        c("behind the camera", [5.0, 0.0, 0.0], q, [0.2, 0.2], 0.8),
        // Tilted 45° about y at camera depth 0.3: its 3σ extent spans depths from −1.8 to 2.4.
        c(
            "straddling the near plane",
            [1.9, 0.0, 0.0],
            [0.92388, 0.0, 0.38268, 0.0],
            [1.0, 1.0],
            0.8,
        ),
        c("at the near plane", [2.0, 0.0, 0.0], q, [0.3, 0.3], 0.8),
        c(
            "covering the image",
            [0.0, 0.0, 0.0],
            [0.7071, 0.0, 0.7071, 0.0],
            [50.0, 50.0],
            0.3,
        ),
        c("zero opacity", [0.0, 0.2, 0.0], q, [0.1, 0.1], 0.0),
        c("negative opacity", [0.0, -0.2, 0.0], q, [0.1, 0.1], -0.5),
        c("opacity above one", [0.0, 0.0, 0.2], q, [0.1, 0.1], 5.0),
        c("far away", [-1e10, 3e9, 0.0], q, [0.1, 0.1], 0.7),
    ]
}

fn vars(cases: &[&Case], channels: usize) -> Vec<Var> {
    let n = cases.len();
    let flat =
        |f: &dyn Fn(&Case) -> Vec<f64>| -> Vec<f64> { cases.iter().flat_map(|c| f(c)).collect() };
    let t = |v: Vec<f64>, s: &[usize]| Var::param(Tensor::from_vec(v, s).unwrap());
    vec![
        t(flat(&|c| c.position.to_vec()), &[n, 3]),
        t(flat(&|c| c.quaternion.to_vec()), &[n, 4]),
        t(flat(&|c| c.scale.to_vec()), &[n, 2]),
        t(flat(&|c| vec![c.opacity]), &[n, 1]),
        t(
            (0..n * channels).map(|i| (i % 7) as f64 * 0.1).collect(),
            &[n, channels],
        ),
        t(vec![0.2; channels.min(3)], &[channels.min(3)]),
    ]
}

/// A loss touching every output, so every gradient path runs.
fn loss_of(v: &[Var], cams: &[Camera]) -> Result<Var> {
    let o = render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], cams)?;
    let parts = [
        &o.features,
        &o.alpha,
        &o.depth,
        &o.median_depth,
        &o.normal_cam,
        &o.normal_world,
        &o.distortion,
    ];
    let mut total = parts[0].sum_all()?;
    for (k, p) in parts.iter().enumerate().skip(1) {
        total = total.add(&p.scale(1.0 + k as f64)?.sum_all()?)?;
    }
    // Also check the images themselves.
    for (k, p) in parts.iter().enumerate() {
        let vals = p.value().to_vec_f64()?;
        if let Some(i) = vals.iter().position(|x| !x.is_finite()) {
            panic!("output {k} element {i} is {}", vals[i]);
        }
    }
    Ok(total)
}

fn check_finite_grads(label: &str, v: &[Var], cams: &[Camera]) {
    let loss = loss_of(v, cams).unwrap_or_else(|e| panic!("{label}: {e}"));
    assert!(
        loss.value().to_scalar_f64().unwrap().is_finite(),
        "{label}: loss is not finite"
    );
    let g = loss.backward().unwrap();
    let names = [
        "positions",
        "quaternions",
        "scales",
        "opacity",
        "features",
        "background",
    ];
    for (k, var) in v.iter().enumerate() {
        // Every input reaches the loss, so each has a gradient; only an empty one (no splats, no
        // feature channels) may have none.
        let Some(gt) = g.get(var) else {
            assert_eq!(
                var.value().numel(),
                0,
                "{label}: no gradient for {}",
                names[k]
            );
            continue;
        };
        let vals = gt.to_vec_f64().unwrap();
        if let Some(i) = vals.iter().position(|x| !x.is_finite()) {
            panic!(
                "{label}: gradient of {} element {i} is {}",
                names[k], vals[i]
            );
        }
    }
}

fn cameras() -> Vec<Vec<Camera>> {
    vec![
        vec![orbit(0.0, 0.0, 1, 1)],
        vec![orbit(0.0, 0.0, 7, 3), orbit(0.5, 1.0, 7, 3)],
        vec![
            orbit(0.0, 0.0, 33, 17),
            orbit(-0.3, 2.0, 33, 17),
            orbit(1.5707963, 0.3, 33, 17),
        ],
    ]
}

#[test]
fn each_degenerate_splat_alone_renders_finite_images_and_gradients() {
    let all = cases();
    for cams in cameras() {
        for case in &all {
            let label = format!("{} at {}×{}", case.name, cams[0].width, cams[0].height);
            let v = vars(&[case], 3);
            check_finite_grads(&label, &v, &cams);
            let o = render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &cams).unwrap();
            let alpha = o.alpha.value().to_vec_f64().unwrap();
            if cams[0].width < 33 {
                continue; // tiny images: a splat may simply miss the few pixel centres
            }
            match case.name {
                "covering the image" => {
                    // Camera 0 looks at it face-on (normal +x, camera on +x).
                    let hw = cams[0].width * cams[0].height;
                    let min = alpha[..hw].iter().cloned().fold(1.0, f64::min);
                    assert!(min > 0.29, "{label}: smallest alpha of camera 0 is {min}")
                }
                "straddling the near plane"
                | "ordinary"
                | "opacity above one"
                | "huge quaternion"
                | "zero quaternion"
                | "tiny scales" => {
                    assert!(alpha.iter().any(|a| *a > 0.0), "{label}: must be visible")
                }
                "edge-on" => {
                    // Camera 0 (equatorial, azimuth 0) sees the z = 0 plane exactly edge-on: culled.
                    let hw = cams[0].width * cams[0].height;
                    assert!(
                        alpha[..hw].iter().all(|a| *a == 0.0),
                        "{label}: must be invisible from camera 0"
                    )
                }
                "behind the camera" | "zero opacity" | "negative opacity" | "zero scales" => {
                    assert!(
                        alpha.iter().all(|a| *a == 0.0),
                        "{label}: must be invisible"
                    )
                }
                _ => {}
            }
        }
    }
}

#[test]
fn all_degenerate_splats_together_render_finite_images_and_gradients() {
    let all = cases();
    let refs: Vec<&Case> = all.iter().collect();
    for cams in cameras() {
        for channels in [0, 1, 5] {
            check_finite_grads(
                &format!(
                    "all cases, {channels} channels at {}×{}",
                    cams[0].width, cams[0].height
                ),
                &vars(&refs, channels),
                &cams,
            );
        }
    }
}

#[test]
fn zero_splats_render_the_background() {
    let v = vars(&[], 3);
    let cams = [orbit(0.0, 0.0, 5, 4)];
    let o = render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &cams).unwrap();
    assert_eq!(o.features.shape(), &[1, 3, 4, 5]);
    assert!(
        o.features
            .value()
            .to_vec_f64()
            .unwrap()
            .iter()
            .all(|x| *x == 0.2),
        "background everywhere"
    );
    assert!(o
        .alpha
        .value()
        .to_vec_f64()
        .unwrap()
        .iter()
        .all(|x| *x == 0.0));
    let g = o.features.sum_all().unwrap().backward().unwrap();
    assert_eq!(
        g.get(&v[5]).unwrap().to_vec_f64().unwrap(),
        vec![20.0; 3],
        "d(sum)/d(bg) = pixel count"
    );
    assert_eq!(g.get(&v[0]).unwrap().shape(), &[0, 3]);
}

#[test]
fn non_finite_parameters_are_rejected_naming_the_splat_and_field() {
    let all = cases();
    let refs: Vec<&Case> = all.iter().take(4).collect();
    let cams = [orbit(0.0, 0.0, 8, 8)];
    let fields = [
        ("position", 0usize, 3usize),
        ("quaternion", 1, 4),
        ("scale", 2, 2),
        ("opacity", 3, 1),
        ("features", 4, 3),
    ];
    for (name, input, width) in fields {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut v = vars(&refs, 3);
            let mut data = v[input].value().to_vec_f64().unwrap();
            data[2 * width + width - 1] = bad; // splat 2, last component
            v[input] = Var::param(Tensor::from_vec(data, v[input].shape()).unwrap());
            let e = render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &cams)
                .unwrap_err()
                .to_string();
            let want = format!("splat 2: {name}[{}] is", width - 1);
            assert!(
                e.contains(&want),
                "{name} = {bad}: error should contain {want:?}, got: {e}"
            );
        }
    }
    let mut v = vars(&refs, 3);
    v[5] = Var::param(Tensor::from_vec(vec![0.0, f64::NAN, 0.0], &[3]).unwrap());
    let e = render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &cams)
        .unwrap_err()
        .to_string();
    assert!(e.contains("background[1]"), "{e}");
}

#[test]
fn mismatched_shapes_and_camera_sizes_are_errors() {
    let all = cases();
    let refs: Vec<&Case> = all.iter().take(3).collect();
    let v = vars(&refs, 3);
    let cams = [orbit(0.0, 0.0, 8, 8), orbit(0.0, 1.0, 8, 9)];
    let e = render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &cams)
        .unwrap_err()
        .to_string();
    assert!(e.contains("camera 1"), "{e}");
    let bad_q = Var::param(
        Tensor::zeros(&[3, 3], lgaa_tensor::DType::F64, &lgaa_tensor::Device::Cpu).unwrap(),
    );
    let e = render_splats(&v[0], &bad_q, &v[2], &v[3], &v[4], &v[5], &cams[..1])
        .unwrap_err()
        .to_string();
    assert!(e.contains("quaternions") && e.contains("[3, 4]"), "{e}");
    let big_bg = Var::param(
        Tensor::zeros(&[4], lgaa_tensor::DType::F64, &lgaa_tensor::Device::Cpu).unwrap(),
    );
    let e = render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &big_bg, &cams[..1])
        .unwrap_err()
        .to_string();
    assert!(e.contains("background"), "{e}");
    assert!(
        render_splats(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &[]).is_err(),
        "no cameras"
    );
}
