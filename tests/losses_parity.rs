//! The losses against torch, kornia and scikit-image fixtures (`tests/reference/losses_reference.py`),
//! values and input gradients, f64 (tolerance 1e-10; 1e-9 for SSIM, whose f64 sums run in a
//! different order than torch's convolutions).

mod common;
use common::{compare, fixtures_dir};
use lgaa_autodiff::Var;
use lgaa_losses::{bce, bce_with_logits, l1, mse, ssim_loss, ssim_map, SsimVariant};
use lgaa_tensor::{safetensors, Tensor};
use serde_json::Value;

fn variant(c: &Value) -> SsimVariant {
    match c["variant"].as_str() {
        Some("kornia") => SsimVariant::Kornia,
        _ => SsimVariant::Gs3d,
    }
}

#[test]
fn losses_match_torch_and_kornia() {
    let st = safetensors::load(fixtures_dir().join("losses.safetensors"))
        .expect("run tests/reference/losses_reference.py");
    let cases: Value = serde_json::from_str(&st.metadata["cases"]).unwrap();
    let cases = cases.as_array().unwrap();
    // As many as tests/reference/losses_reference.py writes: a fixture that lost cases fails.
    assert_eq!(cases.len(), 11, "losses.safetensors cases");
    let mut failures = vec![];
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let get = |k: &str| st.get(&format!("{name}/{k}")).unwrap().clone();
        let (x, y) = (Var::param(get("in0")), Var::param(get("in1")));
        let w = c.get("weight").map(|_| get("w"));
        let out = match c["op"].as_str().unwrap() {
            "mse" => mse(&x, &y, w.as_ref()),
            "l1" => l1(&x, &y, w.as_ref()),
            "bce" => bce(&x, &y, None),
            "bce_with_logits" => bce_with_logits(&x, &y, None),
            "ssim_map" => ssim_map(&x, &y, variant(c)),
            "ssim_loss" => ssim_loss(&x, &y, variant(c)),
            op => panic!("unknown op {op}"),
        }
        .unwrap();
        let tol = if name.starts_with("ssim") {
            1e-9
        } else {
            1e-10
        };
        failures.extend(compare(
            &format!("{name} value"),
            out.value(),
            &get("out"),
            tol,
        ));
        let up = Var::constant(get("up").reshape(out.shape()).unwrap());
        let g = out.mul(&up).unwrap().sum_all().unwrap().backward().unwrap();
        for (i, v) in [&x, &y].into_iter().enumerate() {
            failures.extend(compare(
                &format!("{name} grad{i}"),
                g.get(v)
                    .unwrap_or_else(|| panic!("{name}: no gradient for input {i}")),
                &get(&format!("grad{i}")),
                tol,
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn ssim_interior_matches_scikit_image() {
    let st = safetensors::load(fixtures_dir().join("losses.safetensors")).unwrap();
    let (x, y, m) = (
        st.get("skimage/in0").unwrap(),
        st.get("skimage/in1").unwrap(),
        st.get("skimage/map").unwrap(),
    );
    for variant in [SsimVariant::Gs3d, SsimVariant::Kornia] {
        let ours = ssim_map(
            &Var::constant(x.clone()),
            &Var::constant(y.clone()),
            variant,
        )
        .unwrap();
        let crop = |t: &Tensor| {
            let (h, w) = (t.shape()[2], t.shape()[3]);
            t.narrow(2, 5, h - 10)
                .unwrap()
                .narrow(3, 5, w - 10)
                .unwrap()
        };
        if let Some(f) = compare(
            &format!("{variant:?} interior"),
            &crop(ours.value()),
            &crop(m),
            1e-10,
        ) {
            panic!("{f}");
        }
    }
}
