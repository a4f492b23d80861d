//! The tiny prior set shipped in `priors/tiny/` (docs/priors.md): its record declares exactly its
//! tensors, shapes and type, and records the documented chain of runs that made it.

use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn shipped() -> PathBuf {
    root().join("priors/tiny")
}

#[test]
fn the_shipped_prior_set_is_what_its_record_declares() {
    let record = lgaa_train::prior_task::check_prior_set(&shipped()).unwrap();
    assert_eq!(record["dtype"], "f16", "the shipped set is written in f16");
    // Made by the documented chain (docs/priors.md): the autoencoder, then the multi-view prior
    // with its text tower, then (once trained) the appearance prior, each over the one before.
    let mut chain = vec![];
    let mut r = &record;
    loop {
        chain.push(r["trained"].as_str().unwrap().to_string());
        if r["trained"] == "mvdream" {
            assert_eq!(r["text_tower"], "trained", "{r}");
        }
        match r["started_from"]["record"] {
            serde_json::Value::Null => break,
            ref next => r = next,
        }
    }
    chain.reverse();
    assert!(
        chain == ["vae", "mvdream"] || chain == ["vae", "mvdream", "idarb"],
        "{chain:?}"
    );
}
