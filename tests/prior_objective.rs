//! One training step of the priors against plain PyTorch (tests/reference/prior_reference.py,
//! float64 from the stored weights): the multi-view diffusion objective with per-object
//! timesteps and a dropped caption, in epsilon and v prediction, and the autoencoder objective
//! (reconstruction + KL through the reparameterised posterior) — losses and gradients.
//! Tolerance: worst element `|ours − ref| / (|ref| + 0.01·max|ref|)` (f32 compute).

mod common;

use common::compare;
use lgaa_autodiff::Var;
use lgaa_models::lgaa::VAE_PREFIX;
use lgaa_models::unet::LDM_PREFIX;
use lgaa_models::{
    NoiseSchedule, ParamStore, Prediction, UNet, UNetConfig, Unused, VaeConfig, VaeDecoder,
    VaeEncoder, VarBuilder,
};
use lgaa_tensor::{safetensors, Tensor};
use lgaa_train::prior_task::{
    idarb_loss, mvdream_loss, vae_step_loss, AppearanceBatch, DiffusionBatch,
};
use std::collections::BTreeMap;

const LOSS_TOL: f64 = 1e-5;
const GRAD_TOL: f64 = 1e-3;

struct Fixture {
    weights: BTreeMap<String, Tensor>,
    io: BTreeMap<String, Tensor>,
}

fn fixture(name: &str) -> Fixture {
    let st = safetensors::load(common::fixtures_dir().join(name)).unwrap();
    let (mut weights, mut io) = (BTreeMap::new(), BTreeMap::new());
    for (k, v) in st.tensors {
        if k.contains('/') {
            io.insert(k, v);
        } else {
            weights.insert(k, v);
        }
    }
    Fixture { weights, io }
}

/// The fixture's UNet (`channel_mult [1, 2]` over `base`), trainable or frozen, and its store.
fn fixture_unet(f: &Fixture, name: &str, base: UNetConfig, trainable: bool) -> (ParamStore, UNet) {
    let cfg = UNetConfig {
        channel_mult: vec![1, 2],
        ..base
    };
    let store = ParamStore::from_tensors(f.weights.clone(), name);
    let unet = store
        .build(&Unused::Deny, |vb| {
            let vb = if trainable {
                vb.trainable()
            } else {
                vb.frozen()
            };
            UNet::new(&cfg, &at(vb, LDM_PREFIX))
        })
        .unwrap();
    (store, unet)
}

fn at(vb: VarBuilder, dotted: &str) -> VarBuilder {
    dotted.split('.').fold(vb, |v, p| v.pp(p))
}

/// [`compare`] with an absolute floor: some weights get exactly zero gradient (a per-channel
/// constant before a GroupNorm of one channel per group, such as the time embedding added in a
/// 32-channel ResBlock, is normalised away), which f32 gives as round-off of the size of the
/// other gradients' terms. `floor` is a small fraction of the largest reference gradient.
fn compare_with_floor(
    what: &str,
    ours: &Tensor,
    theirs: &Tensor,
    tol: f64,
    floor: f64,
) -> Option<String> {
    let (a, b) = (ours.to_vec_f64().unwrap(), theirs.to_vec_f64().unwrap());
    if a.len() != b.len() {
        return compare(what, ours, theirs, tol);
    }
    let scale = 0.01 * b.iter().fold(0.0f64, |m, v| m.max(v.abs())) + floor;
    let (mut worst, mut at) = (0.0, 0);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        let e = (x - y).abs() / (y.abs() + scale);
        if !(e <= worst) {
            (worst, at) = (e, i);
        }
    }
    (!(worst <= tol)).then(|| {
        format!(
            "{what}: error {worst:.3e} > {tol:.0e} at element {at}: ours {} reference {}",
            a[at], b[at]
        )
    })
}

/// The floor of [`compare_with_floor`]: 1e-5 of the largest reference gradient under `prefix`.
fn floor_of(io: &BTreeMap<String, Tensor>, prefix: &str) -> f64 {
    io.iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .flat_map(|(_, t)| t.to_vec_f64().unwrap())
        .fold(0.0f64, |m, v| m.max(v.abs()))
        * 1e-5
}

/// Compares the gradient of every trainable parameter of `store` that `io` has a reference for
/// (`{prefix}{name}`), with the floor of [`floor_of`]; returns how many were compared.
fn check_grads(
    store: &ParamStore,
    grads: &lgaa_autodiff::Gradients,
    io: &BTreeMap<String, Tensor>,
    prefix: &str,
    fails: &mut Vec<String>,
) -> usize {
    let floor = floor_of(io, prefix);
    let mut checked = 0;
    for (name, var) in store.trainable().unwrap() {
        let Some(r) = io.get(&format!("{prefix}{name}")) else {
            continue;
        };
        let g = grads
            .get(&var)
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        if let Some(m) = compare_with_floor(&format!("{prefix}{name}"), g, r, GRAD_TOL, floor) {
            fails.push(m);
        }
        checked += 1;
    }
    let want = io.keys().filter(|k| k.starts_with(prefix)).count();
    assert_eq!(
        checked, want,
        "every reference gradient ({prefix}) has a parameter"
    );
    checked
}

