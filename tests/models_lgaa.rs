//! The LGAA model: the SD VAE encoder and the noise schedule against PyTorch
//! (tests/reference/lgaa_reference.py), splat shapes and ranges, the Wrapper and Switcher as
//! identities at initialisation, gradients reaching every trainable parameter and no frozen one,
//! and the paper configuration (MVDream + IDArb) built in meta mode. The other prior pairs:
//! tests/models_lgaa_priors.rs.

mod common;

use common::compare;
use lgaa_autodiff::{no_grad, Var};
use lgaa_models::lgaa::{
    ADAPTER_PREFIX, APPEARANCE_PRIOR_PREFIX, GEOMETRY_PRIOR_PREFIX, SCALE_MAX, SCALE_MIN,
    SPLAT_CHANNELS,
};
use lgaa_models::{
    LgaaConfig, LgaaModel, NoiseSchedule, ParamStore, Splats, Switcher, Unused, VaeConfig,
    VaeEncoder,
};
use lgaa_tensor::{safetensors, DType, Device, Tensor};
use std::collections::BTreeMap;

const TOL: f64 = 2e-4;

/// Tiny, and small enough for a debug-build CPU test: 16² views (8² latents).
fn tiny() -> LgaaConfig {
    LgaaConfig {
        image_size: 16,
        ..LgaaConfig::tiny()
    }
}

struct Inputs {
    images: Tensor,
    cameras: Tensor,
    context: Tensor,
}

fn inputs(cfg: &LgaaConfig, b: usize) -> Inputs {
    let (v, s, cpu) = (cfg.num_views, cfg.image_size, Device::Cpu);
    Inputs {
        images: Tensor::rand(1, 0.0, 1.0, &[b, v, 3, s, s], DType::F32, &cpu).unwrap(),
        cameras: Tensor::randn(2, 0.0, 0.5, &[b, v, 16], DType::F32, &cpu).unwrap(),
        context: Tensor::randn(
            3,
            0.0,
            1.0,
            &[b, 77, cfg.prior.context_dim],
            DType::F32,
            &cpu,
        )
        .unwrap(),
    }
}

fn values(v: &Var) -> Vec<f32> {
    v.value().to_vec::<f32>().unwrap()
}

#[test]
fn tiny_vae_encoder_matches_torch() {
    let path = common::fixtures_dir().join("lgaa_vae_encoder.safetensors");
    let st = safetensors::load(&path).unwrap();
    let (mut w, mut io) = (BTreeMap::new(), BTreeMap::new());
    for (k, v) in st.tensors {
        if k.contains('/') {
            io.insert(k, v);
        } else {
            w.insert(k, v);
        }
    }
    let store = ParamStore::from_tensors(w, path.display().to_string());
    let enc = store
        .build(&Unused::Deny, |vb| {
            VaeEncoder::new(&VaeConfig::tiny(), &vb.frozen().pp("first_stage_model"))
        })
        .unwrap();
    let x = Var::constant(io["input/image"].affine(2.0, -1.0).unwrap());
    let moments = no_grad(|| enc.encode(&x)).unwrap();
    let latents = no_grad(|| enc.encode_latents(&x)).unwrap();
    let fails: Vec<String> = [
        compare("moments", moments.value(), &io["output/moments"], TOL),
        compare("latents", latents.value(), &io["output/latents"], TOL),
    ]
    .into_iter()
    .flatten()
    .collect();
    assert!(fails.is_empty(), "{}", fails.join("\n"));

    let sched = NoiseSchedule::default();
    let want = io["schedule/alphas_cumprod"].to_vec_f64().unwrap();
    assert_eq!(want.len(), sched.num_steps());
    for (t, (a, b)) in sched.alphas_cumprod.iter().zip(&want).enumerate() {
        assert!((a - b).abs() < 1e-12, "ᾱ_{t}: ours {a}, numpy {b}");
    }
}

