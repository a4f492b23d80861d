//! The OpenCLIP towers against open_clip (tests/reference/clip_reference.py):
//! - a tiny CLIP built by open_clip with seeded random weights: text penultimate / last / pooled
//!   and image pooled / tokens / penultimate tokens, against float64 references;
//! - the full-size ViT-H/14 text tower with hashed weights: SD-2.x's penultimate features;
//! - the full-size model declares exactly open_clip's ViT-H-14 state_dict keys and shapes (built
//!   in the shape-only meta mode), and the text tower the ldm `cond_stage_model.model.` keys;
//! - open_clip's preprocessing (PIL bicubic resize, centre crop, normalise) to the last bit.
//!
//! Tolerance: worst element `|ours − ref| / (|ref| + 0.01·max|ref|)` ≤ 2e-4 (f32 compute against
//! float64 references).

mod common;

use common::compare;
use lgaa_autodiff::Var;
use lgaa_clip::preprocess::{preprocess_rgb8, resize_bicubic};
use lgaa_clip::{Clip, ClipConfig, TextTransformer, LDM_PREFIX};
use lgaa_models::{ParamStore, Unused};
use lgaa_tensor::rng::mix64;
use lgaa_tensor::{safetensors, Tensor};
use rayon::prelude::*;
use serde_json::Value;
use std::collections::BTreeMap;

const TOL: f64 = 2e-4;

type Io = BTreeMap<String, Tensor>;

fn split(name: &str) -> (Io, Io, Value) {
    let st = safetensors::load(common::fixtures_dir().join(name)).unwrap();
    let (mut w, mut io) = (BTreeMap::new(), BTreeMap::new());
    for (k, v) in st.tensors {
        if k.starts_with("input/") || k.starts_with("output/") {
            io.insert(k, v);
        } else {
            w.insert(k, v);
        }
    }
    (w, io, serde_json::from_str(&st.metadata["case"]).unwrap())
}

fn check_tiny_config(meta: &Value) {
    let c = ClipConfig::tiny();
    let t = &meta["config"]["text_cfg"];
    let v = &meta["config"]["vision_cfg"];
    assert_eq!(t["context_length"], c.text.context_length);
    assert_eq!(t["vocab_size"], c.text.vocab_size);
    assert_eq!(t["width"], c.text.width);
    assert_eq!(t["heads"], c.text.heads);
    assert_eq!(t["layers"], c.text.layers);
    assert_eq!(meta["config"]["embed_dim"], c.text.output_dim);
    assert_eq!(meta["config"]["embed_dim"], c.vision.output_dim);
    assert_eq!(v["image_size"], c.vision.image_size);
    assert_eq!(v["patch_size"], c.vision.patch_size);
    assert_eq!(v["width"], c.vision.width);
    assert_eq!(v["layers"], c.vision.layers);
    assert_eq!(
        v["head_width"].as_u64().unwrap() as usize * c.vision.heads,
        c.vision.width
    );
}

fn all_ok(errs: Vec<Option<String>>) {
    let errs: Vec<String> = errs.into_iter().flatten().collect();
    assert!(errs.is_empty(), "{}", errs.join("\n"));
}

