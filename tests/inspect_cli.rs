//! `lgaa inspect` end to end on fixture files: the tensor listing against the files' own contents
//! (the reference key list of the released MVDream checkpoint, a diffusers state dict written by
//! diffusers) and the key report against the paper-size and tiny models.
//!
//! Fixtures: inspect_mvdream.ckpt (tests/reference/inspect_reference.py: every key and shape of
//! mvdream_sd21_ldm_keys.txt as stride-0 views, in a Lightning `state_dict`, tampered: one key
//! removed, one mis-shaped, one extra under the UNet prefix, a text-encoder key and `betas` added)
//! and diffusers_unet.safetensors (tests/reference/diffusers_reference.py).

mod common;
use common::fixtures_dir;
use serde_json::Value;
use std::collections::BTreeMap;
use std::process::Command;

fn lgaa(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn json(args: &[&str]) -> Value {
    let (ok, out, err) = lgaa(args);
    assert!(ok, "lgaa {args:?} failed: {err}");
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"))
}

/// `name<TAB>[d0, …]` lines of the reference key list.
fn reference_keys() -> BTreeMap<String, Vec<usize>> {
    let text = std::fs::read_to_string(fixtures_dir().join("mvdream_sd21_ldm_keys.txt")).unwrap();
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (n, s) = l.split_once(char::is_whitespace).unwrap();
            let dims = s
                .trim()
                .trim_matches(|c| c == '[' || c == ']')
                .split(',')
                .filter(|d| !d.trim().is_empty())
                .map(|d| d.trim().parse().unwrap())
                .collect();
            (n.to_string(), dims)
        })
        .collect()
}

fn component<'a>(v: &'a Value, name: &str) -> &'a Value {
    v["model"]["components"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no component {name} in {v}"))
}

const UNET: &str = "model.diffusion_model.";
const DROPPED: &str = "model.diffusion_model.input_blocks.1.1.proj_in.weight";
const RESHAPED: &str = "model.diffusion_model.out.2.weight";

#[test]
fn lists_every_tensor_of_a_torch_checkpoint_with_its_shape_and_dtype() {
    let file = fixtures_dir().join("inspect_mvdream.ckpt");
    let v = json(&["inspect", file.to_str().unwrap(), "--json"]);
    let mut want = reference_keys();
    want.remove(DROPPED);
    want.insert(RESHAPED.into(), vec![8, 320, 3, 3]);
    want.insert(format!("{UNET}bogus.weight"), vec![3]);
    want.insert(
        "cond_stage_model.model.positional_embedding".into(),
        vec![77, 1024],
    );
    want.insert("betas".into(), vec![1000]);
    let listed: BTreeMap<String, (Vec<usize>, String, usize)> = v["tensors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            let name = t["name"].as_str().unwrap();
            let shape: Vec<usize> = serde_json::from_value(t["shape"].clone()).unwrap();
            (
                name.strip_prefix("state_dict.").unwrap_or(name).to_string(),
                (
                    shape,
                    t["dtype"].as_str().unwrap().to_string(),
                    t["params"].as_u64().unwrap() as usize,
                ),
            )
        })
        .collect();
    assert_eq!(listed.len(), want.len());
    for (k, s) in &want {
        let (shape, dtype, n) = listed.get(k).unwrap_or_else(|| panic!("{k} not listed"));
        assert_eq!(shape, s, "{k}");
        assert_eq!(*n, s.iter().product::<usize>(), "{k}");
        assert_eq!(dtype, if k == "betas" { "f32" } else { "f16" }, "{k}");
    }
    let total: usize = want.values().map(|s| s.iter().product::<usize>()).sum();
    assert_eq!(v["total_params"].as_u64().unwrap() as usize, total);
    // The text form: one line per tensor and the total.
    let (ok, text, _) = lgaa(&["inspect", file.to_str().unwrap()]);
    assert!(ok);
    assert!(
        text.contains(&format!("{} tensors, {total} parameters", want.len())),
        "{text}"
    );
    assert!(text.lines().any(
        |l| l.starts_with("state_dict.model.diffusion_model.out.2.weight")
            && l.contains("[8, 320, 3, 3]")
            && l.contains("f16")
    ));
}

