//! Caption embeddings computed once per dataset: [`EmbeddingCache`] keeps one tensor per caption
//! in a safetensors file next to the dataset index, keyed by a hash of (encoder weights identity,
//! text), so training reads `[77, 1024]` contexts instead of running the text tower every step.
//!
//! File layout: one tensor per caption, named by its 32-hex-digit key; one metadata entry
//! `lgaa-clip-cache` holding JSON `{"format": 1, "encoder": IDENTITY, "texts": {key: text}}`.
//! Opening the file with another encoder identity drops every stored entry (they were computed by
//! other weights); keys that do not hash back from their text are dropped too.
//!
//! The hash is a 128-bit non-cryptographic one (two 64-bit multiply–rotate lanes over 8-byte
//! words, SplitMix finaliser): stable across platforms and Rust versions, not collision-proof
//! against adversarial inputs, which a caption list is not.

use lgaa_models::ParamStore;
use lgaa_tensor::{rng::mix64, safetensors, DType, Error, Result, Tensor};
use rayon::prelude::*;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const META_KEY: &str = "lgaa-clip-cache";
const FORMAT: u64 = 1;

/// 128-bit hash of `bytes` (see the module doc).
pub fn hash128(bytes: &[u8]) -> u128 {
    const P1: u64 = 0x9E37_79B9_7F4A_7C15;
    const P2: u64 = 0xC2B2_AE3D_27D4_EB4F;
    let (mut a, mut b) = (0x243F_6A88_85A3_08D3u64, 0x1319_8A2E_0370_7344u64);
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        // invariant: chunks_exact yields 8 bytes
        let w = u64::from_le_bytes(c.try_into().unwrap());
        a = (a ^ w).wrapping_mul(P1).rotate_left(31);
        b = (b ^ w.rotate_left(23)).wrapping_mul(P2).rotate_left(29);
    }
    let mut tail = [0u8; 8];
    tail[..chunks.remainder().len()].copy_from_slice(chunks.remainder());
    let w = u64::from_le_bytes(tail);
    a = (a ^ w).wrapping_mul(P1);
    b = (b ^ w.rotate_left(23)).wrapping_mul(P2);
    let len = bytes.len() as u64;
    let hi = mix64(a ^ mix64(b ^ len));
    let lo = mix64(b ^ mix64(a.wrapping_add(len)));
    ((hi as u128) << 64) | lo as u128
}

/// An identity of the weights of a [`ParamStore`]: a hash over every parameter's name, shape and
/// f32 values, in name order (`clip-` + 32 hex digits). Reading 354 M parameters takes about a
/// second; pass a cheaper identity (a checkpoint's name and size) to [`EmbeddingCache::open`]
/// where that is good enough.
pub fn weights_identity(store: &ParamStore) -> Result<String> {
    let mut params = store.params()?;
    params.sort_by(|x, y| x.name.cmp(&y.name));
    let hashes: Vec<u128> = params
        .par_iter()
        .map(|p| -> Result<u128> {
            let v = store.get(&p.name)?.value().to_dtype(DType::F32)?;
            let data = v.cpu_data::<f32>("weights_identity")?;
            let mut head = p.name.as_bytes().to_vec();
            for d in &p.shape {
                head.extend_from_slice(&(*d as u64).to_le_bytes());
            }
            let h = hash128(&head) ^ hash128(bytemuck::cast_slice(&data)).rotate_left(1);
            Ok(h)
        })
        .collect::<Result<_>>()?;
    let mut all = Vec::with_capacity(hashes.len() * 16);
    for h in hashes {
        all.extend_from_slice(&h.to_le_bytes());
    }
    Ok(format!("clip-{:032x}", hash128(&all)))
}

/// Caption → embedding, stored next to a dataset index.
pub struct EmbeddingCache {
    path: PathBuf,
    encoder: String,
    /// key → (text, embedding).
    entries: BTreeMap<String, (String, Tensor)>,
    dirty: bool,
}

