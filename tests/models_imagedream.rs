//! The ImageDream variant of the multi-view UNet against an independent plain-PyTorch
//! implementation (tests/reference/models_reference.py, float64 from stored float16 weights): the
//! Resampler's image tokens, the decoupled image cross-attention (`to_k_ip`/`to_v_ip`, weight 0.7)
//! and the 5th reference view with a zero camera; and the paper-size ImageDream UNet's keys and
//! shapes against the same functional model run on PyTorch's meta device.
//! Tolerance: worst element `|ours − ref| / (|ref| + 0.01·max|ref|)` ≤ 2e-4 (f32 compute; observed 4.3e-5).

mod common;

use common::compare;
use lgaa_autodiff::{no_grad, Var};
use lgaa_models::unet::LDM_PREFIX;
use lgaa_models::{imagedream_frames, ParamStore, UNet, UNetConfig, Unused};
use lgaa_tensor::{safetensors, DType, Device, Tensor};
use std::collections::BTreeMap;

const TOL: f64 = 2e-4;

fn fixture() -> (
    BTreeMap<String, Tensor>,
    BTreeMap<String, Tensor>,
    serde_json::Value,
) {
    let st =
        safetensors::load(common::fixtures_dir().join("models_imagedream.safetensors")).unwrap();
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
fn tiny_imagedream_unet_matches_torch() {
    let (weights, io, meta) = fixture();
    let mut cfg = UNetConfig::imagedream_tiny();
    let ip = &meta["unet"]["image_prompt"];
    {
        let p = cfg.image_prompt.as_mut().unwrap();
        assert_eq!(ip["num_tokens"], p.num_tokens);
        let r = p.resampler.as_ref().unwrap();
        let rr = &ip["resampler"];
        assert_eq!(rr["depth"], r.depth);
        assert_eq!(rr["heads"], r.heads);
        assert_eq!(rr["dim_head"], r.dim_head);
        assert_eq!(rr["embedding_dim"], r.embedding_dim);
        assert_eq!(rr["ff_mult"], r.ff_mult);
        p.weight = ip["weight"].as_f64().unwrap();
        assert_eq!(p.weight, 0.7);
    }
    let views = meta["num_views"].as_u64().unwrap() as usize;
    let store = ParamStore::from_tensors(weights, "models_imagedream.safetensors");
    let unet = store
        .build(&Unused::Deny, |vb| UNet::new(&cfg, &at_prefix(vb.frozen())))
        .unwrap();
    let (x, cam) = imagedream_frames(
        &io["input/views"],
        &io["input/reference"],
        &io["input/cameras"],
    )
    .unwrap();
    let cam_v = cam.to_vec::<f32>().unwrap();
    assert!(
        cam_v[(views - 1) * 16..].iter().all(|&c| c == 0.0),
        "the reference view's camera is zero"
    );
    let (out, tokens) = no_grad(|| {
        let tokens = unet.image_tokens(&Var::constant(io["input/features"].clone()))?;
        let ctx = Var::cat(&[&Var::constant(io["input/context"].clone()), &tokens], 1)?;
        let out = unet.forward(
            &Var::constant(x),
            &io["input/t"],
            Some(&ctx),
            Some(&Var::constant(cam)),
            views,
        )?;
        Ok::<_, lgaa_tensor::Error>((out, tokens))
    })
    .unwrap();
    let fails: Vec<String> = [
        compare(
            "image tokens",
            tokens.value(),
            &io["output/image_tokens"],
            TOL,
        ),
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

    // The image attention acts: with weight 0 the output changes (and the check above, at 0.7,
    // would fail).
    let mut cfg0 = cfg.clone();
    cfg0.image_prompt.as_mut().unwrap().weight = 0.0;
    let (w2, _, _) = fixture();
    let u0 = ParamStore::from_tensors(w2, "again")
        .build(&Unused::Deny, |vb| {
            UNet::new(&cfg0, &at_prefix(vb.frozen()))
        })
        .unwrap();
    let (x, cam) = imagedream_frames(
        &io["input/views"],
        &io["input/reference"],
        &io["input/cameras"],
    )
    .unwrap();
    let out0 = no_grad(|| {
        let ctx = Var::cat(&[&Var::constant(io["input/context"].clone()), &tokens], 1)?;
        u0.forward(
            &Var::constant(x),
            &io["input/t"],
            Some(&ctx),
            Some(&Var::constant(cam)),
            views,
        )
    })
    .unwrap();
    assert!(compare("out at weight 0", out0.out.value(), &io["output/out"], TOL).is_some());
}

#[test]
fn paper_imagedream_unet_has_the_reference_keys_and_shapes() {
    let (_, _, meta) = fixture();
    let want: BTreeMap<String, Vec<usize>> =
        serde_json::from_value(meta["paper_keys"].clone()).unwrap();
    let store = ParamStore::meta();
    UNet::new(&UNetConfig::imagedream(), &at_prefix(store.root())).unwrap();
    let got: BTreeMap<String, Vec<usize>> = store
        .params()
        .unwrap()
        .into_iter()
        .map(|p| (p.name, p.shape))
        .collect();
    let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}, extra {extra:?}"
    );
    for (k, s) in &want {
        assert_eq!(&got[k], s, "{k}");
    }
    // 690 MVDream keys + to_k_ip/to_v_ip in 16 transformers + 51 Resampler keys.
    assert_eq!(got.len(), 690 + 32 + 51);
}

#[test]
fn image_prompt_attention_needs_the_image_tokens() {
    let store = ParamStore::random(3);
    let unet = UNet::new(&UNetConfig::imagedream_tiny(), &store.root()).unwrap();
    let x = Var::constant(Tensor::zeros(&[5, 4, 8, 8], DType::F32, &Device::Cpu).unwrap());
    let t = Tensor::full(10.0, &[5], DType::F32, &Device::Cpu).unwrap();
    // 4 tokens: no room for text before the 4 image tokens.
    let ctx = Var::constant(Tensor::zeros(&[5, 4, 24], DType::F32, &Device::Cpu).unwrap());
    let e = unet
        .forward(&x, &t, Some(&ctx), None, 5)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("image tokens"), "{e}");
    assert!(unet.forward(&x, &t, None, None, 5).is_err());
    let bad = Var::constant(Tensor::zeros(&[5, 7, 21], DType::F32, &Device::Cpu).unwrap());
    assert!(unet
        .image_tokens(&bad)
        .unwrap_err()
        .to_string()
        .contains("[B, L, 20]"));
    let v = Tensor::zeros(&[1, 4, 4, 8, 8], DType::F32, &Device::Cpu).unwrap();
    let r = Tensor::zeros(&[1, 4, 8, 4], DType::F32, &Device::Cpu).unwrap();
    let c = Tensor::zeros(&[1, 4, 16], DType::F32, &Device::Cpu).unwrap();
    assert!(imagedream_frames(&v, &r, &c).is_err());
}
