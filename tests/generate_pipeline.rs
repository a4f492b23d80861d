//! The wiring of generation (`lgaa_models::generate`) on the tiny model with random weights. The
//! DDIM step and classifier-free guidance formula are checked against diffusers elsewhere
//! (tests/models_ddim.rs); here the references are independent runs of the sampler
//! (`Ddim::sample`) over the geometry prior called directly:
//! - guidance 1 is exactly unguided sampling with the prompt's context;
//! - guidance g ≠ 1 is `ε(∅) + g·(ε(c) − ε(∅))` with `∅` the encoder's empty-prompt context;
//! - LGAA runs once, on the sample at the grid step nearest t = 150 with that step's timestep and
//!   the prompt's context, and equals `LgaaModel::forward_from_latent` on that latent;
//! - the latent entry point: `forward_from_latent` on a hand-noised VAE encoding is `forward`;
//! - image conditioning (ImageDream): guided sampling equals a sampler over the prior called by
//!   hand on the documented frames — the reference latent as a 5th frame with a zero camera, image
//!   tokens appended to the context, the unconditional half with zero features and a zero
//!   reference — with that frame's prediction dropped; deterministic for a seed.

mod common;

use lgaa_autodiff::{no_grad, Var};
use lgaa_models::generate::{
    conditioned_epsilon, generate, generate_with, initial_noise, GenerateConfig, ImagePrompt,
    Prompt,
};
use lgaa_models::{
    cfg_combine, imagedream_frames, Conditioning, Ddim, DdimConfig, LgaaConfig, LgaaModel,
    NoiseSchedule, ParamStore, VaeDecoder,
};
use lgaa_tensor::{DType, Device, Result, Tensor};

const V: usize = 4;

/// 16² views, 8² latents: a few ms per UNet pass.
fn setup() -> (LgaaModel, VaeDecoder, Tensor) {
    let cfg = LgaaConfig {
        image_size: 16,
        ..LgaaConfig::tiny()
    };
    let store = ParamStore::random(11);
    let model = LgaaModel::new(&cfg, &store).unwrap();
    let vae = VaeDecoder::new(&cfg.vae, &store.root().frozen().pp("first_stage_model")).unwrap();
    let cameras = Tensor::randn(5, 0.0, 0.5, &[1, V, 16], DType::F32, &Device::Cpu).unwrap();
    (model, vae, cameras)
}

/// A stand-in text encoder: a different `[1, 77, 24]` embedding per prompt (the empty prompt's is
/// not zero), so a wrong context anywhere changes the result.
fn embed(prompt: &str) -> Result<Tensor> {
    let seed = prompt
        .bytes()
        .fold(0x9e37u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64));
    Tensor::randn(seed, 0.0, 1.0, &[1, 77, 24], DType::F32, &Device::Cpu)
}

/// The geometry prior's ε for `[V, …]` latents with one context for every view (test's own call).
fn eps(model: &LgaaModel, x: &Tensor, t: usize, ctx: &Tensor, cameras: &Tensor) -> Tensor {
    let ts = Tensor::full(t as f64, &[V], DType::F32, &Device::Cpu).unwrap();
    let ctx = ctx
        .broadcast_to(&[V, 77, 24])
        .unwrap()
        .contiguous()
        .unwrap();
    no_grad(|| {
        model.geometry_prior.forward(
            &Var::constant(x.clone()),
            &ts,
            Some(&Var::constant(ctx)),
            Some(&Var::constant(cameras.reshape(&[V, 16]).unwrap())),
            V,
        )
    })
    .unwrap()
    .out
    .into_value()
}

fn x_t(model: &LgaaModel, seed: u64) -> Tensor {
    let h = model.config.latent_size();
    initial_noise(seed, &[V, 4, h, h]).unwrap()
}

fn vals(t: &Tensor) -> Vec<f32> {
    t.to_vec::<f32>().unwrap()
}

