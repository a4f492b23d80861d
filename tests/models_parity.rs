//! Forward and gradient parity of the MVDream UNet blocks against an independent plain-PyTorch
//! implementation (tests/reference/models_reference.py, float64 from the stored weights).
//! Tolerance: worst element `|ours − ref| / (|ref| + 0.01·max|ref|)` ≤ 2e-4 (f32 compute).

mod common;

use common::compare;
use lgaa_autodiff::{no_grad, Var};
use lgaa_models::layers::{Conv2d, ResBlock, SpatialTransformer};
use lgaa_models::unet::LDM_PREFIX;
use lgaa_models::{ParamStore, UNet, UNetConfig, Unused, VaeConfig, VaeDecoder};
use lgaa_tensor::{safetensors, Tensor};
use std::collections::BTreeMap;

// Observed worst 8.6e-5 (output block 4); the margin allows for other SIMD paths of gemm.
const TOL: f64 = 2e-4;

fn split(
    path: &std::path::Path,
) -> (
    BTreeMap<String, Tensor>,
    BTreeMap<String, Tensor>,
    BTreeMap<String, String>,
) {
    let st = safetensors::load(path).unwrap();
    let (mut w, mut io) = (BTreeMap::new(), BTreeMap::new());
    for (k, v) in st.tensors {
        if k.starts_with("input/") || k.starts_with("output/") || k.starts_with("grad/") {
            io.insert(k, v);
        } else {
            w.insert(k, v);
        }
    }
    (w, io, st.metadata)
}

#[test]
fn tiny_unet_forward_and_features_match_torch() {
    let path = common::fixtures_dir().join("models_unet.safetensors");
    let (weights, io, meta) = split(&path);
    let cfg = UNetConfig::tiny();
    let m: serde_json::Value = serde_json::from_str(&meta["config"]).unwrap();
    let u = &m["unet"];
    assert_eq!(u["model_channels"], cfg.model_channels);
    assert_eq!(u["channel_mult"], serde_json::json!(cfg.channel_mult));
    assert_eq!(
        u["attention_resolutions"],
        serde_json::json!(cfg.attention_resolutions)
    );
    assert_eq!(u["num_res_blocks"], cfg.num_res_blocks);
    assert_eq!(u["num_head_channels"], cfg.num_head_channels);
    assert_eq!(u["context_dim"], cfg.context_dim);
    let views = m["num_views"].as_u64().unwrap() as usize;

    let store = ParamStore::from_tensors(weights, path.display().to_string());
    // Every stored weight is used (the fixture holds f16 weights: converted to f32 at load).
    let unet = store
        .build(&Unused::Deny, |vb| {
            let mut vb = vb.frozen();
            for p in LDM_PREFIX.split('.') {
                vb = vb.pp(p);
            }
            UNet::new(&cfg, &vb)
        })
        .unwrap();
    assert!(store.trainable().unwrap().is_empty());
    let x = Var::constant(io["input/x"].clone());
    let ctx = Var::constant(io["input/context"].clone());
    let cam = Var::constant(io["input/camera"].clone());
    let out = no_grad(|| unet.forward(&x, &io["input/t"], Some(&ctx), Some(&cam), views)).unwrap();

    let mut fails = vec![];
    let mut check = |name: &str, v: &Var| {
        let r = &io[&format!("output/{name}")];
        if let Some(f) = compare(name, v.value(), r, TOL) {
            fails.push(f);
        }
    };
    check("out", &out.out);
    assert_eq!(out.skips.len(), 6);
    assert_eq!(out.outputs.len(), 6);
    for (i, s) in out.skips.iter().enumerate() {
        check(&format!("skip.{i}"), s);
    }
    check("middle", &out.middle);
    for (i, s) in out.outputs.iter().enumerate() {
        check(&format!("output.{i}"), s);
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

#[test]
fn gradients_reach_a_trainable_conv_through_frozen_blocks_as_in_torch() {
    let path = common::fixtures_dir().join("models_grad.safetensors");
    let (weights, io, _) = split(&path);
    let store = ParamStore::from_tensors(weights, path.display().to_string());
    let (res, zc, st) = store
        .build(&Unused::Deny, |vb| {
            let f = vb.frozen();
            Ok((
                ResBlock::new(&f.pp("res"), 32, 64, 128, 32)?,
                Conv2d::new(&vb.pp("zc"), 64, 64, 1, 1, 0)?,
                SpatialTransformer::new(&f.pp("st"), 64, 4, 16, 1, 24)?,
            ))
        })
        .unwrap();
    let x = Var::param(io["input/x"].clone());
    let emb = Var::constant(io["input/emb"].clone());
    let ctx = Var::constant(io["input/context"].clone());
    let y = st
        .forward(
            &zc.forward(&res.forward(&x, &emb).unwrap()).unwrap(),
            Some(&ctx),
            2,
        )
        .unwrap();
    let mut fails: Vec<String> = compare("y", y.value(), &io["output/y"], TOL)
        .into_iter()
        .collect();
    let loss = y
        .mul(&Var::constant(io["input/up"].clone()))
        .unwrap()
        .sum_all()
        .unwrap();
    let g = loss.backward().unwrap();
    assert_eq!(
        g.len(),
        3,
        "only x and the trainable conv's weight and bias receive gradients"
    );
    let zw = zc.weight.clone();
    let zb = zc.bias.clone().unwrap();
    for (name, v) in [("x", &x), ("zc.weight", &zw), ("zc.bias", &zb)] {
        let got = g.get(v).unwrap_or_else(|| panic!("no gradient for {name}"));
        fails.extend(compare(
            &format!("grad {name}"),
            got,
            &io[&format!("grad/{name}")],
            TOL,
        ));
    }
    assert!(!res.in_conv.weight.is_tracked() && g.get(&res.in_conv.weight).is_none());
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

#[test]
fn tiny_vae_decoder_matches_torch() {
    let path = common::fixtures_dir().join("models_vae.safetensors");
    let (weights, io, _) = split(&path);
    let store = ParamStore::from_tensors(weights, path.display().to_string());
    let vae = store
        .build(&Unused::Deny, |vb| {
            VaeDecoder::new(
                &VaeConfig::tiny(),
                &vb.frozen().pp(lgaa_models::vae::LDM_PREFIX),
            )
        })
        .unwrap();
    let y = no_grad(|| vae.decode_latents(&Var::constant(io["input/z"].clone()))).unwrap();
    if let Some(f) = compare("image", y.value(), &io["output/image"], TOL) {
        panic!("{f}");
    }
}