#[test]
fn model_report_finds_the_tampered_keys_of_a_paper_size_mvdream_checkpoint() {
    let file = fixtures_dir().join("inspect_mvdream.ckpt");
    let v = json(&[
        "inspect",
        file.to_str().unwrap(),
        "--model",
        "mvdream",
        "--json",
    ]);
    assert_eq!(v["model"]["unwrapped"], "state_dict.");
    let reference = reference_keys();
    let unet_keys = reference.keys().filter(|k| k.starts_with(UNET)).count();
    let u = component(&v, "unet");
    assert_eq!(u["present"], true);
    assert_eq!(u["file_prefix"], "model.diffusion_model");
    assert_eq!(u["naming"], "ldm");
    assert_eq!(u["expected"].as_u64().unwrap() as usize, unet_keys);
    assert_eq!(u["matching"].as_u64().unwrap() as usize, unet_keys - 2);
    let missing = u["missing"].as_array().unwrap();
    assert_eq!(missing.len(), 1, "{missing:?}");
    assert_eq!(missing[0]["file_name"], DROPPED);
    assert_eq!(
        missing[0]["shape"],
        serde_json::json!(reference[DROPPED].clone())
    );
    let mis = u["mis_shaped"].as_array().unwrap();
    assert_eq!(mis.len(), 1);
    assert_eq!(mis[0]["file_name"], RESHAPED);
    assert_eq!(mis[0]["file_shape"], serde_json::json!([8, 320, 3, 3]));
    assert_eq!(
        mis[0]["model_shape"],
        serde_json::json!(reference[RESHAPED].clone())
    );
    let extra = u["extra"].as_array().unwrap();
    assert_eq!(extra.len(), 1);
    assert_eq!(extra[0]["name"], "model.diffusion_model.bogus.weight");
    // The key list holds the VAE decoder: all of it matches; the encoder side is missing.
    let vae = component(&v, "vae");
    let dec_keys = reference
        .keys()
        .filter(|k| k.starts_with("first_stage_model."))
        .count();
    assert_eq!(vae["file_prefix"], "first_stage_model");
    assert_eq!(vae["matching"].as_u64().unwrap() as usize, dec_keys);
    assert!(vae["mis_shaped"].as_array().unwrap().is_empty());
    for m in vae["missing"].as_array().unwrap() {
        let n = m["file_name"].as_str().unwrap();
        assert!(
            n.starts_with("first_stage_model.encoder.")
                || n.starts_with("first_stage_model.quant_conv."),
            "{n}"
        );
    }
    let mut other: Vec<&str> = v["model"]["other"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["name"].as_str().unwrap())
        .collect();
    other.sort();
    assert_eq!(
        other,
        ["betas", "cond_stage_model.model.positional_embedding"]
    );
    // The text form names the same problems.
    let (ok, text, _) = lgaa(&["inspect", file.to_str().unwrap(), "--model", "mvdream"]);
    assert!(ok);
    for want in [
        format!("missing     {DROPPED} [320, 320]"),
        format!("mis-shaped  {RESHAPED}: file [8, 320, 3, 3], model [4, 320, 3, 3]"),
        "extra       model.diffusion_model.bogus.weight [3]".to_string(),
        "cond_stage_model.*: 1 keys, 78848 parameters".to_string(),
    ] {
        assert!(text.contains(&want), "missing `{want}` in:\n{text}");
    }
}

#[test]
fn model_report_reads_diffusers_names() {
    let file = fixtures_dir().join("diffusers_unet.safetensors");
    let v = json(&[
        "inspect",
        file.to_str().unwrap(),
        "--model",
        "mvdream",
        "--size",
        "tiny",
        "--json",
    ]);
    let n = v["num_tensors"].as_u64().unwrap();
    let u = component(&v, "unet");
    assert_eq!(u["naming"], "diffusers");
    assert_eq!(u["file_prefix"], "");
    // Every diffusers key maps to an ldm key of the tiny UNet; only MVDream's camera MLP (which a
    // plain diffusers UNet lacks) is missing.
    assert_eq!(u["matching"].as_u64().unwrap(), n);
    let missing: Vec<&str> = u["missing"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        missing,
        [
            "camera_embed.0.bias",
            "camera_embed.0.weight",
            "camera_embed.2.bias",
            "camera_embed.2.weight"
        ]
    );
    assert!(u["extra"].as_array().unwrap().is_empty());
    assert!(v["model"]["other"].as_array().unwrap().is_empty());
    assert_eq!(component(&v, "vae")["present"], false);
}

