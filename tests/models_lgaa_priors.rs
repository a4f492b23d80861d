//! LGAA over each pair of priors (MVDream or ImageDream geometry × IDArb or MVDream-shaped
//! appearance), tiny: each prior is fed what it takes (checked against direct UNet calls built
//! here by hand: ImageDream's reference frame and image tokens, IDArb's 8 channels
//! `cat(x_t, z_0)`, domain batching and CaPE poses), the wrapped streams reproduce both priors
//! exactly at initialisation, a non-zero Switcher exchanges features in the documented alignment
//! (closed form: reference frames untouched, domains stacked into channels), gradients reach every
//! trainable parameter and no frozen one, bad combinations or missing conditions are errors
//! that name the problem, and ImageDream + IDArb with non-zero adapter weights matches a plain
//! PyTorch reference forward and backward (tests/reference/lgaa_priors_reference.py).

mod common;

use common::{compare, compare_norm};
use lgaa_autodiff::{no_grad, Var};
use lgaa_models::lgaa::{Conditioning, APPEARANCE_PRIOR_PREFIX, GEOMETRY_PRIOR_PREFIX};
use lgaa_models::unet::{idarb_pose, imagedream_frames};
use lgaa_models::{
    AppearancePrior, GeometryPrior, LgaaConfig, LgaaModel, ParamStore, Scale, UNetConfig,
};
use lgaa_tensor::{DType, Device, Tensor};

const V: usize = 4;

/// 16² views (8² latents).
fn config(g: GeometryPrior, a: AppearancePrior) -> LgaaConfig {
    LgaaConfig {
        image_size: 16,
        ..LgaaConfig::new(Scale::Tiny, g, a)
    }
}

fn combos() -> Vec<LgaaConfig> {
    let mut out = vec![];
    for g in [GeometryPrior::MvDream, GeometryPrior::ImageDream] {
        for a in [AppearancePrior::IdArb, AppearancePrior::MvDream] {
            out.push(config(g, a));
        }
    }
    out
}

struct Inputs {
    images: Tensor,
    cameras: Tensor,
    cond: Conditioning,
}

fn randn(seed: u64, std: f64, shape: &[usize]) -> Tensor {
    Tensor::randn(seed, 0.0, std, shape, DType::F32, &Device::Cpu).unwrap()
}

/// Cameras on a ring at distance 1.6 (so that IDArb's poses are not degenerate), text context,
/// image features (ImageDream) and distinct domain contexts (IDArb).
fn inputs(cfg: &LgaaConfig, b: usize) -> Inputs {
    let s = cfg.image_size;
    let mut cams = vec![];
    for i in 0..b * V {
        let az = 0.4 + i as f64 * std::f64::consts::FRAC_PI_2;
        let (x, y, z) = (1.5 * az.cos(), 1.5 * az.sin(), 0.5 + 0.1 * i as f64);
        let m = [
            1.0, 0.2, 0.0, x, 0.0, 1.0, 0.3, y, 0.1, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0,
        ];
        cams.extend(m.map(|v: f64| v as f32));
    }
    let mut cond = Conditioning::text(&randn(3, 1.0, &[b, 7, cfg.prior.context_dim]));
    if let Some(r) = cfg
        .prior
        .image_prompt
        .as_ref()
        .and_then(|ip| ip.resampler.as_ref())
    {
        cond.image_features = Some(randn(4, 1.0, &[b, 5, r.embedding_dim]));
    }
    if cfg.appearance.domains.is_some() {
        cond.domain_context = Some(randn(5, 1.0, &[3, 6, cfg.appearance.context_dim]));
    }
    Inputs {
        images: Tensor::rand(1, 0.0, 1.0, &[b, V, 3, s, s], DType::F32, &Device::Cpu).unwrap(),
        cameras: Tensor::from_vec(cams, &[b, V, 16]).unwrap(),
        cond,
    }
}

fn vals(v: &Var) -> Vec<f32> {
    v.value().to_vec::<f32>().unwrap()
}

fn name(cfg: &LgaaConfig) -> String {
    format!(
        "{} + {}",
        cfg.geometry_kind.name(),
        cfg.appearance_kind.name()
    )
}

