//! `lgaa-train`'s checkpoint directories, read-only: `step-NNNNNNNN/` holding `params.safetensors`
//! (the trainable parameters), `optim.safetensors` (AdamW's moments `m.<name>`, `v.<name>` and its
//! `step` metadata) and `state.json` ([`TrainState`], with the run config as TOML text).
//! `lgaa-train` writes them (atomically) and resumes from them; `lgaa generate` reads them here
//! without any training code. A directory only counts when it is consistent: its optimizer moments
//! belong to its parameters (same names, shapes and dtypes) and its optimizer step is its training
//! step, so a mixed or half-copied directory is refused (or skipped by [`resolve`]) with the file
//! and tensor named.

use lgaa_tensor::{safetensors, Error, Result, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Everything besides tensors that a resumed run needs to continue bit-identically.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub step: u64,
    pub epoch: u64,
    /// Position inside the epoch's sample order.
    pub cursor: u64,
    pub seed: u64,
    /// The id of the run that wrote it (a fresh run draws one; a resumed run keeps it). Empty in
    /// checkpoints written before runs had ids.
    #[serde(default)]
    pub run_id: String,
    /// The run's config as TOML text.
    pub config: String,
    /// Free-form extras (stage, best validation score, …).
    #[serde(default)]
    pub extra: serde_json::Value,
}

/// A checkpoint's tensors as stored, each an owned copy.
pub struct StoredCheckpoint {
    pub dir: PathBuf,
    /// `params.safetensors`.
    pub params: BTreeMap<String, Tensor>,
    /// `optim.safetensors`' metadata (`step`, `beta1`, `beta2`, `eps`, `weight_decay`).
    pub optim_meta: BTreeMap<String, String>,
    /// AdamW's first and second moments by parameter name.
    pub m: BTreeMap<String, Tensor>,
    pub v: BTreeMap<String, Tensor>,
    pub state: TrainState,
}

fn io(ctx: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> Error {
    let context = ctx.to_string();
    move |source| Error::Io { context, source }
}

/// An owned copy in the tensor's own dtype: loaded tensors are memory-mapped, and a checkpoint
/// directory may be pruned while the run goes on.
fn owned(t: &Tensor) -> Result<Tensor> {
    lgaa_tensor::with_dtype!(t.dtype(), T => Tensor::from_vec(t.to_vec::<T>()?, t.shape()))
}

/// The completed checkpoint directories under `root` (`step-N`, not `step-N.tmp`), oldest first;
/// none when `root` does not exist.
pub fn list(root: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(rd) = std::fs::read_dir(root) else {
        return vec![];
    };
    let mut out = vec![];
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(n) = name
            .strip_prefix("step-")
            .filter(|n| !n.contains('.'))
            .and_then(|n| n.parse::<u64>().ok())
        {
            out.push((n, e.path()));
        }
    }
    out.sort();
    out
}

/// The run id recorded in a checkpoint directory, without loading its tensors (`None` when its
/// `state.json` is missing or unreadable).
pub fn run_id_of(dir: &Path) -> Option<String> {
    let text = std::fs::read(dir.join("state.json")).ok()?;
    let state: TrainState = serde_json::from_slice(&text).ok()?;
    Some(state.run_id)
}

impl StoredCheckpoint {
    /// Reads a checkpoint directory and checks it is consistent (see the module docs).
    pub fn read(dir: &Path) -> Result<StoredCheckpoint> {
        let st = safetensors::load(dir.join("params.safetensors"))?;
        let ot = safetensors::load(dir.join("optim.safetensors"))?;
        let sp = dir.join("state.json");
        let text = std::fs::read(&sp).map_err(io(format!("reading {}", sp.display())))?;
        let state: TrainState = serde_json::from_slice(&text)
            .map_err(|e| Error::file(sp.display(), format!("invalid state: {e}")))?;
        let (mut m, mut v) = (BTreeMap::new(), BTreeMap::new());
        for (k, t) in &ot.tensors {
            if let Some(n) = k.strip_prefix("m.") {
                m.insert(n.to_string(), owned(t)?);
            } else if let Some(n) = k.strip_prefix("v.") {
                v.insert(n.to_string(), owned(t)?);
            }
        }
        let params = st
            .tensors
            .into_iter()
            .map(|(k, t)| Ok((k, owned(&t)?)))
            .collect::<Result<_>>()?;
        let ck = StoredCheckpoint {
            dir: dir.to_path_buf(),
            params,
            optim_meta: ot.metadata.clone(),
            m,
            v,
            state,
        };
        ck.check_consistent()?;
        Ok(ck)
    }

    /// A number from `optim.safetensors`' metadata; an error naming the file and key.
    pub fn optim_number(&self, key: &str) -> Result<f64> {
        self.optim_meta
            .get(key)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| {
                Error::file(
                    self.dir.join("optim.safetensors").display(),
                    format!("missing `{key}` metadata"),
                )
            })
    }

    /// Internal consistency: moments match the stored parameters and the optimizer step is the
    /// training step.
    fn check_consistent(&self) -> Result<()> {
        let ofile = self.dir.join("optim.safetensors");
        for (kind, moments) in [("m", &self.m), ("v", &self.v)] {
            for (n, t) in moments {
                let Some(p) = self.params.get(n) else {
                    return Err(Error::file(
                        ofile.display(),
                        format!("optimizer moment `{kind}.{n}` has no parameter `{n}` in params.safetensors"),
                    ));
                };
                if p.shape() != t.shape() || p.dtype() != t.dtype() {
                    return Err(Error::file(
                        ofile.display(),
                        format!(
                            "optimizer moment `{kind}.{n}` is {:?} {}, its parameter {:?} {}",
                            t.shape(),
                            t.dtype(),
                            p.shape(),
                            p.dtype()
                        ),
                    ));
                }
            }
        }
        if let Some(n) = self.m.keys().find(|n| !self.v.contains_key(*n)) {
            return Err(Error::file(
                ofile.display(),
                format!("optimizer moment `m.{n}` has no `v.{n}`"),
            ));
        }
        if self.m.len() != self.v.len() {
            return Err(Error::file(
                ofile.display(),
                "the first and second moments name different parameters",
            ));
        }
        let step = self.optim_number("step")? as u64;
        if step != self.state.step {
            return Err(Error::file(
                ofile.display(),
                format!(
                    "optimizer step {step} but state.json says training step {}",
                    self.state.step
                ),
            ));
        }
        Ok(())
    }
}

/// The checkpoint directory `path` names: itself when it holds `params.safetensors`, else the
/// newest consistent `step-*` under it or under its `checkpoints/` (as `lgaa-train --resume auto`
/// picks; each one skipped is reported through `warn`). The error says what was looked for.
pub fn resolve(path: &Path, warn: &mut dyn FnMut(String)) -> Result<PathBuf> {
    if !path.is_dir() {
        return Err(Error::file(path.display(), "no such directory"));
    }
    if path.join("params.safetensors").is_file() {
        return Ok(path.to_path_buf());
    }
    for root in [path.to_path_buf(), path.join("checkpoints")] {
        for (_, dir) in list(&root).iter().rev() {
            match StoredCheckpoint::read(dir) {
                Ok(_) => return Ok(dir.clone()),
                Err(e) => warn(format!("skipping {}: {e}", dir.display())),
            }
        }
    }
    Err(Error::file(
        path.display(),
        "not an lgaa-train checkpoint (no params.safetensors, no step-* directories here or in checkpoints/)",
    ))
}
