//! PyTorch zip checkpoints written by torch.save (tests/reference/models_reference.py) read
//! without Python: every dtype, storage offsets, shared storages, non-contiguous strides,
//! parameters, nested dicts. Objects of other classes are skipped without being constructed
//! outside the weights (Lightning callbacks, hyper-parameters, optimizers) and refused among them.

mod common;

use lgaa_models::checkpoint::{list_torch_objects, load_torch, state_dict};
use lgaa_models::{ParamStore, Unused};
use lgaa_tensor::{safetensors, DType};

fn fixture(name: &str) -> std::path::PathBuf {
    common::fixtures_dir().join(name)
}

fn check_against_expected(
    got: &std::collections::BTreeMap<String, lgaa_tensor::Tensor>,
    prefix_filter: impl Fn(&str) -> bool,
) {
    let want = safetensors::load(fixture("models_ckpt_expected.safetensors")).unwrap();
    let mut n = 0;
    for (k, w) in want.tensors.iter().filter(|(k, _)| prefix_filter(k)) {
        let g = got
            .get(k)
            .unwrap_or_else(|| panic!("`{k}` not read; read {:?}", got.keys().collect::<Vec<_>>()));
        assert_eq!(g.shape(), w.shape(), "{k}");
        let (gd, wd) = (g.dtype(), w.dtype());
        assert_eq!(gd, wd, "{k}");
        assert_eq!(
            g.to_vec_f64().unwrap(),
            w.to_vec_f64().unwrap(),
            "{k}: values differ"
        );
        n += 1;
    }
    assert!(n > 0);
}

#[test]
fn plain_dict_checkpoint_reads_every_dtype_and_view_exactly() {
    let got = load_torch(fixture("models_ckpt_plain.pt")).unwrap();
    check_against_expected(&got, |k| !k.starts_with("state_dict."));
    assert_eq!(got["f16"].dtype(), DType::F16);
    assert_eq!(got["bf16"].dtype(), DType::BF16);
    assert_eq!(got["i32"].to_vec::<i64>().unwrap(), vec![-7, 0, 2147483647]);
    assert_eq!(got["flag"].to_vec::<i64>().unwrap(), vec![1, 0, 1]);
    assert!(
        !got.contains_key("epoch") && !got.contains_key("name"),
        "plain values are skipped"
    );
    // The store converts stored half weights to f32 at load.
    let s = ParamStore::from_tensors(got, "plain");
    let v = s
        .root()
        .get(&[2, 3], "f16", lgaa_models::Init::ZEROS)
        .unwrap();
    assert_eq!(v.value().dtype(), DType::F32);
    assert!(s.finish(&Unused::Allow).is_ok());
}

// Without a `state_dict` entry the whole file is the weights, so the Namespace is refused there.
#[test]
fn refuses_a_checkpoint_that_pickles_other_objects() {
    let e = load_torch(fixture("models_ckpt_evil.pt"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("argparse.Namespace") && e.contains("models_ckpt_evil.pt"),
        "{e}"
    );
}

// Every `module.state_dict()` is pickled as `OrderedDict()` followed by SETITEMS.
#[test]
fn state_dict_checkpoint_with_ordered_dicts_reads() {
    let got = load_torch(fixture("models_ckpt_state_dict.pt")).unwrap();
    check_against_expected(&got, |k| k.starts_with("state_dict."));
    let sd = state_dict(got);
    assert!(
        sd.contains_key("0.weight") && sd.contains_key("2.bias"),
        "{:?}",
        sd.keys().collect::<Vec<_>>()
    );
}

/// A Lightning `.ckpt` that also pickles callbacks, hyper-parameters and an optimizer object:
/// every tensor (weights, optimizer moments, callback scores) reads exactly as torch wrote it, and
/// each object of an unknown class is listed, not built.
#[test]
fn lightning_checkpoint_reads_its_tensors_and_skips_pickled_objects() {
    let file = fixture("models_ckpt_lightning.ckpt");
    let got = load_torch(&file).unwrap();
    let want = safetensors::load(fixture("models_ckpt_lightning_expected.safetensors")).unwrap();
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.tensors.keys().collect::<Vec<_>>(),
        "the tensors read are exactly the ones torch pickled"
    );
    for (k, w) in &want.tensors {
        let g = &got[k];
        assert_eq!((g.shape(), g.dtype()), (w.shape(), w.dtype()), "{k}");
        assert_eq!(g.to_vec_f64().unwrap(), w.to_vec_f64().unwrap(), "{k}");
    }
    assert!(state_dict(got).contains_key("2.weight"));

    let listing = list_torch_objects(&file).unwrap();
    let mut ignored: Vec<(String, String)> = listing
        .ignored
        .iter()
        .map(|o| (o.key.clone(), o.global.clone()))
        .collect();
    ignored.sort();
    let meta: std::collections::BTreeMap<String, String> =
        serde_json::from_str(&want.metadata["ignored"]).unwrap();
    let meta: Vec<(String, String)> = meta.into_iter().collect();
    assert_eq!(ignored, meta);
    assert_eq!(listing.tensors.len(), want.tensors.len());
}

/// A state_dict tensor of a tensor subclass (rebuilt through `_rebuild_from_type_v2`) and a
/// state_dict entry whose unpickling would call `os.system` are both refused, naming key and global.
#[test]
fn lightning_checkpoint_with_foreign_objects_among_the_weights_is_refused_by_name() {
    for (name, key, global) in [
        (
            "models_ckpt_lightning_evil.ckpt",
            "state_dict.0.weight",
            "torch._tensor._rebuild_from_type_v2",
        ),
        (
            "models_ckpt_lightning_code.ckpt",
            "state_dict.2.bias",
            "system",
        ),
    ] {
        for e in [
            load_torch(fixture(name)).unwrap_err().to_string(),
            list_torch_objects(fixture(name)).unwrap_err().to_string(),
        ] {
            assert!(
                e.contains(name) && e.contains(&format!("`{key}`")) && e.contains(global),
                "{e}"
            );
        }
    }
}