#[test]
fn tiny_clip_towers_match_open_clip() {
    let (tw, tio, tmeta) = split("clip_text_tiny.safetensors");
    let (vw, vio, vmeta) = split("clip_vision_tiny.safetensors");
    check_tiny_config(&tmeta);
    check_tiny_config(&vmeta);
    let mut weights = tw.clone();
    weights.extend(vw);
    // The two fixtures together are open_clip's whole tiny state_dict: every key is used.
    let store = ParamStore::from_tensors(weights, "clip_{text,vision}_tiny.safetensors");
    let clip = store
        .build(&Unused::Deny, |vb| {
            Clip::new(&ClipConfig::tiny(), &vb.frozen())
        })
        .unwrap();
    let tokens = &tio["input/tokens"];
    let pix = Var::constant(vio["input/pixels"].clone());
    let out = clip.visual.forward(&pix).unwrap();
    let n = ClipConfig::tiny().vision.num_tokens();
    all_ok(vec![
        compare(
            "text penultimate",
            clip.text.penultimate(tokens).unwrap().value(),
            &tio["output/penultimate"],
            TOL,
        ),
        compare(
            "text last",
            clip.text.last(tokens).unwrap().value(),
            &tio["output/last"],
            TOL,
        ),
        compare(
            "text pooled",
            clip.text.encode(tokens).unwrap().value(),
            &tio["output/pooled"],
            TOL,
        ),
        compare(
            "image pooled",
            out.pooled.value(),
            &vio["output/pooled"],
            TOL,
        ),
        compare(
            "image tokens",
            out.tokens.value(),
            &vio["output/tokens"],
            TOL,
        ),
        compare(
            "image patch tokens (open_clip output_tokens)",
            &out.tokens.value().narrow(1, 1, n - 1).unwrap(),
            &vio["output/patch_tokens"],
            TOL,
        ),
        compare(
            "image penultimate (ImageDream local)",
            out.penultimate.value(),
            &vio["output/penultimate"],
            TOL,
        ),
    ]);

    // The same text weights under the ldm prefix load by walking the path (no renaming table).
    let ldm: BTreeMap<String, Tensor> = tw
        .iter()
        .map(|(k, v)| (format!("{LDM_PREFIX}.{k}"), v.clone()))
        .collect();
    let store = ParamStore::from_tensors(ldm, "ldm-style");
    let text = store
        .build(
            &Unused::AllowPrefixes(vec![format!("{LDM_PREFIX}.logit_scale")]),
            |vb| {
                let mut vb = vb.frozen();
                for p in LDM_PREFIX.split('.') {
                    vb = vb.pp(p);
                }
                TextTransformer::new(&ClipConfig::tiny().text, &vb)
            },
        )
        .unwrap();
    all_ok(vec![compare(
        "ldm-prefixed text penultimate",
        text.penultimate(tokens).unwrap().value(),
        &tio["output/penultimate"],
        TOL,
    )]);
}