#[test]
fn every_prior_pair_reproduces_both_priors_at_init() {
    for cfg in combos() {
        let what = name(&cfg);
        let model = LgaaModel::new(&cfg, &ParamStore::random(7)).unwrap();
        let x = inputs(&cfg, 2);
        let f = model
            .features(&x.images, &x.cameras, 150, 9, &x.cond)
            .unwrap();
        let ap = f.appearance_prior.as_ref().unwrap();
        // The batch layouts of the module docs: B·F frames and B·V·T images.
        assert_eq!(
            f.geometry_prior.middle.shape()[0],
            2 * cfg.geometry_frames(),
            "{what}"
        );
        assert_eq!(
            ap.middle.shape()[0],
            2 * V * cfg.appearance_domains(),
            "{what}"
        );
        for (stream, prior, side) in [
            (&f.geometry, &f.geometry_prior, "geometry"),
            (f.appearance.as_ref().unwrap(), ap, "appearance"),
        ] {
            assert_eq!(stream.len(), 1 + prior.outputs.len());
            assert_eq!(
                vals(&stream[0]),
                vals(&prior.middle),
                "{what}: {side} middle block differs at init"
            );
            for (i, (a, b)) in stream[1..].iter().zip(&prior.outputs).enumerate() {
                assert_eq!(
                    vals(a),
                    vals(b),
                    "{what}: {side} output block {i} differs at init"
                );
            }
        }
        let s = model.decode_splats(&f, 2).unwrap();
        assert_eq!(s.positions.shape(), [2, cfg.num_splats(), 3], "{what}");
        assert_eq!(s.albedo.shape(), [2, cfg.num_splats(), 3], "{what}");
    }
}

/// The geometry prior's inputs rebuilt by hand from the documented layout.
#[test]
fn imagedream_gets_the_reference_frame_and_image_tokens() {
    let cfg = config(GeometryPrior::ImageDream, AppearancePrior::IdArb);
    let model = LgaaModel::new(&cfg, &ParamStore::random(8)).unwrap();
    let x = inputs(&cfg, 1);
    let f = model
        .features(&x.images, &x.cameras, 300, 2, &x.cond)
        .unwrap();
    let h = cfg.latent_size();
    let z0 = model.clean_latents(&x.images).unwrap();
    let xt = model.noisy_latents(&x.images, 300, 2).unwrap();
    // The reference is the first view's clean latent; its camera is zero.
    let reference = z0.narrow(0, 0, 1).unwrap();
    let (frames, cams) = imagedream_frames(
        &xt.reshape(&[1, V, 4, h, h]).unwrap(),
        &reference,
        &x.cameras,
    )
    .unwrap();
    let tokens = no_grad(|| {
        model
            .geometry_prior
            .image_tokens(&Var::constant(x.cond.image_features.clone().unwrap()))
    })
    .unwrap();
    let ctx = Var::cat(&[&Var::constant(x.cond.context.clone()), &tokens], 1).unwrap();
    let l = ctx.shape()[1];
    let ctx = ctx
        .broadcast_to(&[V + 1, l, cfg.prior.context_dim])
        .unwrap()
        .contiguous()
        .unwrap();
    let ts = Tensor::full(300.0, &[V + 1], DType::F32, &Device::Cpu).unwrap();
    let want = no_grad(|| {
        model.geometry_prior.forward(
            &Var::constant(frames),
            &ts,
            Some(&ctx),
            Some(&Var::constant(cams)),
            V + 1,
        )
    })
    .unwrap();
    assert_eq!(vals(&f.geometry_prior.out), vals(&want.out));
    // An explicit reference latent replaces the first view's; the image features matter.
    let mut other = x.cond.clone();
    other.reference_latent = Some(randn(9, 1.0, &[1, 4, h, h]));
    let g = model
        .features(&x.images, &x.cameras, 300, 2, &other)
        .unwrap();
    assert_ne!(vals(&g.geometry_prior.out), vals(&want.out));
    let mut other = x.cond.clone();
    other.image_features = Some(randn(10, 1.0, &[1, 5, 20]));
    let g = model
        .features(&x.images, &x.cameras, 300, 2, &other)
        .unwrap();
    assert_ne!(vals(&g.geometry_prior.out), vals(&want.out));
    // The decoders see the input views only: one splat per pixel of the 4 views.
    let s = model.decode_splats(&f, 1).unwrap();
    assert_eq!(s.num_splats(), cfg.num_splats());
}