#[test]
fn noise_schedule_matches_facts_at_t150() {
    let s = NoiseSchedule::default();
    let ab = s.alpha_bar(150).unwrap();
    assert!((ab - 0.8278).abs() < 5e-5, "ᾱ_150 = {ab}");
    assert!((ab.sqrt() - 0.9098).abs() < 5e-5 && ((1.0 - ab).sqrt() - 0.4150).abs() < 5e-5);
    assert!(s.alpha_bar(1000).is_err());
    let cpu = Device::Cpu;
    let x0 = Tensor::randn(5, 0.0, 1.0, &[2, 4, 3, 3], DType::F32, &cpu).unwrap();
    let eps = NoiseSchedule::noise(6, x0.shape(), DType::F32, &cpu).unwrap();
    let xt = s
        .add_noise(&x0, &eps, 150)
        .unwrap()
        .to_vec::<f32>()
        .unwrap();
    let (a, e) = (x0.to_vec::<f32>().unwrap(), eps.to_vec::<f32>().unwrap());
    for i in 0..xt.len() {
        let want = ab.sqrt() * a[i] as f64 + (1.0 - ab).sqrt() * e[i] as f64;
        assert!(
            (xt[i] as f64 - want).abs() < 1e-5,
            "element {i}: {} vs {want}",
            xt[i]
        );
    }
    assert_eq!(
        eps.to_vec::<f32>().unwrap(),
        NoiseSchedule::noise(6, x0.shape(), DType::F32, &cpu)
            .unwrap()
            .to_vec::<f32>()
            .unwrap()
    );
}

#[test]
fn switcher_is_identity_at_init_and_exchanges_features_after() {
    let store = ParamStore::random(4);
    let sw = Switcher::new(&store.root().pp("s"), 8, 8).unwrap();
    let cpu = Device::Cpu;
    let g = Var::constant(Tensor::randn(1, 0.0, 1.0, &[2, 8, 3, 3], DType::F32, &cpu).unwrap());
    let a = Var::constant(Tensor::randn(2, 0.0, 1.0, &[2, 8, 3, 3], DType::F32, &cpu).unwrap());
    let (g2, a2) = sw.forward(&g, &a).unwrap();
    assert_eq!(values(&g2), values(&g));
    assert_eq!(values(&a2), values(&a));
    // Y'_g = Y_g + W·Y_a + b with W = 0.5·I, b = 0.25; Y'_a stays Y_a (its ZC is still zero).
    let eye: Vec<f32> = (0..64)
        .map(|i| if i % 9 == 0 { 0.5 } else { 0.0 })
        .collect();
    store
        .set_value(
            "s.to_geometry.weight",
            Tensor::from_vec(eye, &[8, 8, 1, 1]).unwrap(),
        )
        .unwrap();
    store
        .set_value(
            "s.to_geometry.bias",
            Tensor::full(0.25, &[8], DType::F32, &cpu).unwrap(),
        )
        .unwrap();
    let sw = Switcher::new(&store.root().pp("s"), 8, 8).unwrap();
    let (g3, a3) = sw.forward(&g, &a).unwrap();
    let (gv, av, g3v) = (values(&g), values(&a), values(&g3));
    for i in 0..gv.len() {
        assert!(
            (g3v[i] - (gv[i] + 0.5 * av[i] + 0.25)).abs() < 1e-6,
            "element {i}"
        );
    }
    assert_eq!(values(&a3), av);
}

