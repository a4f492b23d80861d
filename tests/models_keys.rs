//! The paper-size MVDream UNet declares exactly the ldm checkpoint's keys and shapes (the key list
//! of MVDream's released SD-2.1 checkpoint, `tests/fixtures/mvdream_sd21_ldm_keys.txt`), built in
//! the shape-only meta mode (no 3.5 GB allocation); and the ldm ↔ diffusers name mapping is a
//! bijection on those keys.

use lgaa_models::names::{diffusers_to_ldm, ldm_to_diffusers};
use lgaa_models::unet::LDM_PREFIX;
use lgaa_models::{ParamStore, UNet, UNetConfig, VaeConfig, VaeDecoder};
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

/// `name<TAB>[d0, d1, …]` per line; `#` lines are comments.
fn reference_keys() -> BTreeMap<String, Vec<usize>> {
    // Every key of MVDream's released SD-2.1 checkpoint with its shape.
    let p =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/mvdream_sd21_ldm_keys.txt");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (name, shape) = line
            .split_once(char::is_whitespace)
            .unwrap_or_else(|| panic!("line {}: `{line}`", i + 1));
        let shape = shape.trim().trim_start_matches('[').trim_end_matches(']');
        let dims: Vec<usize> = shape
            .split(',')
            .map(|d| d.trim())
            .filter(|d| !d.is_empty())
            .map(|d| {
                d.parse()
                    .unwrap_or_else(|_| panic!("line {}: `{line}`", i + 1))
            })
            .collect();
        assert!(
            out.insert(name.to_string(), dims).is_none(),
            "duplicate key {name}"
        );
    }
    out
}

fn paper_unet_keys() -> (BTreeMap<String, Vec<usize>>, usize) {
    let store = ParamStore::meta();
    let vb = store.root().pp("model").pp("diffusion_model");
    UNet::new(&UNetConfig::paper(), &vb).unwrap();
    let params = store.params().unwrap();
    let n = params.len();
    let map: BTreeMap<String, Vec<usize>> = params.into_iter().map(|p| (p.name, p.shape)).collect();
    assert_eq!(map.len(), n, "a parameter was declared twice");
    (map, store.num_params().unwrap())
}

#[test]
fn paper_unet_has_exactly_the_mvdream_checkpoint_keys_and_shapes() {
    let reference: BTreeMap<String, Vec<usize>> = reference_keys()
        .into_iter()
        .filter(|(k, _)| k.starts_with(&format!("{LDM_PREFIX}.")))
        .collect();
    let (ours, count) = paper_unet_keys();
    let missing: Vec<_> = reference
        .keys()
        .filter(|k| !ours.contains_key(*k))
        .collect();
    let extra: Vec<_> = ours
        .keys()
        .filter(|k| !reference.contains_key(*k))
        .collect();
    let shapes: Vec<_> = ours
        .iter()
        .filter_map(|(k, s)| {
            reference
                .get(k)
                .filter(|r| *r != s)
                .map(|r| format!("{k}: ours {s:?}, reference {r:?}"))
        })
        .collect();
    assert!(
        missing.is_empty() && extra.is_empty() && shapes.is_empty(),
        "missing {missing:?}\nextra {extra:?}\nshapes {shapes:?}"
    );
    assert_eq!(ours.len(), 690);
    let listed: usize = reference
        .values()
        .map(|s| s.iter().product::<usize>())
        .sum();
    assert_eq!(count, listed);
    // docs/facts.md §1's 865,910,724 is the SD-2.1 UNet without MVDream's camera_embed
    // (16·1280 + 1280 + 1280·1280 + 1280 = 1,661,440 parameters).
    let camera: usize = ours
        .iter()
        .filter(|(k, _)| k.contains(".camera_embed."))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!((count - camera, camera), (865_910_724, 1_661_440));
}

#[test]
fn ldm_diffusers_mapping_is_a_bijection_on_the_paper_unet() {
    let (ours, _) = paper_unet_keys();
    let up_attn = |i: usize| i > 0; // SD-2.1: no attention in the lowest-resolution decoder level
    let mut seen = BTreeSet::new();
    for k in ours.keys() {
        let k = k.strip_prefix(&format!("{LDM_PREFIX}.")).unwrap();
        let d = ldm_to_diffusers(k, 2).unwrap_or_else(|e| panic!("{e}"));
        assert!(seen.insert(d.clone()), "two ldm keys map to {d}");
        assert_eq!(
            diffusers_to_ldm(&d, 2, up_attn).unwrap(),
            k,
            "round trip of {k} via {d}"
        );
    }
    assert!(seen.contains("up_blocks.3.attentions.2.transformer_blocks.0.ff.net.0.proj.weight"));
    assert!(seen.contains("down_blocks.2.downsamplers.0.conv.bias"));
    assert!(
        !seen
            .iter()
            .any(|k| k.starts_with("down_blocks.3.downsamplers")),
        "the last level does not downsample"
    );
}

#[test]
fn paper_unet_and_vae_decoder_declare_all_830_listed_keys() {
    let reference = reference_keys();
    assert_eq!(
        reference.len(),
        830,
        "the key file lists 830 keys (860 lines with its comments)"
    );
    let store = ParamStore::meta();
    UNet::new(
        &UNetConfig::paper(),
        &store.root().pp("model").pp("diffusion_model"),
    )
    .unwrap();
    VaeDecoder::new(
        &VaeConfig::paper(),
        &store.root().pp(lgaa_models::vae::LDM_PREFIX),
    )
    .unwrap();
    let ours: BTreeMap<String, Vec<usize>> = store
        .params()
        .unwrap()
        .into_iter()
        .map(|p| (p.name, p.shape))
        .collect();
    let diff: Vec<String> = reference
        .iter()
        .filter(|(k, s)| ours.get(*k) != Some(s))
        .map(|(k, s)| format!("{k}: reference {s:?}, ours {:?}", ours.get(k)))
        .chain(
            ours.keys()
                .filter(|k| !reference.contains_key(*k))
                .map(|k| format!("{k}: not in the reference")),
        )
        .collect();
    assert!(
        diff.is_empty(),
        "{} differences:\n{}",
        diff.len(),
        diff.join("\n")
    );
    assert_eq!(store.num_params().unwrap(), 917_062_363, "the file's total");
}