#[test]
fn unit_guidance_is_unguided_sampling_with_the_prompt_context() {
    let (model, vae, cams) = setup();
    let cfg = GenerateConfig {
        steps: 6,
        guidance: 1.0,
        seed: 3,
        lgaa_t: 150,
        prediction: lgaa_models::Prediction::Epsilon,
    };
    let mut calls = vec![];
    let g = generate(&model, &vae, &embed, "a chair", &cams, &cfg, &mut |d, n| {
        calls.push((d, n))
    })
    .unwrap();
    assert_eq!(calls, (1..=6).map(|d| (d, 6)).collect::<Vec<_>>());
    let ddim = Ddim::new(NoiseSchedule::default(), DdimConfig::sd21(6)).unwrap();
    let cond = embed("a chair").unwrap();
    let x0 = ddim
        .sample(&x_t(&model, 3), 0, |x, t| {
            Ok(eps(&model, x, t, &cond, &cams))
        })
        .unwrap();
    assert_eq!(
        vals(&g.latents),
        vals(&x0),
        "x_0 differs from unguided DDIM"
    );
    let img = no_grad(|| vae.decode_latents(&Var::constant(x0.clone())))
        .unwrap()
        .into_value();
    let want: Vec<f32> = vals(&img)
        .iter()
        .map(|v| (v * 0.5 + 0.5).clamp(0.0, 1.0))
        .collect();
    assert_eq!(g.images.shape(), [V, 3, 16, 16]);
    let got = vals(&g.images);
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= 1e-6,
        "MV images are not (decode(x_0) + 1)/2: {worst}"
    );
    // The seed is the only source of randomness: another seed, another sample.
    let other = generate(
        &model,
        &vae,
        &embed,
        "a chair",
        &cams,
        &GenerateConfig { seed: 4, ..cfg },
        &mut |_, _| {},
    )
    .unwrap();
    assert_ne!(vals(&other.latents), vals(&g.latents));
}

#[test]
fn guidance_mixes_the_empty_prompt_and_the_prompt() {
    let (model, vae, cams) = setup();
    let cfg = GenerateConfig {
        steps: 4,
        guidance: 3.0,
        seed: 8,
        lgaa_t: 150,
        prediction: lgaa_models::Prediction::Epsilon,
    };
    let g = generate(&model, &vae, &embed, "a lamp", &cams, &cfg, &mut |_, _| {}).unwrap();
    let ddim = Ddim::new(NoiseSchedule::default(), DdimConfig::sd21(4)).unwrap();
    let (cond, uncond) = (embed("a lamp").unwrap(), embed("").unwrap());
    let guided = |x: &Tensor, t: usize| {
        cfg_combine(
            &eps(&model, x, t, &uncond, &cams),
            &eps(&model, x, t, &cond, &cams),
            3.0,
        )
    };
    let x0 = ddim.sample(&x_t(&model, 8), 0, guided).unwrap();
    // The pipeline runs both halves as one doubled batch: equal up to f32 rounding.
    if let Some(e) = common::compare("guided x_0", &g.latents, &x0, 1e-4) {
        panic!("{e}");
    }
    let unguided = ddim
        .sample(&x_t(&model, 8), 0, |x, t| {
            Ok(eps(&model, x, t, &cond, &cams))
        })
        .unwrap();
    assert!(
        common::compare("unguided", &g.latents, &unguided, 1e-2).is_some(),
        "guidance 3 gave the unguided sample"
    );
}

#[test]
fn lgaa_runs_on_the_sample_at_the_step_nearest_150() {
    let (model, vae, cams) = setup();
    let cfg = GenerateConfig {
        steps: 50,
        guidance: 1.0,
        seed: 5,
        lgaa_t: 150,
        prediction: lgaa_models::Prediction::Epsilon,
    };
    let g = generate(&model, &vae, &embed, "a boat", &cams, &cfg, &mut |_, _| {}).unwrap();
    // docs/facts.md §4: the 50-step grid is 981, 961, …, 1; 141 and 161 are nearest to 150.
    assert_eq!((g.lgaa_step, g.lgaa_t), (42, 141));
    let ddim = Ddim::new(NoiseSchedule::default(), DdimConfig::sd21(50)).unwrap();
    let cond = embed("a boat").unwrap();
    let mut seen = None;
    ddim.sample(&x_t(&model, 5), 0, |x, t| {
        if t == 141 {
            seen = Some(x.clone());
        }
        Ok(eps(&model, x, t, &cond, &cams))
    })
    .unwrap();
    let seen = seen.unwrap();
    assert_eq!(vals(&g.lgaa_latent), vals(&seen), "LGAA saw another latent");
    // IDArb's condition latents are that step's x̂_0 = (x_t − √(1 − ᾱ)·ε̂) / √ᾱ.
    let ab = NoiseSchedule::default().alpha_bar(141).unwrap();
    let x0 = seen
        .sub(
            &eps(&model, &seen, 141, &cond, &cams)
                .scale((1.0 - ab).sqrt())
                .unwrap(),
        )
        .unwrap()
        .scale(1.0 / ab.sqrt())
        .unwrap();
    let with_x0 = |ctx: &Tensor| Conditioning {
        clean_latents: Some(x0.clone()),
        ..Conditioning::text(ctx)
    };
    let want = no_grad(|| model.forward_from_latent(&seen, &cams, 141, with_x0(&cond))).unwrap();
    for ((name, a), (_, b)) in g.splats.fields().into_iter().zip(want.fields()) {
        assert_eq!(vals(a.value()), vals(b.value()), "splat field {name}");
    }
    // The condition reaches LGAA: the empty prompt's context gives other splats.
    let other =
        no_grad(|| model.forward_from_latent(&seen, &cams, 141, with_x0(&embed("").unwrap())))
            .unwrap();
    assert_ne!(
        vals(other.positions.value()),
        vals(g.splats.positions.value())
    );
}