#[test]
fn wrapper_and_switcher_reproduce_both_priors_at_init() {
    let cfg = tiny();
    let model = LgaaModel::new(&cfg, &ParamStore::random(7)).unwrap();
    let x = inputs(&cfg, 1);
    let f = model
        .features(&x.images, &x.cameras, 150, 9, &x.context)
        .unwrap();
    let check = |stream: &[Var], prior: &lgaa_models::UNetOutput, what: &str| {
        assert_eq!(stream.len(), 1 + prior.outputs.len());
        assert_eq!(
            values(&stream[0]),
            values(&prior.middle),
            "{what}: middle block differs at init"
        );
        for (i, (a, b)) in stream[1..].iter().zip(&prior.outputs).enumerate() {
            assert_eq!(
                values(a),
                values(b),
                "{what}: output block {i} differs at init"
            );
        }
    };
    check(&f.geometry, &f.geometry_prior, "geometry");
    let (ap, a) = (
        f.appearance_prior.as_ref().unwrap(),
        f.appearance.as_ref().unwrap(),
    );
    check(a, ap, "appearance");
    // The two priors have their own weights: their features differ.
    assert_ne!(values(&f.geometry_prior.middle), values(&ap.middle));
}

#[test]
fn tiny_forward_gives_splats_in_range_and_is_deterministic() {
    let cfg = tiny();
    let model = LgaaModel::new(&cfg, &ParamStore::random(7)).unwrap();
    let x = inputs(&cfg, 2);
    let s = model
        .forward(&x.images, &x.cameras, 500, 9, &x.context)
        .unwrap();
    let n = cfg.num_splats();
    assert_eq!(n, 4 * 16 * 16);
    assert_eq!(s.num_splats(), n);
    let widths = [3, 4, 2, 1, 3, 3, 1, 1];
    assert_eq!(widths.iter().sum::<usize>(), SPLAT_CHANNELS);
    for ((name, v), w) in s.fields().into_iter().zip(widths) {
        assert_eq!(v.shape(), [2, n, w], "{name}");
        let vals = values(v);
        assert!(vals.iter().all(|x| x.is_finite()), "{name}: non-finite");
        let (lo, hi) = match name {
            "positions" => (-0.5, 0.5),
            "quaternions" => (-1.0, 1.0),
            "scales" => (SCALE_MIN as f32, SCALE_MAX as f32),
            _ => (0.0, 1.0),
        };
        assert!(
            vals.iter().all(|x| *x >= lo && *x <= hi),
            "{name}: outside [{lo}, {hi}]"
        );
        let spread = vals.iter().fold(f32::MIN, |m, x| m.max(*x))
            - vals.iter().fold(f32::MAX, |m, x| m.min(*x));
        assert!(spread > 1e-4, "{name}: constant output");
    }
    for q in values(&s.quaternions).chunks(4) {
        let len: f32 = q.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((len - 1.0).abs() < 1e-4, "quaternion length {len}");
    }
    let same = model
        .forward(&x.images, &x.cameras, 500, 9, &x.context)
        .unwrap();
    assert_eq!(
        values(&same.positions),
        values(&s.positions),
        "same seed, different splats"
    );
    let other = model
        .forward(&x.images, &x.cameras, 500, 10, &x.context)
        .unwrap();
    assert_ne!(
        values(&other.positions),
        values(&s.positions),
        "the noise seed is ignored"
    );
    // A wrong view count is an error, not a panic.
    let bad = Tensor::zeros(&[1, 3, 3, 16, 16], DType::F32, &Device::Cpu).unwrap();
    assert!(model.forward(&bad, &x.cameras, 500, 9, &x.context).is_err());
}

fn weighted_loss(s: &Splats) -> Var {
    let mut loss: Option<Var> = None;
    for (i, (_, v)) in s.fields().into_iter().enumerate() {
        let w = Var::constant(
            Tensor::randn(
                100 + i as u64,
                0.0,
                1.0,
                v.shape(),
                DType::F32,
                &Device::Cpu,
            )
            .unwrap(),
        );
        let term = v.mul(&w).unwrap().sum_all().unwrap();
        loss = Some(match loss {
            Some(l) => l.add(&term).unwrap(),
            None => term,
        });
    }
    loss.unwrap() // invariant: Splats has eight fields
}