#[test]
fn inspect_rejects_bad_input_clearly() {
    let (ok, _, e) = lgaa(&["inspect", "/nonexistent/x.safetensors"]);
    assert!(!ok && e.contains("/nonexistent/x.safetensors"), "{e}");
    let (ok, _, e) = lgaa(&["inspect", "model.txt"]);
    assert!(!ok && e.contains("unknown checkpoint format"), "{e}");
    let f = fixtures_dir().join("diffusers_vae.safetensors");
    let (ok, _, e) = lgaa(&["inspect", f.to_str().unwrap(), "--model", "sd3"]);
    assert!(!ok && e.contains("sd3") && e.contains("mvdream"), "{e}");
    let (ok, _, e) = lgaa(&["inspect"]);
    assert!(!ok && e.contains("Usage") && e.contains("<FILE>"), "{e}");
    // The restricted unpickler still refuses foreign globals when only listing.
    let evil = fixtures_dir().join("models_ckpt_evil.pt");
    let (ok, _, e) = lgaa(&["inspect", evil.to_str().unwrap()]);
    assert!(!ok && e.contains("argparse"), "{e}");
}

#[test]
fn model_report_matches_every_key_of_an_imagedream_file() {
    // The plain-PyTorch ImageDream fixture: its weights (not the input/output tensors) are exactly
    // the tiny ImageDream UNet's keys, Resampler and image projections included.
    let file = fixtures_dir().join("models_imagedream.safetensors");
    let v = json(&[
        "inspect",
        file.to_str().unwrap(),
        "--model",
        "imagedream",
        "--size",
        "tiny",
        "--json",
    ]);
    let weights = v["tensors"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["name"].as_str().unwrap().starts_with(UNET))
        .count();
    let u = component(&v, "unet");
    assert_eq!(u["expected"].as_u64().unwrap() as usize, weights);
    assert_eq!(u["matching"].as_u64().unwrap() as usize, weights);
    assert!(u["missing"].as_array().unwrap().is_empty());
    assert!(u["extra"].as_array().unwrap().is_empty());
}

#[test]
fn model_report_matches_every_key_of_an_idarb_file() {
    let file = fixtures_dir().join("models_idarb.safetensors");
    let v = json(&[
        "inspect",
        file.to_str().unwrap(),
        "--model",
        "idarb",
        "--size",
        "tiny",
        "--json",
    ]);
    let weights = v["tensors"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["name"].as_str().unwrap().starts_with(UNET))
        .count();
    let u = component(&v, "unet");
    assert_eq!(u["expected"].as_u64().unwrap() as usize, weights);
    assert_eq!(u["matching"].as_u64().unwrap() as usize, weights);
    assert!(u["missing"].as_array().unwrap().is_empty());
}

/// A Lightning `.ckpt` with pickled callbacks, hyper-parameters and an optimizer object lists its
/// tensors and names each skipped object by class (the reference script records which).
#[test]
fn inspect_lists_the_objects_a_lightning_checkpoint_pickles_besides_tensors() {
    let file = fixtures_dir().join("models_ckpt_lightning.ckpt");
    let (ok, out, e) = lgaa(&["inspect", file.to_str().unwrap()]);
    assert!(ok, "{e}");
    assert!(out.contains("state_dict.0.weight"), "{out}");
    assert!(
        out.contains("ignored objects (unknown classes, not constructed): 5"),
        "{out}"
    );
    assert!(out.contains("2 of torch.optim.adam.Adam: "), "{out}");
    assert!(
        out.contains("1 of argparse.Namespace: hyper_parameters.args"),
        "{out}"
    );
    let v = json(&["inspect", file.to_str().unwrap(), "--json"]);
    let mut got: Vec<(String, String)> = v["ignored_objects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| {
            (
                o["key"].as_str().unwrap().into(),
                o["global"].as_str().unwrap().into(),
            )
        })
        .collect();
    got.sort();
    let want = lgaa_tensor::safetensors::load(
        fixtures_dir().join("models_ckpt_lightning_expected.safetensors"),
    )
    .unwrap();
    let want: BTreeMap<String, String> = serde_json::from_str(&want.metadata["ignored"]).unwrap();
    assert_eq!(got, want.into_iter().collect::<Vec<_>>());
}