#[test]
fn full_size_model_declares_exactly_open_clips_vit_h14_keys() {
    let st =
        safetensors::load(common::fixtures_dir().join("clip_vit_h14_keys.safetensors")).unwrap();
    let meta: Value = serde_json::from_str(&st.metadata["case"]).unwrap();
    let reference: BTreeMap<String, Vec<usize>> = meta["keys"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let s = v
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize);
            (k.clone(), s.collect())
        })
        .collect();
    assert_eq!(
        reference.len() as i64,
        st.get("num_keys").unwrap().to_vec::<i64>().unwrap()[0]
    );
    let cfg = &meta["config"];
    let c = ClipConfig::vit_h14();
    assert_eq!(cfg["text_cfg"]["width"], c.text.width);
    assert_eq!(cfg["text_cfg"]["layers"], c.text.layers);
    assert_eq!(cfg["text_cfg"]["heads"], c.text.heads);
    assert_eq!(cfg["vision_cfg"]["width"], c.vision.width);
    assert_eq!(cfg["vision_cfg"]["layers"], c.vision.layers);
    assert_eq!(
        cfg["vision_cfg"]["head_width"].as_u64().unwrap() as usize * c.vision.heads,
        c.vision.width
    );

    let declared = |store: &ParamStore| -> BTreeMap<String, Vec<usize>> {
        let p = store.params().unwrap();
        let n = p.len();
        let m: BTreeMap<_, _> = p.into_iter().map(|p| (p.name, p.shape)).collect();
        assert_eq!(m.len(), n, "a parameter was declared twice");
        m
    };
    let diff = |ours: &BTreeMap<String, Vec<usize>>, want: &BTreeMap<String, Vec<usize>>| {
        let mut d: Vec<String> = vec![];
        d.extend(
            want.keys()
                .filter(|k| !ours.contains_key(*k))
                .map(|k| format!("missing {k}")),
        );
        d.extend(
            ours.keys()
                .filter(|k| !want.contains_key(*k))
                .map(|k| format!("extra {k}")),
        );
        d.extend(ours.iter().filter_map(|(k, s)| {
            want.get(k)
                .filter(|w| *w != s)
                .map(|w| format!("{k}: ours {s:?}, open_clip {w:?}"))
        }));
        assert!(d.is_empty(), "{} differences:\n{}", d.len(), d.join("\n"));
    };

    let store = ParamStore::meta();
    Clip::new(&c, &store.root()).unwrap();
    let ours = declared(&store);
    diff(&ours, &reference);
    let count = |m: &BTreeMap<String, Vec<usize>>, visual: bool| -> usize {
        m.iter()
            .filter(|(k, _)| k.starts_with("visual.") == visual)
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    };
    // 354,032,641 text parameters (logit_scale included) and 632,076,800 image parameters.
    assert_eq!(count(&reference, false), 354_032_641);
    assert_eq!(count(&ours, false), count(&reference, false));
    assert_eq!(count(&ours, true), count(&reference, true));

    // The text tower alone, as SD-2.x / MVDream checkpoints hold it.
    let store = ParamStore::meta();
    let mut vb = store.root();
    for p in LDM_PREFIX.split('.') {
        vb = vb.pp(p);
    }
    TextTransformer::new(&c.text, &vb).unwrap();
    let want: BTreeMap<String, Vec<usize>> = reference
        .iter()
        .filter(|(k, _)| !k.starts_with("visual.") && *k != "logit_scale")
        .map(|(k, s)| (format!("{LDM_PREFIX}.{k}"), s.clone()))
        .collect();
    diff(&declared(&store), &want);
}

fn fnv1a64(name: &str) -> u64 {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100_0000_01B3);
    }
    h
}

/// clip_reference.py's `hashed_uniform`, then `offset + 2^e · u` in f32.
fn hashed(name: &str, n: usize, offset: f32, e: i32) -> Vec<f32> {
    let seed = fnv1a64(name);
    let scale = 2f32.powi(e);
    let mut v = vec![0f32; n];
    v.par_chunks_mut(1 << 16)
        .enumerate()
        .for_each(|(c, chunk)| {
            for (j, x) in chunk.iter_mut().enumerate() {
                let i = (c * (1 << 16) + j + 1) as u64;
                let z = mix64(i.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(seed));
                let k = (z >> 40) as i64;
                let u = (k * 2 - (1 << 24)) as f32 * 2f32.powi(-24);
                *x = offset + u * scale;
            }
        });
    v
}

#[test]
fn full_size_text_tower_penultimate_matches_open_clip() {
    let (_, io, meta) = split("clip_text_full.safetensors");
    let c = ClipConfig::vit_h14().text;
    let shapes = {
        let store = ParamStore::meta();
        TextTransformer::new(&c, &store.root()).unwrap();
        store.params().unwrap()
    };
    let rules = meta["rules"].as_object().unwrap();
    let mut weights = BTreeMap::new();
    for p in &shapes {
        let r = rules
            .get(&p.name)
            .unwrap_or_else(|| panic!("no rule for {}", p.name));
        let (off, e) = (r[0].as_f64().unwrap() as f32, r[1].as_i64().unwrap() as i32);
        let n = p.shape.iter().product();
        let t = Tensor::from_vec(hashed(&p.name, n, off, e), &p.shape).unwrap();
        weights.insert(p.name.clone(), t);
    }
    assert_eq!(weights.len(), rules.len());
    let store = ParamStore::from_tensors(weights, "hashed ViT-H/14 text weights");
    let text = store
        .build(&Unused::Deny, |vb| TextTransformer::new(&c, &vb.frozen()))
        .unwrap();
    let out = text.penultimate(&io["input/tokens"]).unwrap();
    all_ok(vec![compare(
        "ViT-H/14 text penultimate",
        out.value(),
        &io["output/penultimate"],
        TOL,
    )]);
}