fn scalar(t: &Tensor) -> f64 {
    t.to_vec_f64().unwrap()[0]
}

fn ints(t: &Tensor) -> Vec<i64> {
    t.to_vec::<i64>().unwrap()
}

#[test]
fn multiview_diffusion_step_matches_torch_in_eps_and_v_prediction() {
    let f = fixture("prior_mvdream_step.safetensors");
    let (store, unet) = fixture_unet(
        &f,
        "prior_mvdream_step.safetensors",
        UNetConfig::tiny(),
        true,
    );
    let io = &f.io;
    let t: Vec<usize> = ints(&io["input/t"]).iter().map(|&t| t as usize).collect();
    let drop: Vec<bool> = ints(&io["input/drop"]).iter().map(|&d| d != 0).collect();
    assert_eq!(drop, [false, true], "the fixture drops the second caption");
    let (context, uncond) = (
        Var::constant(io["input/context"].clone()),
        Var::constant(io["input/uncond"].clone()),
    );
    let batch = DiffusionBatch {
        x0: &io["input/x0"],
        eps: &io["input/eps"],
        t: &t,
        context: &context,
        uncond: &uncond,
        drop: &drop,
        cameras: &io["input/camera"],
    };
    let schedule = NoiseSchedule::default();
    let mut fails = vec![];
    for (pred, key) in [(Prediction::Epsilon, "eps"), (Prediction::VPrediction, "v")] {
        let loss = mvdream_loss(&unet, &schedule, pred, &batch, 4).unwrap();
        let (ours, theirs) = (
            loss.value().to_scalar_f64().unwrap(),
            scalar(&io[&format!("loss/{key}")]),
        );
        if !((ours - theirs).abs() <= LOSS_TOL * theirs.abs()) {
            fails.push(format!("loss ({key}): ours {ours} torch {theirs}"));
        }
        let grads = loss.backward().unwrap();
        let checked = check_grads(&store, &grads, io, &format!("grad_{key}/"), &mut fails);
        assert!(checked >= 2);
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

/// Dropping a caption is exactly conditioning on the empty prompt: the same step with the second
/// object's context set to the empty prompt's and nothing dropped gives the same loss, and a step
/// that keeps the caption gives another.
#[test]
fn a_dropped_caption_is_the_empty_prompts_context() {
    let f = fixture("prior_mvdream_step.safetensors");
    let (_, unet) = fixture_unet(
        &f,
        "prior_mvdream_step.safetensors",
        UNetConfig::tiny(),
        false,
    );
    let io = &f.io;
    let ctx = &io["input/context"];
    let un = &io["input/uncond"];
    let replaced = Tensor::cat(&[&ctx.narrow(0, 0, 1).unwrap(), un], 0).unwrap();
    let schedule = NoiseSchedule::default();
    let uncond = Var::constant(un.clone());
    let loss = |context: &Tensor, drop: &[bool]| {
        let context = Var::constant(context.clone());
        let b = DiffusionBatch {
            x0: &io["input/x0"],
            eps: &io["input/eps"],
            t: &[150, 700],
            context: &context,
            uncond: &uncond,
            drop,
            cameras: &io["input/camera"],
        };
        mvdream_loss(&unet, &schedule, Prediction::Epsilon, &b, 4)
            .unwrap()
            .value()
            .to_scalar_f64()
            .unwrap()
    };
    let dropped = loss(ctx, &[false, true]);
    assert_eq!(dropped, loss(&replaced, &[false, false]));
    assert_ne!(dropped, loss(ctx, &[false, false]));
    assert!((dropped - scalar(&io["loss/eps"])).abs() <= LOSS_TOL * dropped.abs());
}

#[test]
fn autoencoder_step_matches_torch() {
    let f = fixture("prior_vae_step.safetensors");
    let cfg = VaeConfig::tiny();
    let store = ParamStore::from_tensors(f.weights.clone(), "prior_vae_step.safetensors");
    let (enc, dec) = store
        .build(&Unused::Deny, |vb| {
            let vb = at(vb.trainable(), VAE_PREFIX);
            Ok((VaeEncoder::new(&cfg, &vb)?, VaeDecoder::new(&cfg, &vb)?))
        })
        .unwrap();
    let io = &f.io;
    let w = scalar(&io["input/kl_weight"]);
    let (loss, l1, kl) = vae_step_loss(&enc, &dec, &io["input/x"], &io["input/noise"], w).unwrap();
    let n = io["input/x"].shape()[0] as f64;
    let mut fails = vec![];
    for (what, ours, theirs) in [
        (
            "loss",
            loss.value().to_scalar_f64().unwrap(),
            scalar(&io["loss/total"]),
        ),
        (
            "l1",
            l1.value().to_scalar_f64().unwrap(),
            scalar(&io["loss/l1"]),
        ),
        (
            "kl per image",
            kl.value().to_scalar_f64().unwrap(),
            scalar(&io["loss/kl_sum"]) / n,
        ),
    ] {
        if !((ours - theirs).abs() <= LOSS_TOL * theirs.abs()) {
            fails.push(format!("{what}: ours {ours} torch {theirs}"));
        }
    }
    // The KL term is large enough to matter: without it the loss would be the L1 alone.
    assert!(scalar(&io["loss/total"]) - scalar(&io["loss/l1"]) > 1e-4);
    let grads = loss.backward().unwrap();
    check_grads(&store, &grads, io, "grad/", &mut fails);
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

#[test]
fn appearance_step_matches_torch_with_min_snr_weighting_and_a_dropped_condition() {
    let f = fixture("prior_idarb_step.safetensors");
    let (store, unet) = fixture_unet(
        &f,
        "prior_idarb_step.safetensors",
        UNetConfig::idarb_tiny(),
        true,
    );
    let io = &f.io;
    let t: Vec<usize> = ints(&io["input/t"]).iter().map(|&t| t as usize).collect();
    let drop: Vec<bool> = ints(&io["input/drop"]).iter().map(|&d| d != 0).collect();
    assert_eq!(drop, [false, true]);
    let batch = AppearanceBatch {
        x0: &io["input/x0"],
        eps: &io["input/eps"],
        t: &t,
        condition: &io["input/condition"],
        drop: &drop,
        domain_context: &io["input/domain_context"],
        poses: &io["input/pose"],
    };
    let gamma = scalar(&io["input/min_snr_gamma"]);
    let loss = idarb_loss(
        &unet,
        &NoiseSchedule::default(),
        Prediction::VPrediction,
        &batch,
        2,
        gamma,
    )
    .unwrap();
    let mut fails = vec![];
    let (ours, theirs) = (
        loss.value().to_scalar_f64().unwrap(),
        scalar(&io["loss/v_min_snr"]),
    );
    if !((ours - theirs).abs() <= LOSS_TOL * theirs.abs()) {
        fails.push(format!("loss: ours {ours} torch {theirs}"));
    }
    // Without the weighting the loss differs (at t = 50 the weight is 5/SNR ≈ 0.26).
    let plain = idarb_loss(
        &unet,
        &NoiseSchedule::default(),
        Prediction::VPrediction,
        &batch,
        2,
        0.0,
    )
    .unwrap();
    assert!((plain.value().to_scalar_f64().unwrap() - ours).abs() > 1e-4 * ours.abs());
    let grads = loss.backward().unwrap();
    check_grads(&store, &grads, io, "grad/", &mut fails);
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

/// The text tower trained with the multi-view prior (`prior.train_text_tower`): open_clip's text
/// model gives the contexts of two captions and of the empty prompt (its penultimate features),
/// the second caption is dropped; the v-prediction loss and the gradients into both the UNet and
/// the tower (token and position embeddings, a block, the final LayerNorm) match PyTorch.
#[test]
fn text_tower_trained_with_the_prior_matches_torch() {
    let name = "prior_text_step.safetensors";
    let f = fixture(name);
    let store = ParamStore::from_tensors(f.weights.clone(), name);
    let cfg = UNetConfig {
        channel_mult: vec![1, 2],
        ..UNetConfig::tiny()
    };
    let text_cfg = lgaa_clip::TextConfig {
        context_length: 8,
        vocab_size: 64,
        width: 24,
        heads: 3,
        layers: 2,
        output_dim: 24,
    };
    let (unet, tower) = store
        .build(&Unused::Deny, |vb| {
            let vb = vb.trainable();
            Ok((
                UNet::new(&cfg, &at(vb.clone(), LDM_PREFIX))?,
                lgaa_clip::TextTransformer::new(&text_cfg, &at(vb, lgaa_clip::LDM_PREFIX))?,
            ))
        })
        .unwrap();
    let io = &f.io;
    let t: Vec<usize> = ints(&io["input/t"]).iter().map(|&t| t as usize).collect();
    let drop: Vec<bool> = ints(&io["input/drop"]).iter().map(|&d| d != 0).collect();
    let feats = tower.penultimate(&io["input/tokens"]).unwrap();
    let (context, uncond) = (
        feats.narrow(0, 0, 2).unwrap(),
        feats.narrow(0, 2, 1).unwrap(),
    );
    let batch = DiffusionBatch {
        x0: &io["input/x0"],
        eps: &io["input/eps"],
        t: &t,
        context: &context,
        uncond: &uncond,
        drop: &drop,
        cameras: &io["input/camera"],
    };
    let loss = mvdream_loss(
        &unet,
        &NoiseSchedule::default(),
        Prediction::VPrediction,
        &batch,
        4,
    )
    .unwrap();
    let mut fails = vec![];
    let (ours, theirs) = (loss.value().to_scalar_f64().unwrap(), scalar(&io["loss/v"]));
    if !((ours - theirs).abs() <= LOSS_TOL * theirs.abs()) {
        fails.push(format!("loss: ours {ours} torch {theirs}"));
    }
    let grads = loss.backward().unwrap();
    let checked = check_grads(&store, &grads, io, "grad/", &mut fails);
    assert_eq!(checked, 8);
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}
