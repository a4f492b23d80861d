//! Checkpoints: trainable parameters, optimizer state, step/epoch, RNG and data-order state and the
//! config, as `params.safetensors` + `optim.safetensors` + `state.json` in `step-NNNNNNNN/`.
//! Written atomically — into `step-NNNNNNNN.tmp/`, synced, then renamed — so a crash leaves either
//! the previous set or the new one, never half a checkpoint. Every checkpoint records the id of the
//! run that wrote it, and pruning (the last `keep` are kept) only ever removes the current run's.
//!
//! A checkpoint is checked when it loads: its optimizer moments must belong to its parameters (same
//! names, shapes and dtypes) and its optimizer step must be its training step, so a mixed or
//! half-copied directory is refused (or skipped by [`CheckpointStore::latest`]) with the file and
//! tensor named.

use crate::optim::AdamW;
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

pub struct Checkpoint {
    pub dir: PathBuf,
    pub params: BTreeMap<String, Tensor>,
    pub optim: AdamW,
    pub state: TrainState,
}

/// An owned copy in the tensor's own dtype: loaded tensors are memory-mapped, and a checkpoint
/// directory may be pruned while the run goes on.
fn owned(t: &Tensor) -> Result<Tensor> {
    lgaa_tensor::with_dtype!(t.dtype(), T => Tensor::from_vec(t.to_vec::<T>()?, t.shape()))
}

pub struct CheckpointStore {
    root: PathBuf,
    keep: usize,
}

/// A new run id: the wall-clock time and the process id, in hex (unique enough to tell runs that
/// share an output directory apart; it is never used as randomness).
pub fn new_run_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("{:x}-{:x}", nanos as u64, std::process::id())
}

/// The run id recorded in a checkpoint directory, without loading its tensors (`None` when its
/// `state.json` is missing or unreadable).
pub fn run_id_of(dir: &Path) -> Option<String> {
    let text = std::fs::read(dir.join("state.json")).ok()?;
    let state: TrainState = serde_json::from_slice(&text).ok()?;
    Some(state.run_id)
}

impl Checkpoint {
    /// Checks the checkpoint against the parameters of the model it is loaded into: every
    /// parameter present with the same shape and dtype, and no optimizer moment for a parameter
    /// the model does not have. Errors name the checkpoint file and the tensor.
    pub fn check_against(&self, params: &[(String, &Tensor)]) -> Result<()> {
        let pfile = self.dir.join("params.safetensors");
        let missing: Vec<&String> = params
            .iter()
            .map(|(n, _)| n)
            .filter(|n| !self.params.contains_key(*n))
            .collect();
        if !missing.is_empty() {
            return Err(Error::file(
                self.dir.display(),
                format!("checkpoint lacks parameters {missing:?}: incompatible with this model"),
            ));
        }
        for (n, t) in params {
            let c = &self.params[n];
            if c.shape() != t.shape() || c.dtype() != t.dtype() {
                return Err(Error::file(
                    pfile.display(),
                    format!(
                        "parameter `{n}` is {:?} {} in the checkpoint, {:?} {} in this model: incompatible",
                        c.shape(),
                        c.dtype(),
                        t.shape(),
                        t.dtype()
                    ),
                ));
            }
        }
        let ofile = self.dir.join("optim.safetensors");
        let known: std::collections::BTreeSet<&str> =
            params.iter().map(|(n, _)| n.as_str()).collect();
        for (kind, moments) in [("m", &self.optim.m), ("v", &self.optim.v)] {
            if let Some(n) = moments.keys().find(|n| !known.contains(n.as_str())) {
                return Err(Error::file(
                    ofile.display(),
                    format!("optimizer moment `{kind}.{n}` belongs to no parameter of this model"),
                ));
            }
        }
        Ok(())
    }