#[test]
fn forward_from_latent_of_the_noised_encoding_is_forward() {
    let (model, _, cams) = setup();
    let images = Tensor::rand(2, 0.0, 1.0, &[1, V, 3, 16, 16], DType::F32, &Device::Cpu).unwrap();
    let ctx = embed("x").unwrap();
    let (t, seed) = (420, 77);
    // Encode (2x − 1 into the VAE, mean latents × 0.18215) and noise by hand (docs/facts.md §3–4).
    let x = images
        .reshape(&[V, 3, 16, 16])
        .unwrap()
        .affine(2.0, -1.0)
        .unwrap();
    let z = no_grad(|| model.encoder.encode_latents(&Var::constant(x)))
        .unwrap()
        .into_value();
    let noise = Tensor::randn(seed, 0.0, 1.0, z.shape(), DType::F32, &Device::Cpu).unwrap();
    let ab = NoiseSchedule::default().alpha_bar(t).unwrap();
    let xt = z
        .affine(ab.sqrt(), 0.0)
        .unwrap()
        .add(&noise.affine((1.0 - ab).sqrt(), 0.0).unwrap())
        .unwrap();
    let cond = Conditioning {
        clean_latents: Some(z.clone()),
        ..Conditioning::text(&ctx)
    };
    let a = no_grad(|| model.forward_from_latent(&xt, &cams, t, &cond)).unwrap();
    let b = no_grad(|| model.forward(&images, &cams, t, seed, &ctx)).unwrap();
    for ((name, a), (_, b)) in a.fields().into_iter().zip(b.fields()) {
        assert_eq!(vals(a.value()), vals(b.value()), "splat field {name}");
    }
    // A latent of the wrong size is an error that names the expected shape.
    let bad = Tensor::zeros(&[V, 4, 4, 4], DType::F32, &Device::Cpu).unwrap();
    let e = model
        .forward_from_latent(&bad, &cams, t, &cond)
        .unwrap_err()
        .to_string();
    assert!(e.contains("[B·4, 4, 8, 8]"), "{e}");
}

fn image_setup() -> (LgaaModel, VaeDecoder, Tensor) {
    let cfg = LgaaConfig {
        image_size: 16,
        ..LgaaConfig::tiny_image()
    };
    let store = ParamStore::random(21);
    let model = LgaaModel::new(&cfg, &store).unwrap();
    let vae = VaeDecoder::new(&cfg.vae, &store.root().frozen().pp("first_stage_model")).unwrap();
    let cameras = Tensor::randn(5, 0.0, 0.5, &[1, V, 16], DType::F32, &Device::Cpu).unwrap();
    (model, vae, cameras)
}

