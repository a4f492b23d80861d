//! The paper's ablations of LGAA as config switches: "w/o Decoder" (PixelShuffle stages instead of
//! the tamed VAE decoder) and "w/o Wrapper" (trainable clones of the prior's decoder blocks instead
//! of zero convs around the frozen ones). Each builds (tiny, and paper size in meta mode), runs,
//! keeps the invariants that hold for it, and its gradients match central finite differences in
//! f64 (relative error ≤ 1e-5 per checked element).

use lgaa_autodiff::Var;
use lgaa_models::layers::pixel_shuffle;
use lgaa_models::lgaa::{Conditioning, GEOMETRY_PRIOR_PREFIX, SPLAT_CHANNELS};
use lgaa_models::{DecoderMode, LgaaConfig, LgaaModel, ParamStore, Splats, WrapperMode};
use lgaa_tensor::{DType, Device, Tensor};

/// 16² views (8² latents), f64 compute.
fn tiny(wrapper: WrapperMode, decoder: DecoderMode) -> LgaaConfig {
    LgaaConfig {
        image_size: 16,
        wrapper,
        decoder,
        ..LgaaConfig::tiny()
    }
}

struct Inputs {
    images: Tensor,
    cameras: Tensor,
    context: Tensor,
}

fn inputs(cfg: &LgaaConfig, dtype: DType) -> Inputs {
    let (v, s, cpu) = (cfg.num_views, cfg.image_size, Device::Cpu);
    Inputs {
        images: Tensor::rand(1, 0.0, 1.0, &[1, v, 3, s, s], dtype, &cpu).unwrap(),
        cameras: Tensor::randn(2, 0.0, 0.5, &[1, v, 16], dtype, &cpu).unwrap(),
        context: Tensor::randn(3, 0.0, 1.0, &[1, 7, cfg.prior.context_dim], dtype, &cpu).unwrap(),
    }
}

fn forward(model: &LgaaModel, x: &Inputs) -> Splats {
    model
        .forward(&x.images, &x.cameras, 400, 5, &x.context)
        .unwrap()
}

/// `Σ_fields Σ field · w_field` with fixed random weights.
fn loss(s: &Splats) -> Var {
    let mut total: Option<Var> = None;
    for (i, (_, v)) in s.fields().into_iter().enumerate() {
        let w = Tensor::randn(50 + i as u64, 0.0, 1.0, v.shape(), DType::F64, &Device::Cpu);
        let term = v
            .mul(&Var::constant(w.unwrap()))
            .unwrap()
            .sum_all()
            .unwrap();
        total = Some(match total {
            Some(t) => t.add(&term).unwrap(),
            None => term,
        });
    }
    total.unwrap() // invariant: eight fields
}

fn f64_store(seed: u64) -> ParamStore {
    ParamStore::random(seed)
        .with_dtype(DType::F64, Device::Cpu)
        .unwrap()
}