impl EmbeddingCache {
    /// `<dir of index>/<index stem>.clip-embeddings.safetensors`.
    pub fn path_next_to(index: &Path) -> PathBuf {
        let stem = index
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "captions".into());
        index
            .parent()
            .unwrap_or(Path::new("."))
            .join(format!("{stem}.clip-embeddings.safetensors"))
    }

    /// The key of `text` under encoder `identity`.
    pub fn key(identity: &str, text: &str) -> String {
        let mut b = Vec::with_capacity(identity.len() + text.len() + 1);
        b.extend_from_slice(identity.as_bytes());
        b.push(0);
        b.extend_from_slice(text.as_bytes());
        format!("{:032x}", hash128(&b))
    }

    /// Opens the cache at `path` for the encoder `identity` (see [`weights_identity`]); a missing
    /// file is an empty cache.
    pub fn open(path: impl Into<PathBuf>, identity: &str) -> Result<EmbeddingCache> {
        let path = path.into();
        let mut cache = EmbeddingCache {
            path: path.clone(),
            encoder: identity.to_string(),
            entries: BTreeMap::new(),
            dirty: false,
        };
        if !path.exists() {
            return Ok(cache);
        }
        let shown = path.display().to_string();
        let bad = |what: String| {
            Error::file(
                &shown,
                format!("{what}: not an lgaa-clip embedding cache (delete it to rebuild)"),
            )
        };
        let st = safetensors::load(&path)?;
        let meta: Value = st
            .metadata
            .get(META_KEY)
            .and_then(|m| serde_json::from_str(m).ok())
            .ok_or_else(|| bad(format!("no `{META_KEY}` metadata")))?;
        if meta["format"].as_u64() != Some(FORMAT) {
            return Err(bad(format!(
                "format {} (expected {FORMAT})",
                meta["format"]
            )));
        }
        let texts = meta["texts"]
            .as_object()
            .ok_or_else(|| bad("no `texts` table".into()))?;
        if meta["encoder"].as_str() != Some(identity) {
            // Computed by other weights: everything is stale.
            cache.dirty = true;
            return Ok(cache);
        }
        for (key, text) in texts {
            let text = text
                .as_str()
                .ok_or_else(|| bad(format!("text of `{key}` is not a string")))?;
            let t = st
                .tensors
                .get(key)
                .ok_or_else(|| bad(format!("no tensor for key `{key}`")))?;
            if EmbeddingCache::key(identity, text) == *key {
                cache
                    .entries
                    .insert(key.clone(), (text.to_string(), t.clone()));
            } else {
                cache.dirty = true;
            }
        }
        Ok(cache)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The stored embedding of `text`.
    pub fn get(&self, text: &str) -> Option<&Tensor> {
        self.entries
            .get(&EmbeddingCache::key(&self.encoder, text))
            .map(|(_, t)| t)
    }

    /// The embeddings of `texts`, in order. The texts not stored yet are passed once, without
    /// repeats and in first-seen order, to `encode`, which returns `[N, …]` for them (e.g. the
    /// text tower's penultimate features `[N, 77, 1024]`); each row is stored. Call
    /// [`EmbeddingCache::save`] to write the file.
    pub fn get_or_compute(
        &mut self,
        texts: &[&str],
        encode: impl FnOnce(&[&str]) -> Result<Tensor>,
    ) -> Result<Vec<Tensor>> {
        let mut missing: Vec<&str> = vec![];
        for t in texts {
            if self.get(t).is_none() && !missing.contains(t) {
                missing.push(t);
            }
        }
        if !missing.is_empty() {
            let e = encode(&missing)?;
            if e.rank() == 0 || e.shape()[0] != missing.len() {
                return Err(Error::shape(
                    "EmbeddingCache::get_or_compute",
                    format!(
                        "the encoder returned {:?} for {} texts (expected [{}, …])",
                        e.shape(),
                        missing.len(),
                        missing.len()
                    ),
                ));
            }
            for (i, t) in missing.iter().enumerate() {
                let row = e.narrow(0, i, 1)?.squeeze(0)?.contiguous()?;
                self.entries
                    .insert(EmbeddingCache::key(&self.encoder, t), (t.to_string(), row));
            }
            self.dirty = true;
        }
        texts
            .iter()
            .map(|t| {
                // invariant: every text was either stored or just computed
                Ok(self.get(t).unwrap().clone())
            })
            .collect()
    }

    /// Writes the file (atomically) when something changed.
    pub fn save(&mut self) -> Result<()> {
        if !self.dirty {
            return Ok(());
        }
        let texts: serde_json::Map<String, Value> = self
            .entries
            .iter()
            .map(|(k, (t, _))| (k.clone(), Value::String(t.clone())))
            .collect();
        let meta = json!({"format": FORMAT, "encoder": self.encoder, "texts": texts});
        let mut m = BTreeMap::new();
        m.insert(META_KEY.to_string(), meta.to_string());
        let refs: Vec<(&str, &Tensor)> = self
            .entries
            .iter()
            .map(|(k, (_, t))| (k.as_str(), t))
            .collect();
        if let Some(dir) = self.path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).map_err(|e| Error::Io {
                    context: format!("creating {}", dir.display()),
                    source: e,
                })?;
            }
        }
        safetensors::save(&self.path, &refs, &m)?;
        self.dirty = false;
        Ok(())
    }
}
