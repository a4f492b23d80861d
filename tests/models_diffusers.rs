//! diffusers-named checkpoints end to end: tiny diffusers `UNet2DConditionModel` and
//! `AutoencoderKL` state dicts (tests/reference/diffusers_reference.py, seeded random float16
//! weights) load through the diffusers → ldm mapping into our UNet (single view, no camera) and
//! VAE, whose forward passes match diffusers' float64 forward.
//!
//! Tolerance: worst element `|ours − ref| / (|ref| + 0.01·max|ref|)` ≤ 2e-4 (our f32 compute
//! against float64; diffusers computes the sinusoidal timestep embedding in float32 whatever the
//! model dtype, which is part of the gap at t = 999). Observed worst: 3.8e-5 (UNet output).

mod common;

use common::compare;
use lgaa_autodiff::{no_grad, Var};
use lgaa_models::{vae, UNet, UNetConfig, Unused, VaeConfig};
use lgaa_tensor::{safetensors, Tensor};
use std::collections::BTreeMap;

const TOL: f64 = 2e-4;

fn io() -> (BTreeMap<String, Tensor>, serde_json::Value) {
    let st = safetensors::load(common::fixtures_dir().join("diffusers_io.safetensors")).unwrap();
    let meta = serde_json::from_str(&st.metadata["config"]).unwrap();
    (st.tensors, meta)
}

fn unet_config() -> UNetConfig {
    // diffusers_reference.py builds its UNet2DConditionModel with norm_num_groups 32.
    UNetConfig {
        camera_dim: None,
        norm_groups: 32,
        ..UNetConfig::tiny()
    }
}

#[test]
fn diffusers_unet_loads_and_matches_diffusers_forward() {
    let (io, meta) = io();
    let cfg = unet_config();
    let u = &meta["unet"];
    assert_eq!(u["layers_per_block"], cfg.num_res_blocks);
    assert_eq!(u["cross_attention_dim"], cfg.context_dim);
    assert_eq!(
        u["block_out_channels"],
        serde_json::json!(cfg
            .channel_mult
            .iter()
            .map(|m| m * cfg.model_channels)
            .collect::<Vec<_>>())
    );
    let path = common::fixtures_dir().join("diffusers_unet.safetensors");
    let unet = UNet::load_diffusers(&path, &cfg, &Unused::Deny).unwrap();
    let x = Var::constant(io["input/x"].clone());
    let ctx = Var::constant(io["input/context"].clone());
    let out = no_grad(|| unet.forward(&x, &io["input/t"], Some(&ctx), None, 1)).unwrap();
    let fails: Vec<String> = [
        compare("unet out", out.out.value(), &io["output/unet"], TOL),
        compare("unet mid", out.middle.value(), &io["output/unet_mid"], TOL),
    ]
    .into_iter()
    .flatten()
    .collect();
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

#[test]
fn diffusers_vae_loads_and_matches_diffusers_encode_and_decode() {
    let (io, meta) = io();
    assert_eq!(meta["scaling_factor"], vae::SCALE_FACTOR);
    let path = common::fixtures_dir().join("diffusers_vae.safetensors");
    let (enc, dec) = vae::load_diffusers(
        &path,
        // diffusers_reference.py builds its AutoencoderKL with norm_num_groups 32.
        &VaeConfig {
            norm_groups: 32,
            ..VaeConfig::tiny()
        },
        &Unused::Deny,
    )
    .unwrap();
    let img = Var::constant(io["input/image"].clone());
    let moments = no_grad(|| enc.encode(&img)).unwrap();
    let mean = no_grad(|| enc.encode_latents(&img)).unwrap();
    let decoded =
        no_grad(|| dec.decode_latents(&Var::constant(io["input/latents"].clone()))).unwrap();
    let ref_latents = io["output/vae_mean"].scale(vae::SCALE_FACTOR).unwrap();
    let fails: Vec<String> = [
        compare(
            "vae moments",
            moments.value(),
            &io["output/vae_moments"],
            TOL,
        ),
        compare("vae latents", mean.value(), &ref_latents, TOL),
        compare(
            "vae decoded",
            decoded.value(),
            &io["output/vae_decoded"],
            TOL,
        ),
    ]
    .into_iter()
    .flatten()
    .collect();
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

#[test]
fn a_tampered_diffusers_file_reports_every_problem_in_one_error() {
    let dir = std::env::temp_dir().join(format!("lgaa-diffusers-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let src = common::fixtures_dir().join("diffusers_unet.safetensors");
    let mut t = safetensors::load(&src).unwrap().tensors;
    // Missing: one resnet conv; mis-shaped: a truncated projection; unexpected: a stray key
    // that maps to no ldm name, and one that maps but the model does not have.
    t.remove("down_blocks.1.resnets.0.conv1.weight").unwrap();
    let w = t["mid_block.attentions.0.proj_in.weight"].clone();
    t.insert(
        "mid_block.attentions.0.proj_in.weight".into(),
        w.narrow(0, 0, 32).unwrap().contiguous().unwrap(),
    );
    let z = Tensor::zeros(&[3], lgaa_tensor::DType::F32, &lgaa_tensor::Device::Cpu).unwrap();
    t.insert("text_model.embeddings.weight".into(), z.clone());
    t.insert("down_blocks.0.resnets.0.conv_shortcut.bias".into(), z);
    let path = dir.join("tampered.safetensors");
    let pairs: Vec<(&str, &Tensor)> = t.iter().map(|(k, v)| (k.as_str(), v)).collect();
    safetensors::save(&path, &pairs, &BTreeMap::new()).unwrap();
    let e = UNet::load_diffusers(&path, &unet_config(), &Unused::Deny)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    for want in [
        "tampered.safetensors",
        "1 missing, 1 mis-shaped or unusable, 2 unexpected",
        "input_blocks.3.0.in_layers.2.weight [file: down_blocks.1.resnets.0.conv1.weight] (expected [32, 32, 3, 3])",
        "middle_block.1.proj_in.weight [file: mid_block.attentions.0.proj_in.weight]: model expects [64, 64]",
        "has [32, 64]",
        "text_model.embeddings.weight [3]",
        "input_blocks.1.0.skip_connection.bias [file: down_blocks.0.resnets.0.conv_shortcut.bias] [3]",
    ] {
        assert!(e.contains(want), "missing `{want}` in:\n{e}");
    }
    // Unused extras can be allowed (a full pipeline file), the other problems remain.
    let e2 = UNet::load_diffusers(
        &path,
        &unet_config(),
        &Unused::AllowPrefixes(vec![
            "text_model.".into(),
            "input_blocks.1.0.skip_connection.".into(),
        ]),
    )
    .map(|_| ())
    .unwrap_err()
    .to_string();
    assert!(
        e2.contains("1 missing, 1 mis-shaped or unusable, 0 unexpected"),
        "{e2}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
