//! The IDArb-style appearance UNet against an independent plain-PyTorch implementation
//! (tests/reference/models_reference.py, float64 from stored float16 weights): 8 input channels,
//! no camera MLP, batch order (object, view, domain) with 3 domains, attn1 across the domains of a
//! view, attn_mv across the views of a domain with 4-DoF CaPE on its queries and keys; and the
//! paper-size UNet's keys and shapes against the same model run on PyTorch's meta device.
//! Tolerance: worst element `|ours − ref| / (|ref| + 0.01·max|ref|)` ≤ 2e-4 (f32 compute; observed 5.7e-5).

mod common;

use common::compare;
use lgaa_autodiff::{no_grad, Var};
use lgaa_models::layers::{rotate_every_two, Cape};
use lgaa_models::unet::{idarb_pose, LDM_PREFIX};
use lgaa_models::{ParamStore, UNet, UNetConfig, Unused};
use lgaa_tensor::{safetensors, DType, Device, Tensor};
use std::collections::BTreeMap;

const TOL: f64 = 2e-4;

fn fixture() -> (
    BTreeMap<String, Tensor>,
    BTreeMap<String, Tensor>,
    serde_json::Value,
) {
    let st = safetensors::load(common::fixtures_dir().join("models_idarb.safetensors")).unwrap();
    let meta = serde_json::from_str(&st.metadata["config"]).unwrap();
    let (mut w, mut io) = (BTreeMap::new(), BTreeMap::new());
    for (k, v) in st.tensors {
        if k.starts_with("input/") || k.starts_with("output/") {
            io.insert(k, v);
        } else {
            w.insert(k, v);
        }
    }
    (w, io, meta)
}

fn at_prefix(vb: lgaa_models::VarBuilder) -> lgaa_models::VarBuilder {
    LDM_PREFIX.split('.').fold(vb, |v, p| v.pp(p))
}

#[test]
fn tiny_idarb_unet_matches_torch() {
    let (weights, io, meta) = fixture();
    let cfg = UNetConfig::idarb_tiny();
    let d = cfg.domains.as_ref().unwrap();
    assert_eq!(meta["unet"]["in_channels"], cfg.in_channels);
    assert_eq!(meta["unet"]["domains"]["num_domains"], d.num_domains);
    assert_eq!(meta["unet"]["domains"]["pose_dim"], d.pose_dim);
    assert!(meta["unet"]["camera_dim"].is_null() && cfg.camera_dim.is_none());
    let views = meta["num_views"].as_u64().unwrap() as usize;
    let store = ParamStore::from_tensors(weights, "models_idarb.safetensors");
    let unet = store
        .build(&Unused::Deny, |vb| UNet::new(&cfg, &at_prefix(vb.frozen())))
        .unwrap();
    let run = |pose: Option<&Tensor>| {
        no_grad(|| {
            unet.forward_with_pose(
                &Var::constant(io["input/x"].clone()),
                &io["input/t"],
                Some(&Var::constant(io["input/context"].clone())),
                None,
                views,
                pose,
            )
        })
        .unwrap()
    };
    let out = run(Some(&io["input/pose"]));
    let fails: Vec<String> = [
        compare("out", out.out.value(), &io["output/out"], TOL),
        compare("middle", out.middle.value(), &io["output/middle"], TOL),
        compare(
            "output.5",
            out.outputs[5].value(),
            &io["output/output.5"],
            TOL,
        ),
    ]
    .into_iter()
    .flatten()
    .collect();
    assert!(fails.is_empty(), "{}", fails.join("\n"));
    // The poses matter (without CaPE the output differs from the reference).
    let bare = run(None);
    assert!(compare("out without pose", bare.out.value(), &io["output/out"], TOL).is_some());
    // A wrong view count is an error: 6 images are not 4 views × 3 domains.
    assert!(unet
        .forward_with_pose(
            &Var::constant(io["input/x"].clone()),
            &io["input/t"],
            Some(&Var::constant(io["input/context"].clone())),
            None,
            4,
            None,
        )
        .is_err());
}