#[test]
fn idarb_gets_noisy_and_clean_latents_per_domain_and_camera_poses() {
    let cfg = config(GeometryPrior::MvDream, AppearancePrior::IdArb);
    let model = LgaaModel::new(&cfg, &ParamStore::random(12)).unwrap();
    let x = inputs(&cfg, 1);
    let f = model
        .features(&x.images, &x.cameras, 600, 4, &x.cond)
        .unwrap();
    let h = cfg.latent_size();
    let z0 = model.clean_latents(&x.images).unwrap();
    let xt = model.noisy_latents(&x.images, 600, 4).unwrap();
    // Batch order (view, domain): image v·3 + d is cat(x_t[v], z_0[v]) with domain d's context.
    let (zv, xv) = (z0.to_vec::<f32>().unwrap(), xt.to_vec::<f32>().unwrap());
    let dctx = x.cond.domain_context.clone().unwrap();
    let dc = dctx.to_vec::<f32>().unwrap();
    let per = 4 * h * h;
    let (mut inp, mut ctx) = (vec![], vec![]);
    let lc = 6 * cfg.appearance.context_dim;
    for v in 0..V {
        for d in 0..3 {
            inp.extend_from_slice(&xv[v * per..(v + 1) * per]);
            inp.extend_from_slice(&zv[v * per..(v + 1) * per]);
            ctx.extend_from_slice(&dc[d * lc..(d + 1) * lc]);
        }
    }
    // CaPE poses of the camera translations (the cameras' last column).
    let cv = x.cameras.to_vec_f64().unwrap();
    let pose: Vec<f32> = cv
        .chunks(16)
        .flat_map(|m| idarb_pose([m[3], m[7], m[11]]).map(|p| p as f32))
        .collect();
    let pose = Tensor::from_vec(pose, &[1, V, 4]).unwrap();
    let run = |pose: Option<&Tensor>| {
        no_grad(|| {
            model.appearance_prior.as_ref().unwrap().forward_with_pose(
                &Var::constant(Tensor::from_vec(inp.clone(), &[V * 3, 8, h, h]).unwrap()),
                &Tensor::full(600.0, &[V * 3], DType::F32, &Device::Cpu).unwrap(),
                Some(&Var::constant(
                    Tensor::from_vec(ctx.clone(), &[V * 3, 6, cfg.appearance.context_dim]).unwrap(),
                )),
                None,
                V,
                pose,
            )
        })
        .unwrap()
    };
    let want = run(Some(&pose));
    let got = f.appearance_prior.as_ref().unwrap();
    assert_eq!(vals(&got.out), vals(&want.out));
    // The poses act (without them the output differs), and given poses replace the derived ones.
    assert_ne!(vals(&got.out), vals(&run(None).out));
    let mut given = x.cond.clone();
    given.poses = Some(pose.affine(1.0, 0.3).unwrap());
    let g = model
        .features(&x.images, &x.cameras, 600, 4, &given)
        .unwrap();
    assert_ne!(
        vals(&g.appearance_prior.as_ref().unwrap().out),
        vals(&want.out)
    );
    // The three domains get different contexts, hence different features.
    let o = vals(&got.out);
    assert_ne!(o[..per], o[per..2 * per]);
}

