//! Checkpoints: trainable parameters, optimizer state, step/epoch, RNG and data-order state and the
//! config, as `params.safetensors` + `optim.safetensors` + `state.json` in `step-NNNNNNNN/`.
//! Written atomically — into `step-NNNNNNNN.tmp/`, synced, then renamed — so a crash leaves either
//! the previous set or the new one, never half a checkpoint. Every checkpoint records the id of the
//! run that wrote it, and pruning (the last `keep` are kept) only ever removes the current run's.
//!
//! A checkpoint is checked when it loads (`lgaa_models::run_checkpoint`, the read-only side that
//! `lgaa generate` uses too): its optimizer moments must belong to its parameters (same names,
//! shapes and dtypes) and its optimizer step must be its training step, so a mixed or half-copied
//! directory is refused (or skipped by [`CheckpointStore::latest`]) with the file and tensor named.

use crate::optim::AdamW;
use lgaa_tensor::{safetensors, Error, Result, Tensor};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use lgaa_models::run_checkpoint::StoredCheckpoint;
pub use lgaa_models::run_checkpoint::{run_id_of, TrainState};

pub struct Checkpoint {
    pub dir: PathBuf,
    pub params: BTreeMap<String, Tensor>,
    pub optim: AdamW,
    pub state: TrainState,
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
        Ok(lgaa_models::run_checkpoint::list(&self.root))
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

    /// Reads and checks a checkpoint directory ([`StoredCheckpoint::read`]) and rebuilds its
    /// optimizer.
    pub fn load(dir: &Path) -> Result<Checkpoint> {
        let ck = StoredCheckpoint::read(dir)?;
        let mut optim = AdamW::new(crate::optim::AdamWConfig {
            beta1: ck.optim_number("beta1")?,
            beta2: ck.optim_number("beta2")?,
            eps: ck.optim_number("eps")?,
            weight_decay: ck.optim_number("weight_decay")?,
        });
        optim.step = ck.optim_number("step")? as u64;
        optim.m = ck.m;
        optim.v = ck.v;
        Ok(Checkpoint {
            dir: ck.dir,
            params: ck.params,
            optim,
            state: ck.state,
        })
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