#[test]
fn gradients_reach_every_trainable_parameter_and_no_frozen_one() {
    let cfg = tiny();
    let store = ParamStore::random(7);
    let model = LgaaModel::new(&cfg, &store).unwrap();
    let x = inputs(&cfg, 1);
    let s = model
        .forward(&x.images, &x.cameras, 300, 9, &x.context)
        .unwrap();
    let g = weighted_loss(&s).backward().unwrap();
    let trainable = model.trainable();
    // 2 wrappers × (1 + 2·6) zero convs, 7 switchers × 2, 2 decoders × 3 layers; weight and bias each.
    assert_eq!(trainable.len(), 2 * (2 * 13 + 7 * 2 + 2 * 3));
    assert_eq!(
        trainable.len(),
        store.trainable().unwrap().len(),
        "a trainable parameter outside the adapter"
    );
    for (name, v) in &trainable {
        assert!(name.starts_with(&format!("{ADAPTER_PREFIX}.")), "{name}");
        let gv = g
            .get(v)
            .unwrap_or_else(|| panic!("no gradient for {name}"))
            .to_vec::<f32>()
            .unwrap();
        assert!(
            gv.iter().all(|x| x.is_finite()) && gv.iter().any(|x| *x != 0.0),
            "{name}: zero or non-finite gradient"
        );
    }
    assert_eq!(
        g.len(),
        trainable.len(),
        "a frozen weight received a gradient"
    );
    let mut frozen = 0;
    for p in store.params().unwrap().into_iter().filter(|p| !p.trainable) {
        let v = store.get(&p.name).unwrap();
        assert!(
            !v.is_tracked() && g.get(&v).is_none(),
            "frozen {} is tracked or has a gradient",
            p.name
        );
        frozen += 1;
    }
    assert!(frozen > 0);
}

#[test]
fn without_appearance_prior_the_geometry_head_predicts_all_channels() {
    let cfg = LgaaConfig {
        appearance_prior: false,
        switcher: false,
        ..tiny()
    };
    let store = ParamStore::random(8);
    let model = LgaaModel::new(&cfg, &store).unwrap();
    assert!(model.appearance_prior.is_none() && model.switchers.is_empty());
    assert_eq!(
        model.geometry_decoder.head().weight.shape()[0],
        SPLAT_CHANNELS
    );
    assert!(store
        .params()
        .unwrap()
        .iter()
        .all(|p| !p.name.starts_with(APPEARANCE_PRIOR_PREFIX)));
    let x = inputs(&cfg, 1);
    let s = model
        .forward(&x.images, &x.cameras, 150, 1, &x.context)
        .unwrap();
    assert_eq!(s.albedo.shape(), [1, cfg.num_splats(), 3]);
    assert_eq!(s.roughness.shape(), [1, cfg.num_splats(), 1]);
    // A switcher needs both branches.
    assert!(LgaaModel::new(
        &LgaaConfig {
            switcher: true,
            ..cfg
        },
        &ParamStore::random(8)
    )
    .is_err());
}