    /// Internal consistency: moments match the stored parameters and the optimizer step is the
    /// training step.
    fn check_consistent(&self) -> Result<()> {
        let ofile = self.dir.join("optim.safetensors");
        for (kind, moments) in [("m", &self.optim.m), ("v", &self.optim.v)] {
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
        if let Some(n) = self.optim.m.keys().find(|n| !self.optim.v.contains_key(*n)) {
            return Err(Error::file(
                ofile.display(),
                format!("optimizer moment `m.{n}` has no `v.{n}`"),
            ));
        }
        if self.optim.m.len() != self.optim.v.len() {
            return Err(Error::file(
                ofile.display(),
                "the first and second moments name different parameters",
            ));
        }
        if self.optim.step != self.state.step {
            return Err(Error::file(
                ofile.display(),
                format!(
                    "optimizer step {} but state.json says training step {}",
                    self.optim.step, self.state.step
                ),
            ));
        }
        Ok(())
    }
}

fn io(ctx: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> Error {
    let context = ctx.to_string();
    move |source| Error::Io { context, source }
}

impl CheckpointStore {
    /// A store keeping the newest `keep` checkpoints of a run (`keep` ≥ 1; the run config checks
    /// it, and 0 here is treated as 1 rather than deleting every checkpoint).
    pub fn new(root: impl Into<PathBuf>, keep: usize) -> Self {
        CheckpointStore {
            root: root.into(),
            keep: keep.max(1),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn save(
        &self,
        params: &[(String, &Tensor)],
        optim: &AdamW,
        state: &TrainState,
    ) -> Result<PathBuf> {
        std::fs::create_dir_all(&self.root)
            .map_err(io(format!("creating {}", self.root.display())))?;
        let name = format!("step-{:08}", state.step);
        let tmp = self.root.join(format!("{name}.tmp"));
        let dst = self.root.join(&name);
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(format!("removing {}", tmp.display())))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(format!("creating {}", tmp.display())))?;
        let refs: Vec<(&str, &Tensor)> = params.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        safetensors::save(tmp.join("params.safetensors"), &refs, &BTreeMap::new())?;
        let mut ot: Vec<(String, &Tensor)> = vec![];
        for (k, v) in &optim.m {
            ot.push((format!("m.{k}"), v));
        }
        for (k, v) in &optim.v {
            ot.push((format!("v.{k}"), v));
        }
        let orefs: Vec<(&str, &Tensor)> = ot.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        let c = optim.config;
        let meta: BTreeMap<String, String> = [
            ("step", optim.step.to_string()),
            ("beta1", c.beta1.to_string()),
            ("beta2", c.beta2.to_string()),
            ("eps", c.eps.to_string()),
            ("weight_decay", c.weight_decay.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        safetensors::save(tmp.join("optim.safetensors"), &orefs, &meta)?;
        let json = serde_json::to_vec_pretty(state)
            .map_err(|e| Error::arg("checkpoint", e.to_string()))?;
        let sp = tmp.join("state.json");
        std::fs::write(&sp, json).map_err(io(format!("writing {}", sp.display())))?;
        std::fs::File::open(&sp)
            .and_then(|f| f.sync_all())
            .map_err(io(format!("syncing {}", sp.display())))?;
        if dst.exists() {
            std::fs::remove_dir_all(&dst).map_err(io(format!("replacing {}", dst.display())))?;
        }
        std::fs::rename(&tmp, &dst).map_err(io(format!(
            "renaming {} to {}",
            tmp.display(),
            dst.display()
        )))?;
        self.prune(&state.run_id)?;
        Ok(dst)
    }

    /// Completed checkpoint directories, oldest first.
    pub fn list(&self) -> Result<Vec<(u64, PathBuf)>> {
        let Ok(rd) = std::fs::read_dir(&self.root) else {
            return Ok(vec![]);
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
        Ok(out)
    }

    /// Removes the oldest checkpoints of run `run_id` beyond the newest `keep`; checkpoints of
    /// any other run (or of unknown run) are never touched.
    fn prune(&self, run_id: &str) -> Result<()> {
        let mine: Vec<PathBuf> = self
            .list()?
            .into_iter()
            .map(|(_, p)| p)
            .filter(|p| run_id_of(p).as_deref() == Some(run_id))
            .collect();
        if mine.len() > self.keep {
            for p in &mine[..mine.len() - self.keep] {
                std::fs::remove_dir_all(p).map_err(io(format!("removing {}", p.display())))?;
            }
        }
        Ok(())
    }

    pub fn load(dir: &Path) -> Result<Checkpoint> {
        let st = safetensors::load(dir.join("params.safetensors"))?;
        let ot = safetensors::load(dir.join("optim.safetensors"))?;
        let sp = dir.join("state.json");
        let text = std::fs::read(&sp).map_err(io(format!("reading {}", sp.display())))?;
        let state: TrainState = serde_json::from_slice(&text)
            .map_err(|e| Error::file(sp.display(), format!("invalid state: {e}")))?;
        let num = |k: &str| -> Result<f64> {
            ot.metadata
                .get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| {
                    Error::file(
                        dir.join("optim.safetensors").display(),
                        format!("missing `{k}` metadata"),
                    )
                })
        };
        let mut optim = AdamW::new(crate::optim::AdamWConfig {
            beta1: num("beta1")?,
            beta2: num("beta2")?,
            eps: num("eps")?,
            weight_decay: num("weight_decay")?,
        });
        optim.step = num("step")? as u64;
        for (k, v) in ot.tensors {
            let v = owned(&v)?;
            if let Some(n) = k.strip_prefix("m.") {
                optim.m.insert(n.to_string(), v);
            } else if let Some(n) = k.strip_prefix("v.") {
                optim.v.insert(n.to_string(), v);
            }
        }
        let params = st
            .tensors
            .into_iter()
            .map(|(k, v)| Ok((k, owned(&v)?)))
            .collect::<Result<_>>()?;
        let ck = Checkpoint {
            dir: dir.to_path_buf(),
            params,
            optim,
            state,
        };
        ck.check_consistent()?;
        Ok(ck)
    }

    /// The newest checkpoint that loads and is consistent; corrupt or inconsistent ones are
    /// skipped with a warning through `warn`.
    pub fn latest(&self, warn: &mut dyn FnMut(String)) -> Result<Option<Checkpoint>> {
        for (_, dir) in self.list()?.into_iter().rev() {
            match Self::load(&dir) {
                Ok(c) => return Ok(Some(c)),
                Err(e) => warn(format!(
                    "skipping corrupt or inconsistent checkpoint {}: {e}",
                    dir.display()
                )),
            }
        }
        Ok(None)
    }
}
