//! The caption-embedding cache: computed once (missing texts only, deduplicated), stored next to
//! the index, read back bit for bit, invalidated when the encoder weights change.

use lgaa_clip::{weights_identity, ClipConfig, EmbeddingCache, TextTransformer};
use lgaa_models::ParamStore;
use lgaa_tensor::{DType, Device, Tensor};
use std::cell::RefCell;
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lgaa-clip-cache-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The tiny text tower over byte-derived ids: a real (if small) encoder for the cache to call.
fn encoder(seed: u64) -> (ParamStore, TextTransformer) {
    let store = ParamStore::random(seed);
    let t = TextTransformer::new(&ClipConfig::tiny().text, &store.root().frozen()).unwrap();
    (store, t)
}

fn encode(t: &TextTransformer, texts: &[&str]) -> lgaa_tensor::Result<Tensor> {
    let l = t.config.context_length;
    let mut ids = vec![];
    for s in texts {
        let mut row: Vec<i64> = vec![510];
        row.extend(s.bytes().take(l - 2).map(|b| b as i64));
        row.push(511);
        row.resize(l, 0);
        ids.extend(row);
    }
    let tokens = Tensor::from_vec(ids, &[texts.len(), l])?;
    Ok(t.penultimate(&tokens)?.value().clone())
}

fn same(a: &Tensor, b: &Tensor) -> bool {
    a.shape() == b.shape() && a.to_vec::<f32>().unwrap() == b.to_vec::<f32>().unwrap()
}