/// Closed form of the first Switcher with non-zero weights: over the prior outputs at the middle
/// block (the wrapped stream equals them there at init), per input view
/// `g' = g + W_g·stack(a) + b_g` and per domain `a'_d = a_d + (W_a·g + b_a)[d·C .. (d+1)·C]`,
/// ImageDream's reference frame unchanged.
#[test]
fn switcher_aligns_reference_frames_and_stacked_domains() {
    let cfg = config(GeometryPrior::ImageDream, AppearancePrior::IdArb);
    let store = ParamStore::random(13);
    LgaaModel::new(&cfg, &store).unwrap();
    let c = 64; // the middle block's width (32 · 2)
    let (t, f) = (3, V + 1);
    let wg = randn(20, 0.05, &[c, t * c, 1, 1]);
    let bg = randn(21, 0.1, &[c]);
    let wa = randn(22, 0.05, &[t * c, c, 1, 1]);
    let ba = randn(23, 0.1, &[t * c]);
    for (n, v) in [
        ("lgaa.switcher.0.to_geometry.weight", &wg),
        ("lgaa.switcher.0.to_geometry.bias", &bg),
        ("lgaa.switcher.0.to_appearance.weight", &wa),
        ("lgaa.switcher.0.to_appearance.bias", &ba),
    ] {
        store.set_value(n, v.clone()).unwrap();
    }
    let model = LgaaModel::new(&cfg, &store).unwrap();
    let x = inputs(&cfg, 1);
    let feat = model
        .features(&x.images, &x.cameras, 200, 3, &x.cond)
        .unwrap();
    let g = vals(&feat.geometry_prior.middle);
    let a = vals(&feat.appearance_prior.as_ref().unwrap().middle);
    let (gs, as_) = (
        vals(&feat.geometry[0]),
        vals(feat.appearance.as_ref().unwrap().first().unwrap()),
    );
    let hw = {
        let s = feat.geometry_prior.middle.shape();
        s[2] * s[3]
    };
    assert_eq!(g.len(), f * c * hw);
    let (wg, bg, wa, ba) = (
        wg.to_vec::<f32>().unwrap(),
        bg.to_vec::<f32>().unwrap(),
        wa.to_vec::<f32>().unwrap(),
        ba.to_vec::<f32>().unwrap(),
    );
    let mut worst = 0f64;
    for v in 0..V {
        for p in 0..hw {
            // appearance of view v, domain d, channel k at pixel p
            let av = |d: usize, k: usize| a[((v * t + d) * c + k) * hw + p] as f64;
            for o in 0..c {
                let mut want = g[(v * c + o) * hw + p] as f64 + bg[o] as f64;
                for d in 0..t {
                    for k in 0..c {
                        want += wg[o * t * c + d * c + k] as f64 * av(d, k);
                    }
                }
                worst = worst.max((gs[(v * c + o) * hw + p] as f64 - want).abs());
            }
            for d in 0..t {
                for o in 0..c {
                    let row = d * c + o;
                    let mut want = av(d, o) + ba[row] as f64;
                    for k in 0..c {
                        want += wa[row * c + k] as f64 * g[(v * c + k) * hw + p] as f64;
                    }
                    worst = worst.max((as_[((v * t + d) * c + o) * hw + p] as f64 - want).abs());
                }
            }
        }
    }
    assert!(worst < 1e-4, "switcher exchange off by {worst}");
    // The reference frame (the last of the object) passes unchanged.
    let r = V * c * hw..f * c * hw;
    assert_eq!(gs[r.clone()], g[r]);
}

#[test]
fn gradients_reach_every_trainable_parameter_and_no_frozen_one_for_every_pair() {
    for cfg in combos() {
        let what = name(&cfg);
        let store = ParamStore::random(7);
        let model = LgaaModel::new(&cfg, &store).unwrap();
        let x = inputs(&cfg, 1);
        let s = model
            .forward(&x.images, &x.cameras, 300, 9, &x.cond)
            .unwrap();
        let mut loss: Option<Var> = None;
        for (i, (_, v)) in s.fields().into_iter().enumerate() {
            let w = Var::constant(randn(100 + i as u64, 1.0, v.shape()));
            let term = v.mul(&w).unwrap().sum_all().unwrap();
            loss = Some(match loss {
                Some(l) => l.add(&term).unwrap(),
                None => term,
            });
        }
        let g = loss.unwrap().backward().unwrap();
        let trainable = model.trainable();
        // 2 wrappers × (1 + 2·6) zero convs, 7 switchers × 2, 2 decoders × 3 layers; weight and bias.
        assert_eq!(trainable.len(), 2 * (2 * 13 + 7 * 2 + 2 * 3), "{what}");
        for (n, v) in &trainable {
            let gv = g
                .get(v)
                .unwrap_or_else(|| panic!("{what}: no gradient for {n}"))
                .to_vec::<f32>()
                .unwrap();
            assert!(
                gv.iter().all(|x| x.is_finite()) && gv.iter().any(|x| *x != 0.0),
                "{what}: {n}: zero or non-finite gradient"
            );
        }
        assert_eq!(
            g.len(),
            trainable.len(),
            "{what}: a frozen weight has a gradient"
        );
    }
}