/// Backward against central differences at a few elements of each named parameter.
fn gradient_check(cfg: &LgaaConfig, names: &[&str]) {
    let store = f64_store(11);
    let x = inputs(cfg, DType::F64);
    let model = LgaaModel::new(cfg, &store).unwrap();
    let g = loss(&forward(&model, &x)).backward().unwrap();
    let eps = 1e-6;
    let mut fails = vec![];
    for name in names {
        let var = store.get(name).unwrap();
        let analytic = g
            .get(&var)
            .unwrap_or_else(|| panic!("no gradient for {name}"))
            .to_vec_f64()
            .unwrap();
        let base = var.value().to_vec_f64().unwrap();
        let shape = var.shape().to_vec();
        let n = base.len();
        for &i in &[0, n / 3, n - 1] {
            let at = |d: f64| {
                let mut v = base.clone();
                v[i] += d;
                store
                    .set_value(name, Tensor::from_vec(v, &shape).unwrap())
                    .unwrap();
                let m = LgaaModel::new(cfg, &store).unwrap();
                loss(&forward(&m, &x)).value().to_scalar_f64().unwrap()
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            store
                .set_value(name, Tensor::from_vec(base.clone(), &shape).unwrap())
                .unwrap();
            let err = (analytic[i] - fd).abs()
                / (fd.abs() + 1e-3 * analytic.iter().fold(0.0f64, |m, a| m.max(a.abs())) + 1e-12);
            if !(err <= 1e-5) {
                fails.push(format!(
                    "{name}[{i}]: backward {} vs finite difference {fd} (error {err:.2e})",
                    analytic[i]
                ));
            }
        }
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

#[test]
fn pixel_shuffle_follows_torch_layout_and_routes_gradients() {
    let (n, c, r, h, w) = (2, 3, 2, 3, 2);
    let vals: Vec<f64> = (0..n * c * r * r * h * w).map(|i| i as f64).collect();
    let x = Tensor::from_vec(vals.clone(), &[n, c * r * r, h, w]).unwrap();
    let y = pixel_shuffle(&Var::constant(x.clone()), r).unwrap();
    assert_eq!(y.shape(), [n, c, h * r, w * r]);
    let yv = y.value().to_vec_f64().unwrap();
    // torch: out[n, c, h·r + i, w·r + j] = in[n, c·r² + i·r + j, h, w]
    for b in 0..n {
        for ch in 0..c {
            for (yy, xx) in (0..h * r).flat_map(|a| (0..w * r).map(move |b| (a, b))) {
                let (hh, i, ww, j) = (yy / r, yy % r, xx / r, xx % r);
                let src = ((b * c * r * r + ch * r * r + i * r + j) * h + hh) * w + ww;
                let dst = ((b * c + ch) * h * r + yy) * w * r + xx;
                assert_eq!(yv[dst], vals[src], "out[{b}, {ch}, {yy}, {xx}]");
            }
        }
    }
    let small = x.scale(0.01).unwrap();
    let rep = lgaa_autodiff::gradcheck(|v| pixel_shuffle(&v[0], r), &[small], 1e-6).unwrap();
    assert!(rep.worst_error < 1e-8, "{rep}");
    assert!(
        pixel_shuffle(&y, 2).is_err(),
        "3 channels are not a multiple of 4"
    );
}

#[test]
fn without_decoder_pixel_shuffle_stages_replace_the_vae_decoder() {
    let cfg = tiny(WrapperMode::ZeroConv, DecoderMode::PixelShuffle);
    let store = ParamStore::random(4);
    let model = LgaaModel::new(&cfg, &store).unwrap();
    let x = inputs(&cfg, DType::F32);
    let s = forward(&model, &x);
    for (name, v) in s.fields() {
        assert_eq!(v.shape()[..2], [1, cfg.num_splats()], "{name}");
        assert!(
            v.value()
                .to_vec::<f32>()
                .unwrap()
                .iter()
                .all(|x| x.is_finite()),
            "{name}"
        );
    }
    let params = store.params().unwrap();
    assert!(
        params
            .iter()
            .all(|p| !p.name.starts_with("first_stage_model.decoder.")
                && !p.name.starts_with("first_stage_model.post_quant_conv")),
        "the ablation declares no VAE decoder"
    );
    // tiny VAE: f = 2 → one stage.
    let names: Vec<String> = model.trainable().into_iter().map(|(n, _)| n).collect();
    for want in [
        "lgaa.decoder_geometry.stages.0.weight",
        "lgaa.decoder_geometry.head.weight",
        "lgaa.decoder_appearance.stages.0.weight",
    ] {
        assert!(names.iter().any(|n| n == want), "{want} not trainable");
    }
    assert!(!names.iter().any(|n| n.contains("stages.1")));
    // Paper size (f = 8): three PixelShuffle stages, built shape-only.
    let meta = ParamStore::meta();
    let paper = LgaaModel::new(
        &LgaaConfig {
            decoder: DecoderMode::PixelShuffle,
            ..LgaaConfig::paper()
        },
        &meta,
    )
    .unwrap();
    match &paper.geometry_decoder {
        lgaa_models::SplatDecoder::PixelShuffle(d) => {
            assert_eq!(d.stages.len(), 3);
            assert_eq!(d.stages[0].weight.shape(), [4 * 160, 320, 3, 3]);
            assert_eq!(d.head.weight.shape()[..2], [13, 40]);
        }
        other => panic!("expected PixelShuffle, got {other:?}"),
    }
    let solo = LgaaModel::new(
        &LgaaConfig {
            appearance_prior: false,
            switcher: false,
            ..cfg.clone()
        },
        &ParamStore::random(4),
    )
    .unwrap();
    assert_eq!(
        solo.geometry_decoder.head().weight.shape()[0],
        SPLAT_CHANNELS
    );
}

#[test]
fn without_wrapper_cloned_trainable_blocks_start_as_the_prior() {
    let cfg = tiny(WrapperMode::Cloned, DecoderMode::Gaussian);
    let store = ParamStore::random(6);
    let model = LgaaModel::new(&cfg, &store).unwrap();
    let x = inputs(&cfg, DType::F32);
    let f = model
        .features(&x.images, &x.cameras, 400, 5, &x.context)
        .unwrap();
    // At initialisation the cloned stream is the prior's decoder, exactly (the Switcher's zero
    // convs add zeros).
    let p = &f.geometry_prior;
    let prior: Vec<&Var> = std::iter::once(&p.middle).chain(&p.outputs).collect();
    assert_eq!(f.geometry.len(), prior.len());
    for (k, (a, b)) in f.geometry.iter().zip(prior).enumerate() {
        assert_eq!(
            a.value().to_vec::<f32>().unwrap(),
            b.value().to_vec::<f32>().unwrap(),
            "block {k}"
        );
    }
    let names: Vec<String> = model.trainable().into_iter().map(|(n, _)| n).collect();
    assert!(!names.iter().any(|n| n.contains("zc_")), "no zero convs");
    // Same names as the prior's blocks, under the adapter, with the prior's values.
    let clone = "lgaa.wrapper_geometry.output_blocks.5.0.in_layers.2.weight";
    assert!(names.iter().any(|n| n == clone));
    assert_eq!(
        store.get(clone).unwrap().value().to_vec::<f32>().unwrap(),
        store
            .get(&format!(
                "{GEOMETRY_PRIOR_PREFIX}.output_blocks.5.0.in_layers.2.weight"
            ))
            .unwrap()
            .value()
            .to_vec::<f32>()
            .unwrap()
    );
    assert!(store.get(clone).unwrap().is_param());
    // Gradients reach every clone (f64, as the loss weights), never the frozen prior. The IDArb
    // branch gets a two-token context per domain: with the default (one zero token) its
    // cross-attention keys and values are zero, and the attention's and its norm's gradients are
    // exactly zero, which would hide a cut path there.
    let s64 = f64_store(6);
    let m64 = LgaaModel::new(&cfg, &s64).unwrap();
    let x64 = inputs(&cfg, DType::F64);
    let cond = Conditioning {
        domain_context: Some(
            Tensor::randn(
                7,
                0.0,
                1.0,
                &[cfg.appearance_domains(), 2, cfg.appearance.context_dim],
                DType::F64,
                &Device::Cpu,
            )
            .unwrap(),
        ),
        ..Conditioning::text(&x64.context)
    };
    let g = loss(
        &m64.forward(&x64.images, &x64.cameras, 400, 5, &cond)
            .unwrap(),
    )
    .backward()
    .unwrap();
    for (name, v) in m64.trainable() {
        let gv = g
            .get(&v)
            .unwrap_or_else(|| panic!("no gradient for {name}"))
            .to_vec_f64()
            .unwrap();
        assert!(
            gv.iter().all(|x| x.is_finite()),
            "{name}: non-finite gradient"
        );
        // Reaching a clone means moving it: an all-zero gradient is a path that is cut.
        assert!(
            gv.iter().any(|x| *x != 0.0),
            "{name}: the gradient is all zeros"
        );
    }
    assert_eq!(
        g.len(),
        m64.trainable().len(),
        "a frozen weight got a gradient"
    );
}

#[test]
fn without_decoder_gradients_match_finite_differences() {
    gradient_check(
        &tiny(WrapperMode::ZeroConv, DecoderMode::PixelShuffle),
        &[
            "lgaa.decoder_geometry.stages.0.weight",
            "lgaa.decoder_appearance.head.bias",
        ],
    );
}

#[test]
fn without_wrapper_gradients_match_finite_differences() {
    gradient_check(
        &tiny(WrapperMode::Cloned, DecoderMode::Gaussian),
        &[
            "lgaa.wrapper_geometry.output_blocks.5.0.in_layers.2.weight",
            "lgaa.wrapper_appearance.middle_block.1.proj_in.weight",
        ],
    );
}