#[test]
fn paper_config_builds_in_meta_mode_and_reports_its_size() {
    let store = ParamStore::meta();
    let model = LgaaModel::new(&LgaaConfig::paper(), &store).unwrap();
    let params = store.params().unwrap();
    let count = |f: &dyn Fn(&str) -> bool| {
        params
            .iter()
            .filter(|p| f(&p.name))
            .map(|p| p.shape.iter().product::<usize>())
            .sum::<usize>()
    };
    let geometry = count(&|n| n.starts_with(&format!("{GEOMETRY_PRIOR_PREFIX}.")));
    let appearance = count(&|n| n.starts_with(&format!("{APPEARANCE_PRIOR_PREFIX}.")));
    let vae = count(&|n| n.starts_with("first_stage_model."));
    let trainable: usize = model
        .trainable()
        .iter()
        .map(|(_, v)| v.shape().iter().product::<usize>())
        .sum();
    let total = store.num_params().unwrap();
    println!("lgaa paper parameters: total {total}, geometry prior {geometry}, appearance prior {appearance}, vae {vae}, trainable {trainable}");
    // docs/facts.md §1: the SD-2.1 UNet has 865,910,724 parameters; MVDream's camera_embed adds 1,661,440.
    assert_eq!(geometry, 865_910_724 + 1_661_440);
    // SD-2.1's AutoencoderKL (encoder, decoder, quant convs).
    assert_eq!(vae, 83_653_863);
    // IDArb (docs/facts.md §2): the paper-size key list of the PyTorch reference (meta device).
    let idarb = safetensors::load(common::fixtures_dir().join("models_idarb.safetensors")).unwrap();
    let meta: serde_json::Value = serde_json::from_str(&idarb.metadata["config"]).unwrap();
    let want: BTreeMap<String, Vec<usize>> =
        serde_json::from_value(meta["paper_keys"].clone()).unwrap();
    assert_eq!(
        appearance,
        want.values()
            .map(|s| s.iter().product::<usize>())
            .sum::<usize>()
    );
    assert_eq!(total, geometry + appearance + vae + trainable);
    assert_eq!(
        count(&|n| n.starts_with(&format!("{ADAPTER_PREFIX}."))),
        trainable
    );
    assert!(
        trainable > 0 && trainable < total / 5,
        "trainable {trainable} of {total}"
    );
}

#[test]
fn splat_activations_match_closed_forms_and_finite_differences() {
    use lgaa_models::lgaa::SCALE_LOGIT_OFFSET;
    let cpu = Device::Cpu;
    let g = Tensor::randn(31, 0.0, 2.0, &[2, 5, 13], DType::F64, &cpu).unwrap();
    let m = Tensor::randn(32, 0.0, 2.0, &[2, 5, 5], DType::F64, &cpu).unwrap();
    let s = Splats::from_raw(&Var::constant(g.clone()), &Var::constant(m.clone())).unwrap();
    let (gv, mv) = (g.to_vec_f64().unwrap(), m.to_vec_f64().unwrap());
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    let get = |v: &Var| v.value().to_vec_f64().unwrap();
    let (pos, quat, scale, op, col) = (
        get(&s.positions),
        get(&s.quaternions),
        get(&s.scales),
        get(&s.opacity),
        get(&s.color),
    );
    let (alb, met, rough) = (get(&s.albedo), get(&s.metallic), get(&s.roughness));
    let close = |a: f64, b: f64, what: &str| assert!((a - b).abs() < 1e-12, "{what}: {a} vs {b}");
    for r in 0..10 {
        let x = &gv[r * 13..r * 13 + 13];
        let y = &mv[r * 5..r * 5 + 5];
        let qn = (x[3..7].iter().map(|q| q * q).sum::<f64>() + 1e-12).sqrt();
        for c in 0..3 {
            close(pos[r * 3 + c], 0.5 * x[c].tanh(), "position");
            close(col[r * 3 + c], sig(x[10 + c]), "colour");
            close(alb[r * 3 + c], sig(y[c]), "albedo");
        }
        for c in 0..4 {
            close(quat[r * 4 + c], x[3 + c] / qn, "quaternion");
        }
        for c in 0..2 {
            close(
                scale[r * 2 + c],
                SCALE_MIN + (SCALE_MAX - SCALE_MIN) * sig(x[7 + c] - SCALE_LOGIT_OFFSET),
                "scale",
            );
        }
        close(op[r], sig(x[9]), "opacity");
        close(met[r], sig(y[3]), "metallic");
        close(rough[r], sig(y[4]), "roughness");
    }
    let f = |v: &[Var]| {
        let s = Splats::from_raw(&v[0], &v[1])?;
        let flat: Vec<Var> = s
            .fields()
            .iter()
            .map(|(_, x)| x.reshape(&[x.shape().iter().product()]))
            .collect::<lgaa_tensor::Result<_>>()?;
        Var::cat(&flat.iter().collect::<Vec<_>>(), 0)
    };
    let rep = lgaa_autodiff::gradcheck(f, &[g, m], 1e-6).unwrap();
    assert!(rep.worst_error < 1e-7, "{rep}");
}