/// One object of a batch's conditioning (the shared domain contexts kept).
fn object_cond(c: &Conditioning, j: usize) -> Conditioning {
    let one = |t: &Tensor| t.narrow(0, j, 1).unwrap().contiguous().unwrap();
    let mut o = Conditioning::text(&one(&c.context));
    o.image_features = c.image_features.as_ref().map(one);
    o.domain_context = c.domain_context.clone();
    o
}

#[test]
fn a_batch_with_its_own_timesteps_and_seeds_gives_each_object_its_splats_alone() {
    for cfg in combos() {
        let what = name(&cfg);
        let store = ParamStore::random(7);
        LgaaModel::new(&cfg, &store).unwrap();
        // Non-zero zero convs and Switchers, so that every adapter path carries the object.
        for (i, (n, v)) in store.trainable().unwrap().into_iter().enumerate() {
            store
                .set_value(&n, randn(300 + i as u64, 0.02, v.shape()))
                .unwrap();
        }
        let model = LgaaModel::new(&cfg, &store).unwrap();
        let x = inputs(&cfg, 2);
        let (ts, seeds) = ([150, 700], [9, 4]);
        let batch =
            no_grad(|| model.forward_batch(&x.images, &x.cameras, &ts, &seeds, &x.cond)).unwrap();
        for j in 0..2 {
            let alone = no_grad(|| {
                model.forward(
                    &x.images.narrow(0, j, 1).unwrap().contiguous().unwrap(),
                    &x.cameras.narrow(0, j, 1).unwrap().contiguous().unwrap(),
                    ts[j],
                    seeds[j],
                    object_cond(&x.cond, j),
                )
            })
            .unwrap();
            for ((field, b), (_, a)) in batch.fields().into_iter().zip(alone.fields()) {
                let bj = b.value().narrow(0, j, 1).unwrap();
                // Relative L2: batching changes only the kernels' summation order (the
                // positions are small sums of near-cancelling terms, so elementwise errors grow).
                let e = compare_norm(&format!("{what}: object {j} {field}"), &bj, a.value(), 1e-5);
                assert!(e.is_none(), "{}", e.unwrap_or_default());
            }
        }
        // One timestep and seed for the whole batch is not what each object gets alone.
        let shared =
            no_grad(|| model.forward_batch(&x.images, &x.cameras, &[150, 150], &[9, 9], &x.cond))
                .unwrap();
        assert_ne!(
            vals(&shared.positions)[vals(&shared.positions).len() / 2..],
            vals(&batch.positions)[vals(&batch.positions).len() / 2..],
            "{what}: the second object's timestep and seed are ignored"
        );
        // A count that does not match the batch is an error naming both.
        let err = model
            .forward_batch(&x.images, &x.cameras, &[150], &[9, 4], &x.cond)
            .unwrap_err()
            .to_string();
        assert!(err.contains("1 timesteps and 2 noise seeds"), "{err}");
    }
}

#[test]
fn parameter_names_keep_the_prefix_scheme() {
    let store = ParamStore::random(1);
    LgaaModel::new(
        &config(GeometryPrior::ImageDream, AppearancePrior::IdArb),
        &store,
    )
    .unwrap();
    let names: Vec<String> = store
        .params()
        .unwrap()
        .into_iter()
        .map(|p| p.name)
        .collect();
    let has = |n: &str| names.iter().any(|x| x == n);
    assert!(has(&format!("{GEOMETRY_PRIOR_PREFIX}.image_embed.latents")));
    assert!(has(&format!(
        "{GEOMETRY_PRIOR_PREFIX}.middle_block.1.transformer_blocks.0.attn2.to_k_ip.weight"
    )));
    assert!(has(&format!(
        "{APPEARANCE_PRIOR_PREFIX}.middle_block.1.transformer_blocks.0.attn_mv.to_q.weight"
    )));
    assert!(!has(&format!(
        "{APPEARANCE_PRIOR_PREFIX}.camera_embed.0.weight"
    )));
    // IDArb reads 8 channels; the Switcher and the appearance decoder read 3 stacked domains.
    let shape = |n: &str| store.get(n).unwrap().shape().to_vec();
    assert_eq!(
        shape(&format!(
            "{APPEARANCE_PRIOR_PREFIX}.input_blocks.0.0.weight"
        ))[1],
        8
    );
    assert_eq!(shape("lgaa.switcher.0.to_geometry.weight"), [64, 192, 1, 1]);
    assert_eq!(
        shape("lgaa.switcher.0.to_appearance.weight"),
        [192, 64, 1, 1]
    );
    assert_eq!(shape("lgaa.decoder_appearance.proj.weight")[1], 3 * 32);
}

