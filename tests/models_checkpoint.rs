//! PyTorch zip checkpoints written by torch.save (tests/reference/models_reference.py) read
//! without Python: every dtype, storage offsets, shared storages, non-contiguous strides,
//! parameters, nested dicts; anything but tensors and collections is refused.

mod common;

use lgaa_models::checkpoint::{load_torch, state_dict};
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