#[test]
fn recompute_gives_bit_identical_splat_gradients() {
    let store = ParamStore::random(7);
    let x = inputs(&tiny(), 1);
    let grads = |recompute: bool| {
        let model = LgaaModel::new(
            &LgaaConfig {
                recompute,
                ..tiny()
            },
            &store,
        )
        .unwrap();
        let g = weighted_loss(
            &model
                .forward(&x.images, &x.cameras, 300, 9, &x.context)
                .unwrap(),
        )
        .backward()
        .unwrap();
        model
            .trainable()
            .iter()
            .map(|(n, v)| (n.clone(), g.get(v).unwrap().to_vec::<f32>().unwrap()))
            .collect::<Vec<_>>()
    };
    for ((n, a), (_, b)) in grads(false).into_iter().zip(grads(true)) {
        assert_eq!(a, b, "{n}");
    }
}

/// Frozen weights held in bf16 (`model.prior_dtype = bf16`) are widened inside each op, so the
/// model computes exactly what an f32 store holding the same (bf16-representable) values computes:
/// the same splats and trainable gradients, bit for bit, from about half the frozen bytes.
#[test]
fn bf16_frozen_weights_compute_exactly_as_their_f32_values() {
    let cfg = tiny();
    let half = ParamStore::random(7)
        .with_frozen_dtype(DType::BF16)
        .unwrap();
    let model_h = LgaaModel::new(&cfg, &half).unwrap();
    let widened: BTreeMap<String, Tensor> = half
        .params()
        .unwrap()
        .iter()
        .map(|p| {
            let v = half.get(&p.name).unwrap().value().to_dtype(DType::F32);
            (p.name.clone(), v.unwrap())
        })
        .collect();
    let full = ParamStore::from_tensors(widened, "widened");
    let model_f = LgaaModel::new(&cfg, &full).unwrap();
    full.finish(&Unused::Deny).unwrap();

    let held: Vec<(bool, DType)> = half
        .params()
        .unwrap()
        .iter()
        .map(|p| (p.trainable, half.get(&p.name).unwrap().value().dtype()))
        .collect();
    assert!(held.contains(&(false, DType::BF16)));
    assert!(!held.contains(&(true, DType::BF16)));
    let (fh, th) = half.value_bytes().unwrap();
    let (ff, tf) = full.value_bytes().unwrap();
    assert_eq!(th, tf, "trainable parameters stay f32");
    let ratio = fh as f64 / ff as f64;
    assert!(
        (0.5..0.52).contains(&ratio),
        "frozen bytes bf16/f32 = {ratio}"
    );

    let x = inputs(&cfg, 1);
    let run = |m: &LgaaModel| {
        let s = m
            .forward(&x.images, &x.cameras, 300, 9, &x.context)
            .unwrap();
        let fields: Vec<Vec<f32>> = s.fields().iter().map(|(_, v)| values(v)).collect();
        let g = weighted_loss(&s).backward().unwrap();
        let grads: Vec<(String, Vec<f32>)> = m
            .trainable()
            .iter()
            .map(|(n, v)| (n.clone(), g.get(v).unwrap().to_vec::<f32>().unwrap()))
            .collect();
        (fields, grads)
    };
    let (sh, gh) = run(&model_h);
    let (sf, gf) = run(&model_f);
    for (i, (a, b)) in sh.iter().zip(&sf).enumerate() {
        assert!(a == b, "splat field {i} differs");
    }
    for ((n, a), (_, b)) in gh.iter().zip(&gf) {
        assert!(a == b, "gradient of {n} differs");
    }
}