#[test]
fn bad_prior_combinations_and_missing_conditions_are_errors() {
    let err = |cfg: LgaaConfig| {
        LgaaModel::new(&cfg, &ParamStore::random(1))
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    let base = config(GeometryPrior::MvDream, AppearancePrior::IdArb);
    let e = err(LgaaConfig {
        geometry_kind: GeometryPrior::ImageDream,
        ..base.clone()
    });
    assert!(
        e.contains("imagedream") && e.contains("image prompt"),
        "{e}"
    );
    let e = err(LgaaConfig {
        prior: UNetConfig::imagedream_tiny(),
        ..base.clone()
    });
    assert!(e.contains("mvdream") && e.contains("image prompt"), "{e}");
    let e = err(LgaaConfig {
        appearance: UNetConfig::tiny(),
        ..base.clone()
    });
    assert!(e.contains("idarb") && e.contains("8 input channels"), "{e}");
    let e = err(LgaaConfig {
        appearance_kind: AppearancePrior::MvDream,
        ..base.clone()
    });
    assert!(e.contains("mvdream") && e.contains("domains"), "{e}");
    let e = err(LgaaConfig {
        prior: UNetConfig::idarb_tiny(),
        ..base.clone()
    });
    assert!(e.contains("geometry prior"), "{e}");
    let e = err(LgaaConfig {
        appearance: UNetConfig {
            channel_mult: vec![1, 2, 2],
            ..UNetConfig::idarb_tiny()
        },
        ..base.clone()
    });
    assert!(e.contains("same decoder blocks"), "{e}");
    for bad in ["MVDream", "dreamview", ""] {
        let e = GeometryPrior::parse("model.geometry_prior", bad)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model.geometry_prior") && e.contains("imagedream"),
            "{e}"
        );
        let e = AppearancePrior::parse("model.appearance_kind", bad)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model.appearance_kind") && e.contains("idarb"),
            "{e}"
        );
    }

    // Missing conditions.
    let image = config(GeometryPrior::ImageDream, AppearancePrior::IdArb);
    let model = LgaaModel::new(&image, &ParamStore::random(2)).unwrap();
    let x = inputs(&image, 1);
    let e = model
        .forward(&x.images, &x.cameras, 100, 1, &x.cond.context)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("image_features"), "{e}");
    let xt = model.noisy_latents(&x.images, 100, 1).unwrap();
    let mut no_clean = x.cond.clone();
    no_clean.reference_latent = Some(randn(3, 1.0, &[1, 4, 8, 8]));
    let e = model
        .forward_from_latent(&xt, &x.cameras, 100, &no_clean)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("clean_latents"), "{e}");
    let mut bad_dom = x.cond.clone();
    bad_dom.domain_context = Some(randn(3, 1.0, &[2, 6, 24]));
    let e = model
        .forward(&x.images, &x.cameras, 100, 1, &bad_dom)
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("domain context") && e.contains("[3, L, 24]"),
        "{e}"
    );
}

