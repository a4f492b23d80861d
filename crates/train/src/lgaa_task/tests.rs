use super::*;
use lgaa_models::lgaa::APPEARANCE_PRIOR_PREFIX;
use lgaa_models::{Selection, UNet};

fn tiny(sets: &[&str]) -> TrainConfig {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/tiny.toml");
    let text = std::fs::read_to_string(path).unwrap();
    // Random priors (the shipped set is found from the repository root only), no captions.
    let sets: Vec<String> = [
        "model.prior_checkpoint=\"random\"",
        "model.text_encoder=\"none\"",
        "data.captions=\"\"",
    ]
    .iter()
    .chain(sets)
    .map(|s| s.to_string())
    .collect();
    crate::config::from_toml::<TrainConfig>(&text, path, &sets)
        .unwrap()
        .0
}

fn set(key: &str, path: &Path) -> String {
    format!("{key}=\"{}\"", path.display())
}

/// A step on a batch of two is the mean of the two samples' own steps (each with its
/// timestep and noise): the loss, every logged part and every gradient. Run for the tiny
/// MVDream pair and for ImageDream + IDArb (the per-object reference images and CaPE poses).
#[test]
fn a_batch_of_two_is_the_mean_of_its_samples() {
    use crate::run::Task;
    let root = std::env::temp_dir().join(format!("lgaa-batch-{}", std::process::id()));
    let data = set("data.root", &root);
    for pair in [
        &[][..],
        &[
            "model.geometry_prior=\"imagedream\"",
            "model.appearance_kind=\"idarb\"",
            "model.image_encoder=\"none\"",
        ][..],
    ] {
        let mut sets = vec![data.as_str(), "data.synth_objects=4", "data.workers=1"];
        sets.extend_from_slice(pair);
        let task = |batch: &str| {
            let mut s = sets.clone();
            s.push(batch);
            let cfg = tiny(&s);
            LgaaTask::new(cfg.clone(), open_dataset(&cfg).unwrap(), &mut |_| {}).unwrap()
        };
        let (mut one, mut two) = (task("data.batch_size=1"), task("data.batch_size=2"));
        assert_eq!(
            (one.epoch_len(), two.epoch_len()),
            (3, 1),
            "3 training objects"
        );
        let run = |t: &mut LgaaTask, index: u64| {
            let (l, parts) = t.loss(0, index, 5).unwrap();
            let g = l.backward().unwrap();
            let grads: Vec<Tensor> = t
                .params()
                .iter()
                .map(|(n, v)| {
                    g.get(v)
                        .unwrap_or_else(|| panic!("no gradient for {n}"))
                        .clone()
                })
                .collect();
            let mut values = vec![l.value().to_scalar_f64().unwrap()];
            values.extend(parts.iter().map(|(_, p)| p.to_scalar_f64().unwrap()));
            (values, grads)
        };
        let ((a, ga), (b, gb)) = (run(&mut one, 0), run(&mut one, 1));
        let (m, gm) = run(&mut two, 0);
        for (i, v) in m.iter().enumerate() {
            let want = (a[i] + b[i]) / 2.0;
            assert!(
                (v - want).abs() <= 1e-5 * want.abs().max(1e-3),
                "{pair:?} value {i}: batch {v} vs mean of the samples {want} ({} and {})",
                a[i],
                b[i]
            );
        }
        assert_ne!(a[0], b[0], "the two samples give the same loss");
        for (((n, _), g), (g0, g1)) in one.params().iter().zip(&gm).zip(ga.iter().zip(&gb)) {
            let want = g0.add(g1).unwrap().affine(0.5, 0.0).unwrap();
            let (x, y) = (g.to_vec_f64().unwrap(), want.to_vec_f64().unwrap());
            let num: f64 = x
                .iter()
                .zip(&y)
                .map(|(p, q)| (p - q).powi(2))
                .sum::<f64>()
                .sqrt();
            let den: f64 = y.iter().map(|q| q * q).sum::<f64>().sqrt();
            // f32 sums in another order (measured: at most 1.7e-4, on biases whose
            // gradients are sums of near-cancelling pixels).
            assert!(
                num <= 1e-3 * den + 1e-12,
                "{pair:?} {n}: relative gradient error {}",
                num / den
            );
        }
    }
    // Batches need as many training objects.
    for bad in ["data.batch_size=0", "data.batch_size=4"] {
        let cfg = tiny(&[data.as_str(), "data.synth_objects=4", bad]);
        let err = LgaaTask::new(cfg.clone(), open_dataset(&cfg).unwrap(), &mut |_| {})
            .err()
            .expect("accepted")
            .to_string();
        assert!(
            err.contains("data.batch_size") && err.contains("expected 1 to 3"),
            "{err}"
        );
    }
    std::fs::remove_dir_all(&root).ok();
}

