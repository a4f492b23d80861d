//! AdamW and gradient clipping step for step against torch (`tests/reference/train_reference.py`).

mod common;
use common::{compare, fixtures_dir};
use lgaa_autodiff::{Gradients, Var};
use lgaa_tensor::safetensors;
use lgaa_train::{clip_grad_norm, AdamW, AdamWConfig};
use serde_json::Value;

#[test]
fn adamw_and_clipping_match_torch_step_for_step() {
    let st = safetensors::load(fixtures_dir().join("train.safetensors"))
        .expect("run tests/reference/train_reference.py");
    let cases: Value = serde_json::from_str(&st.metadata["cases"]).unwrap();
    let cases = cases.as_array().unwrap();
    // As many as tests/reference/train_reference.py writes: a fixture that lost cases fails.
    assert_eq!(cases.len(), 4, "train.safetensors cases");
    let mut failures = vec![];
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let get = |k: &str| st.get(&format!("{name}/{k}")).unwrap().clone();
        let mut params: Vec<(String, Var)> = (0..2)
            .map(|i| (format!("p{i}"), Var::param(get(&format!("init{i}")))))
            .collect();
        let b = c["betas"].as_array().unwrap();
        let mut opt = AdamW::new(AdamWConfig {
            beta1: b[0].as_f64().unwrap(),
            beta2: b[1].as_f64().unwrap(),
            eps: c["eps"].as_f64().unwrap(),
            weight_decay: c["weight_decay"].as_f64().unwrap(),
        });
        let tol = if name.contains("f64") { 1e-12 } else { 1e-6 };
        for (s, lr) in c["lrs"].as_array().unwrap().iter().enumerate() {
            let mut grads = Gradients::default();
            for (i, (_, p)) in params.iter().enumerate() {
                grads.insert(p, get(&format!("grad{s}_{i}"))).unwrap();
            }
            if let Some(max) = c["clip"].as_f64() {
                let n = clip_grad_norm(&params, &mut grads, max).unwrap();
                let expect = get(&format!("norm{s}")).to_scalar_f64().unwrap();
                if (n - expect).abs() > 1e-6 * expect {
                    failures.push(format!("{name} step {s}: norm {n} vs torch {expect}"));
                }
            }
            opt.step(&mut params, &grads, lr.as_f64().unwrap()).unwrap();
            for (i, (_, p)) in params.iter().enumerate() {
                failures.extend(compare(
                    &format!("{name} step {s} param {i}"),
                    p.value(),
                    &get(&format!("param{s}_{i}")),
                    tol,
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