#[test]
fn paper_image_config_builds_in_meta_mode() {
    let store = ParamStore::meta();
    let model = LgaaModel::new(&LgaaConfig::paper_image(), &store).unwrap();
    assert!(model.geometry_prior.image_embed.is_some());
    let count = |prefix: &str| {
        store
            .params()
            .unwrap()
            .iter()
            .filter(|p| p.name.starts_with(prefix))
            .map(|p| p.shape.iter().product::<usize>())
            .sum::<usize>()
    };
    // ImageDream = MVDream's UNet + the Resampler and to_k_ip/to_v_ip (both larger than 0).
    let mvdream = 865_910_724 + 1_661_440;
    assert!(count(&format!("{GEOMETRY_PRIOR_PREFIX}.")) > mvdream);
    assert!(count(&format!("{APPEARANCE_PRIOR_PREFIX}.")) > 0);
}

/// Loads the fixture tensors of `name`: (weights, io) split by the `input/`, `output/`, `grad/`
/// prefixes.
fn fixture(
    name: &str,
) -> (
    std::collections::BTreeMap<String, Tensor>,
    std::collections::BTreeMap<String, Tensor>,
) {
    let st = lgaa_tensor::safetensors::load(common::fixtures_dir().join(name)).unwrap();
    let (mut w, mut io) = (
        std::collections::BTreeMap::new(),
        std::collections::BTreeMap::new(),
    );
    for (k, v) in st.tensors {
        if k.contains('/') {
            io.insert(k, v);
        } else {
            w.insert(k, v);
        }
    }
    (w, io)
}

/// Forward and gradient parity of ImageDream + IDArb with non-zero zero convs and switchers
/// against tests/reference/lgaa_priors_reference.py (plain PyTorch, float64, the priors' weights of
/// models_imagedream / models_idarb): the final geometry view frames and stacked appearance
/// features, and the gradients of `Σ g·up_g + Σ a·up_a` w.r.t. zero convs and switchers of both
/// branches. Tolerance: worst `|ours − ref| / (|ref| + 0.01·max|ref|)` ≤ 2e-4 forward (observed
/// 4.5e-5), 5e-4 gradients (observed 9.2e-5); f32 compute.
#[test]
fn imagedream_idarb_streams_and_gradients_match_torch() {
    let (mut weights, _) = fixture("models_imagedream.safetensors");
    let (idarb, _) = fixture("models_idarb.safetensors");
    for (k, v) in idarb {
        weights.insert(format!("appearance_prior.{k}"), v);
    }
    let (adapter, io) = fixture("lgaa_priors.safetensors");
    weights.extend(adapter);
    let cfg = config(GeometryPrior::ImageDream, AppearancePrior::IdArb);
    let store = ParamStore::from_tensors(weights, "fixtures")
        .with_init_seed(3)
        .unwrap();
    let model = LgaaModel::new(&cfg, &store).unwrap();
    let cond = Conditioning {
        image_features: Some(io["input/image_features"].clone()),
        reference_latent: None,
        clean_latents: Some(io["input/clean"].clone()),
        domain_context: Some(io["input/domain_context"].clone()),
        poses: Some(io["input/poses"].clone()),
        ..Conditioning::text(&io["input/context"])
    };
    let f = model
        .features_from_latent(&io["input/x_t"], &io["input/cameras"], 300, &cond)
        .unwrap();
    let g = model.view_frames(f.geometry.last().unwrap(), 1).unwrap();
    let a = model
        .stack_domains(f.appearance.as_ref().unwrap().last().unwrap())
        .unwrap();
    let mut fails: Vec<String> = [
        compare("geometry", g.value(), &io["output/geometry"], 2e-4),
        compare("appearance", a.value(), &io["output/appearance"], 2e-4),
    ]
    .into_iter()
    .flatten()
    .collect();
    let up = |k: &str| Var::constant(io[k].to_dtype(DType::F32).unwrap());
    let loss = g
        .mul(&up("input/up_geometry"))
        .unwrap()
        .sum_all()
        .unwrap()
        .add(
            &a.mul(&up("input/up_appearance"))
                .unwrap()
                .sum_all()
                .unwrap(),
        )
        .unwrap();
    let grads = loss.backward().unwrap();
    let mut checked = 0;
    for (k, want) in io.iter().filter(|(k, _)| k.starts_with("grad/")) {
        let name = &k["grad/".len()..];
        let got = grads.get(&store.get(name).unwrap()).unwrap();
        fails.extend(compare(name, got, want, 5e-4));
        checked += 1;
    }
    assert_eq!(checked, 8);
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}