/// clip_reference.py's `procedural_image`: `[h, w, 3]` RGB8.
fn procedural_image(w: usize, h: usize, seed: u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(w * h * 3);
    let s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    for y in 0..h as u64 {
        for x in 0..w as u64 {
            for c in 0..3u64 {
                let smooth = x * 255 / (w as u64 - 1).max(1) * (1 + c)
                    + y * 255 / (h as u64 - 1).max(1) * (3 - c)
                    + (x % 8) * 9 * (c == 1) as u64;
                let key = x
                    .wrapping_add(y.wrapping_mul(4099))
                    .wrapping_add(c.wrapping_mul(16_777_259))
                    .wrapping_add(s);
                let noise = mix64(key) >> 58;
                out.push(((smooth / 3 + noise) % 256) as u8);
            }
        }
    }
    out
}

#[test]
fn preprocessing_matches_open_clip_to_the_bit() {
    let st = safetensors::load(common::fixtures_dir().join("clip_preprocess.safetensors")).unwrap();
    let meta: Value = serde_json::from_str(&st.metadata["case"]).unwrap();
    for (k, m) in lgaa_clip::preprocess::OPENAI_MEAN.iter().enumerate() {
        assert_eq!(*m, meta["mean"][k].as_f64().unwrap());
        assert_eq!(
            lgaa_clip::preprocess::OPENAI_STD[k],
            meta["std"][k].as_f64().unwrap()
        );
    }
    let mut errs = vec![];
    for (i, case) in meta["cases"].as_array().unwrap().iter().enumerate() {
        let v: Vec<usize> = case
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        let (w, h, size, seed) = (v[0], v[1], v[2], v[3] as u64);
        let img = procedural_image(w, h, seed);
        let ours = preprocess_rgb8(&img, w, h, size).unwrap();
        // Bit-exact (one 8-bit step would be 1/255/std ≈ 0.015 after normalisation).
        errs.push(compare(
            &format!("case {i} ({w}×{h} → {size})"),
            &ours,
            st.get(&format!("case{i}/pixels")).unwrap(),
            0.0,
        ));
    }
    all_ok(errs);
}

#[test]
fn bad_inputs_are_clear_errors() {
    let c = ClipConfig::tiny();
    let store = ParamStore::random(1);
    let clip = Clip::new(&c, &store.root()).unwrap();
    let bad = Tensor::from_vec(vec![0i64, 600, 3], &[1, 3]).unwrap();
    let e = clip.text.penultimate(&bad).unwrap_err().to_string();
    assert!(e.contains("600") && e.contains("512"), "{e}");
    let long = Tensor::from_vec(vec![0i64; 17], &[1, 17]).unwrap();
    let e = clip.text.encode(&long).unwrap_err().to_string();
    assert!(e.contains("[1, 17]") && e.contains("16"), "{e}");
    let floats = Tensor::from_vec(vec![0f32; 3], &[1, 3]).unwrap();
    assert!(clip.text.last(&floats).is_err());
    let pix = Var::constant(Tensor::from_vec(vec![0f32; 3 * 20 * 20], &[1, 3, 20, 20]).unwrap());
    let e = clip.visual.forward(&pix).unwrap_err().to_string();
    assert!(e.contains("[1, 3, 20, 20]") && e.contains("28"), "{e}");
    let e = preprocess_rgb8(&[0u8; 10], 2, 2, 4)
        .unwrap_err()
        .to_string();
    assert!(e.contains("10 bytes") && e.contains("2×2"), "{e}");
    assert!(resize_bicubic(&[0u8; 12], 2, 2, 0, 3).is_err());
}