#[test]
fn paper_idarb_unet_has_the_reference_keys_and_shapes() {
    let (_, _, meta) = fixture();
    let want: BTreeMap<String, Vec<usize>> =
        serde_json::from_value(meta["paper_keys"].clone()).unwrap();
    let store = ParamStore::meta();
    UNet::new(&UNetConfig::idarb(), &at_prefix(store.root())).unwrap();
    let got: BTreeMap<String, Vec<usize>> = store
        .params()
        .unwrap()
        .into_iter()
        .map(|p| (p.name, p.shape))
        .collect();
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (k, s) in &want {
        assert_eq!(&got[k], s, "{k}");
    }
    // MVDream's 690 UNet keys without the camera MLP's 4, plus norm_mv and attn_mv (2 + 5 keys)
    // in each of the 16 transformers.
    assert_eq!(got.len(), 690 - 4 + 16 * 7);
}

#[test]
fn cape_rotates_pairs_by_the_view_pose() {
    // Closed form: feature j of a token of view v rotates by pose[v][j / (C/n)], in pairs.
    let cpu = Device::Cpu;
    let (b, t, m, l, c, n) = (1, 2, 2, 3, 8, 2);
    let pose = Tensor::from_vec(vec![0.3f64, -1.1, 2.0, 0.7], &[b, m, n]).unwrap();
    let x = Tensor::randn(4, 0.0, 1.0, &[b * t, m * l, c], DType::F64, &cpu).unwrap();
    let cape = Cape::new(&pose, c, t, l).unwrap();
    let y = cape
        .apply(&Var::constant(x.clone()))
        .unwrap()
        .value()
        .to_vec_f64()
        .unwrap();
    let xv = x.to_vec_f64().unwrap();
    let p = pose.to_vec_f64().unwrap();
    for g in 0..b * t {
        for v in 0..m {
            for tok in 0..l {
                let row = (g * m * l + v * l + tok) * c;
                for i in 0..c / 2 {
                    let a = p[v * n + (2 * i) / (c / n)];
                    let (x0, x1) = (xv[row + 2 * i], xv[row + 2 * i + 1]);
                    let (y0, y1) = (y[row + 2 * i], y[row + 2 * i + 1]);
                    assert!((y0 - (x0 * a.cos() - x1 * a.sin())).abs() < 1e-12);
                    assert!((y1 - (x1 * a.cos() + x0 * a.sin())).abs() < 1e-12);
                }
            }
        }
    }
    let rot = rotate_every_two(&Var::constant(
        Tensor::from_vec(vec![1.0f64, 2.0, 3.0, 4.0], &[1, 4]).unwrap(),
    ))
    .unwrap();
    assert_eq!(rot.value().to_vec_f64().unwrap(), [-2.0, 1.0, -4.0, 3.0]);
    assert!(
        Cape::new(&pose, 6, t, l).is_err(),
        "6 is not a multiple of 2·2"
    );
}

#[test]
fn idarb_pose_follows_its_spherical_convention() {
    use std::f64::consts::PI;
    // IDArb's pose for inputs without cameras: distance 1.5 on the +z axis.
    let p = idarb_pose([0.0, 0.0, 1.5]);
    let want = (1.5f64.ln() - 1.2f64.ln()) / (2.2f64.ln() - 1.2f64.ln()) * PI;
    assert_eq!(p[..2], [0.0, 0.0]);
    assert!((p[2] - want).abs() < 1e-15 && p[3] == 0.0);
    // On the equator at azimuth 90°, beyond the far clamp (radius term π).
    let p = idarb_pose([0.0, 3.0, 0.0]);
    for (a, b) in p.iter().zip([PI / 2.0, PI / 2.0, PI, 0.0]) {
        assert!((a - b).abs() < 1e-12, "{p:?}");
    }
    // Below the near clamp the radius term is 0; polar angle of (1, 0, −1) is 135°.
    let p = idarb_pose([0.5, 0.0, -0.5]);
    assert!((p[0] - 0.75 * PI).abs() < 1e-12 && p[1] == 0.0 && p[2] == 0.0);
}
