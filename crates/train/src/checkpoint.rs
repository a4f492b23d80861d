//! Checkpoints: trainable parameters, optimizer state, step/epoch, RNG and data-order state and the
//! config, as `params.safetensors` + `optim.safetensors` + `state.json` in `step-NNNNNNNN/`.
//! Written atomically — into `step-NNNNNNNN.tmp/`, synced, then renamed — so a crash leaves either
//! the previous set or the new one, never half a checkpoint. The last `keep` are kept.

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

fn io(ctx: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> Error {
    let context = ctx.to_string();
    move |source| Error::Io { context, source }
}

impl CheckpointStore {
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
        self.prune()?;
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

    fn prune(&self) -> Result<()> {
        let all = self.list()?;
        if all.len() > self.keep {
            for (_, p) in &all[..all.len() - self.keep] {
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
        Ok(Checkpoint {
            dir: dir.to_path_buf(),
            params,
            optim,
            state,
        })
    }

    /// The newest checkpoint that loads; corrupt ones are skipped with a warning through `warn`.
    pub fn latest(&self, warn: &mut dyn FnMut(String)) -> Result<Option<Checkpoint>> {
        for (_, dir) in self.list()?.into_iter().rev() {
            match Self::load(&dir) {
                Ok(c) => return Ok(Some(c)),
                Err(e) => warn(format!(
                    "skipping corrupt checkpoint {}: {e}",
                    dir.display()
                )),
            }
        }
        Ok(None)
    }
}