/// The ImageDream prior's ε for the 4 views, by hand: frames [views; reference], zero reference
/// camera, context [text; image tokens] on every frame, the 5th frame's prediction dropped.
fn image_eps(
    model: &LgaaModel,
    x: &Tensor,
    t: usize,
    text: &Tensor,
    features: &Tensor,
    reference: &Tensor,
    cameras: &Tensor,
) -> Tensor {
    let (frames, cams) =
        imagedream_frames(&x.reshape(&[1, V, 4, 8, 8]).unwrap(), reference, cameras).unwrap();
    let ts = Tensor::full(t as f64, &[V + 1], DType::F32, &Device::Cpu).unwrap();
    no_grad(|| {
        let tokens = model
            .geometry_prior
            .image_tokens(&Var::constant(features.clone()))?;
        let ctx = Var::cat(&[&Var::constant(text.clone()), &tokens], 1)?;
        let l = ctx.shape()[1];
        let ctx = ctx.broadcast_to(&[V + 1, l, 24])?.contiguous()?;
        model.geometry_prior.forward(
            &Var::constant(frames),
            &ts,
            Some(&ctx),
            Some(&Var::constant(cams)),
            V + 1,
        )
    })
    .unwrap()
    .out
    .into_value()
    .narrow(0, 0, V)
    .unwrap()
}

#[test]
fn image_guidance_conditions_on_the_reference_frame_and_image_tokens() {
    let (model, vae, cams) = image_setup();
    let features = Tensor::randn(30, 0.0, 1.0, &[1, 5, 20], DType::F32, &Device::Cpu).unwrap();
    let latent = Tensor::randn(31, 0.0, 1.0, &[1, 4, 8, 8], DType::F32, &Device::Cpu).unwrap();
    let text = embed("").unwrap();
    let p = Prompt {
        context: text.clone(),
        uncond_context: Some(text.clone()),
        image: Some(ImagePrompt {
            features: features.clone(),
            latent: latent.clone(),
        }),
        domain_context: None,
        poses: None,
    };
    let cfg = GenerateConfig {
        steps: 4,
        ..GenerateConfig::image(6)
    };
    assert_eq!(cfg.guidance, 5.0, "the paper's image guidance");
    let g = generate_with(&model, &vae, &p, &cams, &cfg, &mut |_, _| {}).unwrap();
    let ddim = Ddim::new(NoiseSchedule::default(), DdimConfig::sd21(4)).unwrap();
    let (zf, zl) = (features.zeros_like().unwrap(), latent.zeros_like().unwrap());
    let x0 = ddim
        .sample(&x_t(&model, 6), 0, |x, t| {
            cfg_combine(
                &image_eps(&model, x, t, &text, &zf, &zl, &cams),
                &image_eps(&model, x, t, &text, &features, &latent, &cams),
                5.0,
            )
        })
        .unwrap();
    // One object at a time the pipeline's ε is the hand-made one bit for bit; the doubled batch
    // rounds differently (≈ 1e-5 in ε), which guidance 5 amplifies over the steps (observed 1e-3).
    for (f, l) in [(&zf, &zl), (&features, &latent)] {
        let c = Conditioning {
            image_features: Some(f.clone()),
            reference_latent: Some(l.clone()),
            ..Conditioning::text(&text)
        };
        let x = x_t(&model, 6);
        assert_eq!(
            vals(&conditioned_epsilon(&model, &x, 751, &cams, &c).unwrap()),
            vals(&image_eps(&model, &x, 751, &text, f, l, &cams))
        );
    }
    if let Some(e) = common::compare("image-guided x_0", &g.latents, &x0, 3e-3) {
        panic!("{e}");
    }
    assert_eq!(g.images.shape(), [V, 3, 16, 16]);
    assert_eq!(g.splats.num_splats(), V * 16 * 16);
    // Deterministic for a seed; the image matters.
    let again = generate_with(&model, &vae, &p, &cams, &cfg, &mut |_, _| {}).unwrap();
    assert_eq!(vals(&again.latents), vals(&g.latents));
    let mut q = p.clone();
    q.image.as_mut().unwrap().latent = latent.affine(-1.0, 0.0).unwrap();
    let other = generate_with(&model, &vae, &q, &cams, &cfg, &mut |_, _| {}).unwrap();
    assert_ne!(vals(&other.latents), vals(&g.latents));
    // An ImageDream prior needs the image; an MVDream one refuses it.
    let e = generate_with(
        &model,
        &vae,
        &Prompt {
            image: None,
            ..p.clone()
        },
        &cams,
        &cfg,
        &mut |_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("ImageDream") && e.contains("image condition"),
        "{e}"
    );
    let (text_model, text_vae, _) = setup();
    let e = generate_with(&text_model, &text_vae, &p, &cams, &cfg, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("MVDream"), "{e}");
}
