//! Caption embeddings computed once per dataset: [`EmbeddingCache`] keeps one tensor per caption
//! in a safetensors file next to the dataset index, keyed by a hash of (encoder weights identity,
//! text), so training reads `[77, 1024]` contexts instead of running the text tower every step.
//!
//! File layout: one tensor per caption, named by its 32-hex-digit key; one metadata entry
//! `lgaa-clip-cache` holding JSON `{"format": 1, "encoder": IDENTITY, "texts": {key: text}}`.
//! Opening the file with another encoder identity drops every stored entry (they were computed by
//! other weights); keys that do not hash back from their text are dropped too.
//!
//! A run over pretrained priors keys its cache by the content of the prior weights file
//! ([`file_digest`]), so replacing the file in place invalidates the embeddings.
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

/// The streaming form of [`hash128`]: bytes may arrive in pieces of any size.
#[derive(Clone, Debug)]
pub struct Hasher128 {
    a: u64,
    b: u64,
    len: u64,
    /// Bytes of an incomplete 8-byte word.
    pending: [u8; 8],
    npending: usize,
}

const P1: u64 = 0x9E37_79B9_7F4A_7C15;
const P2: u64 = 0xC2B2_AE3D_27D4_EB4F;

impl Default for Hasher128 {
    fn default() -> Self {
        Hasher128 {
            a: 0x243F_6A88_85A3_08D3,
            b: 0x1319_8A2E_0370_7344,
            len: 0,
            pending: [0; 8],
            npending: 0,
        }
    }
}

impl Hasher128 {
    fn word(&mut self, w: u64) {
        self.a = (self.a ^ w).wrapping_mul(P1).rotate_left(31);
        self.b = (self.b ^ w.rotate_left(23))
            .wrapping_mul(P2)
            .rotate_left(29);
    }

    pub fn update(&mut self, mut bytes: &[u8]) {
        self.len = self.len.wrapping_add(bytes.len() as u64);
        if self.npending > 0 {
            let take = (8 - self.npending).min(bytes.len());
            self.pending[self.npending..self.npending + take].copy_from_slice(&bytes[..take]);
            self.npending += take;
            bytes = &bytes[take..];
            if self.npending < 8 {
                return;
            }
            self.word(u64::from_le_bytes(self.pending));
            self.npending = 0;
        }
        let mut chunks = bytes.chunks_exact(8);
        for c in &mut chunks {
            // invariant: chunks_exact yields 8 bytes
            self.word(u64::from_le_bytes(c.try_into().unwrap()));
        }
        let rest = chunks.remainder();
        self.pending[..rest.len()].copy_from_slice(rest);
        self.npending = rest.len();
    }

    pub fn finish(&self) -> u128 {
        let mut tail = [0u8; 8];
        tail[..self.npending].copy_from_slice(&self.pending[..self.npending]);
        let w = u64::from_le_bytes(tail);
        let a = (self.a ^ w).wrapping_mul(P1);
        let b = (self.b ^ w.rotate_left(23)).wrapping_mul(P2);
        let hi = mix64(a ^ mix64(b ^ self.len));
        let lo = mix64(b ^ mix64(a.wrapping_add(self.len)));
        ((hi as u128) << 64) | lo as u128
    }
}

/// 128-bit hash of `bytes` (see the module doc).
pub fn hash128(bytes: &[u8]) -> u128 {
    let mut h = Hasher128::default();
    h.update(bytes);
    h.finish()
}

/// Where [`file_digest`] keeps the digests it computed: `$LGAA_HOME`, else
/// `$XDG_CACHE_HOME/lgaa`, else `~/.cache/lgaa`, then `file-digests.json`.
pub fn digest_cache_path() -> PathBuf {
    lgaa_weights::lgaa_home().join("file-digests.json")
}

/// The content digest of a weights file (`file-` + 32 hex digits of [`hash128`] over its bytes),
/// computed once per file and remembered in [`digest_cache_path`] with the file's size and
/// modification time: a file replaced in place, even by one of the same size, is read again; the
/// same bytes under another path or name give the same digest.
pub fn file_digest(path: &Path) -> Result<String> {
    file_digest_in(path, &digest_cache_path())
}

/// [`file_digest`] with its cache file at `cache`.
pub fn file_digest_in(path: &Path, cache: &Path) -> Result<String> {
    let shown = path.display().to_string();
    let meta =
        std::fs::metadata(path).map_err(|e| Error::file(&shown, format!("cannot read: {e}")))?;
    let mtime = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos().to_string())
        .unwrap_or_default();
    let key = std::fs::canonicalize(path)
        .unwrap_or_else(|_| path.to_path_buf())
        .display()
        .to_string();
    let mut known: serde_json::Map<String, Value> = std::fs::read(cache)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    if let Some(e) = known.get(&key) {
        if e["len"].as_u64() == Some(meta.len()) && e["mtime_ns"].as_str() == Some(mtime.as_str()) {
            if let Some(d) = e["digest"].as_str() {
                return Ok(d.to_string());
            }
        }
    }
    let mut f =
        std::fs::File::open(path).map_err(|e| Error::file(&shown, format!("cannot open: {e}")))?;
    let mut h = Hasher128::default();
    let mut buf = vec![0u8; 8 << 20];
    loop {
        let n = std::io::Read::read(&mut f, &mut buf)
            .map_err(|e| Error::file(&shown, format!("cannot read: {e}")))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    let digest = format!("file-{:032x}", h.finish());
    known.insert(
        key,
        json!({"len": meta.len(), "mtime_ns": mtime, "digest": digest}),
    );
    // Best effort: a cache that cannot be written only costs a re-read next time.
    if let Some(dir) = cache.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    let tmp = cache.with_extension(format!("json.tmp{}", std::process::id()));
    if let Ok(bytes) = serde_json::to_vec_pretty(&Value::Object(known)) {
        if std::fs::write(&tmp, bytes).is_ok() {
            let _ = std::fs::rename(&tmp, cache);
        }
    }
    Ok(digest)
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