#[test]
fn embeddings_round_trip_and_are_computed_once() {
    let dir = tmp("round");
    let path = EmbeddingCache::path_next_to(&dir.join("index.json"));
    assert_eq!(path, dir.join("index.clip-embeddings.safetensors"));
    let (store, t) = encoder(3);
    let id = weights_identity(&store).unwrap();
    let calls = RefCell::new(vec![]);
    let counted = |texts: &[&str]| {
        calls
            .borrow_mut()
            .push(texts.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        encode(&t, texts)
    };

    let mut c = EmbeddingCache::open(&path, &id).unwrap();
    assert!(c.is_empty());
    let first = c
        .get_or_compute(&["a red fox", "a blue car", "a red fox"], counted)
        .unwrap();
    assert_eq!(calls.borrow().len(), 1);
    assert_eq!(calls.borrow()[0], ["a red fox", "a blue car"]);
    assert!(same(&first[0], &first[2]));
    let direct = encode(&t, &["a blue car"]).unwrap().squeeze(0).unwrap();
    assert!(same(&first[1], &direct), "row i is the encoder's row i");
    assert_eq!(first[0].shape(), &[16, 32]);
    c.save().unwrap();

    let mut c = EmbeddingCache::open(&path, &id).unwrap();
    assert_eq!(c.len(), 2);
    assert!(same(c.get("a red fox").unwrap(), &first[0]));
    let again = c
        .get_or_compute(&["a blue car", "a green tree"], |texts: &[&str]| {
            calls
                .borrow_mut()
                .push(texts.iter().map(|s| s.to_string()).collect());
            encode(&t, texts)
        })
        .unwrap();
    assert_eq!(calls.borrow().last().unwrap(), &["a green tree"]);
    assert!(same(&again[0], &first[1]));
    c.save().unwrap();
    assert_eq!(EmbeddingCache::open(&path, &id).unwrap().len(), 3);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn other_encoder_weights_invalidate_the_cache() {
    let dir = tmp("invalid");
    let path = dir.join("captions.clip-embeddings.safetensors");
    let (store_a, ta) = encoder(3);
    let (store_b, tb) = encoder(4);
    let (ida, idb) = (
        weights_identity(&store_a).unwrap(),
        weights_identity(&store_b).unwrap(),
    );
    assert_ne!(ida, idb);
    let (store_a2, _) = encoder(3);
    assert_eq!(
        ida,
        weights_identity(&store_a2).unwrap(),
        "same weights, same identity"
    );
    // One changed value changes the identity.
    let name = "ln_final.bias";
    let v = store_a2.get(name).unwrap();
    let mut x = v.value().to_vec::<f32>().unwrap();
    x[0] += 1e-3;
    store_a2
        .set_value(name, Tensor::from_vec(x, v.shape()).unwrap())
        .unwrap();
    assert_ne!(ida, weights_identity(&store_a2).unwrap());
    assert_ne!(
        EmbeddingCache::key(&ida, "x"),
        EmbeddingCache::key(&idb, "x")
    );

    let mut c = EmbeddingCache::open(&path, &ida).unwrap();
    let ea = c.get_or_compute(&["a cat"], |t| encode(&ta, t)).unwrap();
    c.save().unwrap();
    let mut c = EmbeddingCache::open(&path, &idb).unwrap();
    assert!(c.is_empty(), "entries of other weights are stale");
    let eb = c.get_or_compute(&["a cat"], |t| encode(&tb, t)).unwrap();
    assert!(!same(&ea[0], &eb[0]));
    c.save().unwrap();
    assert!(EmbeddingCache::open(&path, &ida).unwrap().is_empty());
    let c = EmbeddingCache::open(&path, &idb).unwrap();
    assert!(same(c.get("a cat").unwrap(), &eb[0]));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_cache_files_and_encoders_are_clear_errors() {
    let dir = tmp("bad");
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"not a safetensors file").unwrap();
    assert!(EmbeddingCache::open(&junk, "id")
        .err()
        .unwrap()
        .to_string()
        .contains("junk.safetensors"));
    let other = dir.join("other.safetensors");
    let t = Tensor::zeros(&[2], DType::F32, &Device::Cpu).unwrap();
    lgaa_tensor::safetensors::save(&other, &[("x", &t)], &Default::default()).unwrap();
    let e = EmbeddingCache::open(&other, "id")
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("other.safetensors") && e.contains("delete it"),
        "{e}"
    );
    let mut c = EmbeddingCache::open(dir.join("c.safetensors"), "id").unwrap();
    let e = c
        .get_or_compute(&["a", "b"], |_| {
            Tensor::zeros(&[3, 4], DType::F32, &Device::Cpu)
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("[3, 4]") && e.contains("2 texts"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The streaming hash equals the one-shot hash however the bytes are split.
#[test]
fn streaming_hash_matches_the_one_shot_hash_at_any_split() {
    let bytes: Vec<u8> = (0..1000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    for n in [0, 1, 7, 8, 9, 63, 999, 1000] {
        let want = lgaa_clip::cache::hash128(&bytes[..n]);
        for split in [1, 3, 8, 13] {
            let mut h = lgaa_clip::cache::Hasher128::default();
            for c in bytes[..n].chunks(split) {
                h.update(c);
            }
            assert_eq!(h.finish(), want, "{n} bytes in pieces of {split}");
        }
    }
}

/// A weights file's identity is its content: replacing it in place by another file of the same
/// size gives a new digest (a path-and-size key would not), the same bytes elsewhere give the same
/// digest, and the digest is computed once and then read from the cache by size and mtime.
#[test]
fn weights_file_digest_follows_the_content_and_is_cached() {
    let d = tmp("digest");
    let cache = d.join("digests.json");
    let file = d.join("prior.safetensors");
    std::fs::write(&file, vec![1u8; 4096]).unwrap();
    let a = lgaa_clip::cache::file_digest_in(&file, &cache).unwrap();
    let mut other = vec![1u8; 4096];
    other[2000] = 2;
    std::fs::write(&file, &other).unwrap();
    // Make sure the replacement's mtime differs even on coarse-timestamp file systems.
    let later = std::time::SystemTime::now() + std::time::Duration::from_secs(5);
    std::fs::File::options()
        .write(true)
        .open(&file)
        .unwrap()
        .set_modified(later)
        .unwrap();
    let b = lgaa_clip::cache::file_digest_in(&file, &cache).unwrap();
    assert_ne!(a, b, "same path and size, other content");
    let moved = d.join("moved.safetensors");
    std::fs::write(&moved, &other).unwrap();
    assert_eq!(lgaa_clip::cache::file_digest_in(&moved, &cache).unwrap(), b);
    assert_eq!(
        b,
        format!("file-{:032x}", lgaa_clip::cache::hash128(&other))
    );
    // Cached: a forged entry with the file's size and mtime is what comes back.
    let mut known: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&cache).unwrap()).unwrap();
    let key = std::fs::canonicalize(&file).unwrap().display().to_string();
    known[&key]["digest"] = "file-forged".into();
    std::fs::write(&cache, known.to_string()).unwrap();
    assert_eq!(
        lgaa_clip::cache::file_digest_in(&file, &cache).unwrap(),
        "file-forged"
    );
    std::fs::remove_dir_all(&d).ok();
}