/// `model.appearance_checkpoint` (IDArb's UNet in diffusers naming) loads over the prior
/// checkpoint into the appearance prior, with the frozen weights held in `model.prior_dtype`;
/// what does not fit is one error naming the file and the key.
#[test]
fn appearance_checkpoint_loads_over_the_priors_in_diffusers_naming() {
    let dir = std::env::temp_dir().join(format!("lgaa-appearance-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let base = tiny(&["model.text_encoder=\"none\""]);
    let mcfg = model_config(&base).unwrap();
    // The priors (seed 3) and, separately, an appearance UNet (seed 4) renamed to diffusers.
    let priors = ParamStore::random(3);
    LgaaModel::new(&mcfg, &priors).unwrap();
    let prior_file = dir.join("priors.safetensors");
    priors.save(&prior_file, Selection::Frozen).unwrap();
    let app = ParamStore::random(4);
    UNet::new(&mcfg.appearance, &app.root().frozen()).unwrap();
    let r = mcfg.appearance.num_res_blocks;
    let diffusers: Vec<(String, Tensor)> = app
        .params()
        .unwrap()
        .iter()
        .map(|p| {
            let name =
                lgaa_models::names::ldm_to_diffusers(&p.name, r).unwrap_or_else(|_| p.name.clone());
            (name, app.get(&p.name).unwrap().value().clone())
        })
        .collect();
    assert!(diffusers.iter().any(|(n, _)| n.starts_with("down_blocks.")));
    let save = |path: &Path, skip: Option<&str>, extra: bool| {
        let mut v: Vec<(&str, &Tensor)> = diffusers
            .iter()
            .filter(|(n, _)| Some(n.as_str()) != skip)
            .map(|(n, t)| (n.as_str(), t))
            .collect();
        let z = Tensor::zeros(&[2], DType::F32, &Device::Cpu).unwrap();
        if extra {
            v.push(("down_blocks.9.extra.weight", &z));
        }
        lgaa_tensor::safetensors::save(path, &v, &BTreeMap::new()).unwrap();
    };
    let app_file = dir.join("idarb-unet.safetensors");
    save(&app_file, None, false);

    let cfg = tiny(&[
        "model.text_encoder=\"none\"",
        "model.prior_dtype=\"bf16\"",
        &set("model.prior_checkpoint", &prior_file),
        &set("model.appearance_checkpoint", &app_file),
    ]);
    let store = prior_store(&cfg, &mut |_| {}).unwrap();
    LgaaModel::new(&mcfg, &store).unwrap();
    check_prior_store(&cfg, &store).unwrap();
    let bf16 = |t: &Tensor| t.to_dtype(DType::BF16).unwrap().to_vec::<f32>().unwrap();
    let (mut from_app, mut from_priors) = (0, 0);
    for p in store.params().unwrap().iter().filter(|p| !p.trainable) {
        let got = store.get(&p.name).unwrap().value().clone();
        let (want, n) = match p.name.strip_prefix(&format!("{APPEARANCE_PRIOR_PREFIX}.")) {
            Some(rest) => (app.get(rest).unwrap().value().clone(), &mut from_app),
            None => (
                priors.get(&p.name).unwrap().value().clone(),
                &mut from_priors,
            ),
        };
        *n += 1;
        if got.dtype() == DType::BF16 {
            assert_eq!(got.to_vec::<f32>().unwrap(), bf16(&want), "{}", p.name);
        } else {
            assert_eq!(got.dtype(), DType::F32, "{}", p.name);
            assert_eq!(
                got.to_vec::<f32>().unwrap(),
                want.to_vec::<f32>().unwrap(),
                "{}",
                p.name
            );
        }
    }
    assert_eq!(from_app, app.params().unwrap().len());
    assert!(from_priors > 0);

    // A key missing from, or one too many in, the appearance file: named with the file.
    let fails = |path: &Path, needle: &str| {
        let cfg = tiny(&[
            "model.text_encoder=\"none\"",
            &set("model.prior_checkpoint", &prior_file),
            &set("model.appearance_checkpoint", path),
        ]);
        let store = prior_store(&cfg, &mut |_| {}).unwrap();
        LgaaModel::new(&mcfg, &store).unwrap();
        let e = check_prior_store(&cfg, &store).unwrap_err().to_string();
        assert!(e.contains(needle) && e.contains("idarb"), "{e}");
    };
    let dropped = "conv_in.weight";
    assert!(diffusers.iter().any(|(n, _)| n == dropped));
    let cut = dir.join("idarb-cut.safetensors");
    save(&cut, Some(dropped), false);
    fails(&cut, "missing keys");
    let extra = dir.join("idarb-extra.safetensors");
    save(&extra, None, true);
    fails(&extra, "down_blocks.9.extra.weight");

    let err = |cfg: TrainConfig| match prior_store(&cfg, &mut |_| {}) {
        Ok(_) => panic!("accepted"),
        Err(e) => e.to_string(),
    };
    let e = err(tiny(&[&set("model.appearance_checkpoint", &app_file)]));
    assert!(e.contains("needs model.prior_checkpoint"), "{e}");
    let e = err(tiny(&["model.prior_dtype=\"f8\""]));
    assert!(e.contains("model.prior_dtype = `f8`"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
