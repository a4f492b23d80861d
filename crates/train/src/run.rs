//! The training loop, generic over a [`Task`] (what to compute) so that the loop itself — data
//! order, gradient accumulation, clipping, schedule, optimizer, checkpoints, resume, logging,
//! Ctrl-C — is one piece of code, tested for exact resume on a small task and used by `lgaa-train`.
//!
//! Determinism: every random choice of a step derives from `(seed, step)` or `(seed, epoch,
//! index)`, and the checkpoint stores the step, epoch and position in the epoch, so a run stopped
//! and resumed reproduces the uninterrupted run's losses bit for bit on CPU.

use crate::checkpoint::{new_run_id, CheckpointStore, TrainState};
use crate::config::ResumePolicy;
use crate::curve::{plot_training_curves, Curves};
use crate::optim::{clip_grad_norm_deferred, AdamW, AdamWConfig};
use crate::schedule::LrSchedule;
use crate::tensorboard::EventWriter;
use lgaa_autodiff::{Gradients, Var};
use lgaa_progress::Progress;
use lgaa_tensor::{Error, Result, Tensor};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

/// What a run trains.
pub trait Task {
    /// The trainable parameters by name (values are read; identities receive the gradients).
    fn params(&self) -> Vec<(String, Var)>;
    /// Install new parameter values (after an optimizer step or when resuming).
    fn set_params(&mut self, params: &[(String, Tensor)]) -> Result<()>;
    /// Number of samples (or batches, for a task that batches them) in an epoch.
    fn epoch_len(&self) -> u64;
    /// The loss of sample (or batch) `index` of `epoch` at optimizer step `step` (a pure function of these and
    /// the parameters), plus named parts to log, left unread on the loss's device (the loop reads
    /// every logged scalar of a step at once).
    fn loss(&mut self, epoch: u64, index: u64, step: u64) -> Result<(Var, LossParts)>;
    /// What the task must carry across a resume besides its parameters, as of data position
    /// (`epoch`, `cursor`) (e.g. the loader's skip count in the current epoch); stored in every
    /// checkpoint and handed back to [`Task::restore_state`]. Default: nothing.
    fn state(&self, _epoch: u64, _cursor: u64) -> serde_json::Value {
        serde_json::Value::Null
    }
    /// Restores what [`Task::state`] stored (`Null` for a checkpoint without task state).
    fn restore_state(&mut self, _state: &serde_json::Value) -> Result<()> {
        Ok(())
    }
    /// Validation at `step`; may write images into `dir`. Default: nothing.
    fn validate(&mut self, _step: u64, _dir: &std::path::Path) -> Result<BTreeMap<String, f64>> {
        Ok(BTreeMap::new())
    }
}

/// Named parts of a loss to log: one-element tensors, possibly on a device and not yet read.
pub type LossParts = Vec<(String, Tensor)>;

/// The values of one-element tensors. CPU tensors are read directly; device tensors are gathered
/// into one buffer and read back once (one device-to-host transfer however many there are).
pub fn read_scalars(ts: &[Tensor]) -> Result<Vec<f64>> {
    let Some(dev) = ts.iter().map(|t| t.device().clone()).find(|d| !d.is_cpu()) else {
        return ts.iter().map(|t| t.to_scalar_f64()).collect();
    };
    let mut flat = Vec::with_capacity(ts.len());
    for t in ts {
        if t.numel() != 1 {
            return Err(Error::arg(
                "read_scalars",
                format!(
                    "a logged scalar has shape {:?}, expected one element",
                    t.shape()
                ),
            ));
        }
        flat.push(
            t.to_dtype(lgaa_tensor::DType::F32)?
                .to_device(&dev)?
                .reshape(&[1])?,
        );
    }
    Tensor::cat(&flat.iter().collect::<Vec<_>>(), 0)?.to_vec_f64()
}

#[derive(Clone, Debug)]
pub struct RunConfig {
    pub out_dir: PathBuf,
    pub steps: u64,
    /// Stop after this many steps in total (the schedule still spans `steps`); `None` = `steps`.
    pub stop_after: Option<u64>,
    pub grad_accum: u64,
    pub clip_norm: Option<f64>,
    pub schedule: LrSchedule,
    pub adamw: AdamWConfig,
    pub seed: u64,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    pub log_every: u64,
    pub validate_every: u64,
    /// The run's config (TOML), stored in every checkpoint.
    pub config_text: String,
    /// What a resumed run's config may change relative to the stored one.
    pub resume_policy: ResumePolicy,
    /// A fresh run in an `out_dir` holding an earlier run moves that run aside (into
    /// `out_dir/previous/<UTC time>/`) instead of refusing.
    pub overwrite: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Resume {
    No,
    /// The newest valid checkpoint under `out_dir/checkpoints`, if any.
    Auto,
    Dir(PathBuf),
}

#[derive(Clone, Debug)]
pub struct Summary {
    pub first_step: u64,
    pub last_step: u64,
    /// (step, loss) of every step this invocation ran.
    pub losses: Vec<(u64, f64)>,
    pub interrupted: bool,
    pub last_checkpoint: Option<PathBuf>,
}

fn io(ctx: String) -> impl FnOnce(std::io::Error) -> Error {
    move |source| Error::Io {
        context: ctx,
        source,
    }
}

pub fn train<T: Task>(
    task: &mut T,
    cfg: &RunConfig,
    resume: Resume,
    stop: &AtomicBool,
    log: &mut dyn FnMut(String),
) -> Result<Summary> {
    if cfg.steps == 0 || cfg.grad_accum == 0 || task.epoch_len() == 0 {
        return Err(Error::arg(
            "train",
            format!(
                "steps {}, grad_accum {}, epoch of {} samples: all must be positive",
                cfg.steps,
                cfg.grad_accum,
                task.epoch_len()
            ),
        ));
    }
    std::fs::create_dir_all(&cfg.out_dir)
        .map_err(io(format!("creating {}", cfg.out_dir.display())))?;
    let store = CheckpointStore::new(cfg.out_dir.join("checkpoints"), cfg.keep_checkpoints);
    let mut opt = AdamW::new(cfg.adamw);
    let (mut step, mut epoch, mut cursor) = (0u64, 0u64, 0u64);
    let ckpt = match &resume {
        Resume::No => None,
        Resume::Auto => store.latest(&mut |w| log(w))?,
        Resume::Dir(d) => Some(CheckpointStore::load(d)?),
    };
    let run_id = if let Some(c) = ckpt {
        let params = task.params();
        let refs: Vec<(String, &Tensor)> =
            params.iter().map(|(n, v)| (n.clone(), v.value())).collect();
        c.check_against(&refs)?;
        if c.state.seed != cfg.seed {
            return Err(Error::file(
                c.dir.display(),
                format!(
                    "checkpoint was trained with seed {}, config says {}",
                    c.state.seed, cfg.seed
                ),
            ));
        }
        cfg.resume_policy.check(
            &c.state.config,
            &cfg.config_text,
            &c.dir.join("state.json").display().to_string(),
            log,
        )?;
        let vals: Vec<(String, Tensor)> = refs
            .iter()
            .map(|(n, _)| (n.clone(), c.params[n].clone()))
            .collect();
        task.set_params(&vals)?;
        task.restore_state(&c.state.extra["task"])?;
        // The run's optimizer hyper-parameters are the config's, never silently the checkpoint's.
        if c.optim.config != cfg.adamw {
            log(format!(
                "resume: WARNING the checkpoint's AdamW settings {:?} differ from the config's {:?}: using the config's",
                c.optim.config, cfg.adamw
            ));
        }
        opt = c.optim;
        opt.config = cfg.adamw;
        (step, epoch, cursor) = (c.state.step, c.state.epoch, c.state.cursor);
        log(format!("resumed from {} at step {step}", c.dir.display()));
        if c.state.run_id.is_empty() {
            new_run_id()
        } else {
            c.state.run_id
        }
    } else {
        set_aside_earlier_run(cfg, &store, log)?;
        new_run_id()
    };
    let first_step = step;
    let metrics_path = cfg.out_dir.join("metrics.jsonl");
    // Keep only the records up to the step we start from: a crash after logging but before its
    // checkpoint must not leave duplicate steps behind.
    let kept: Vec<String> = std::fs::read_to_string(&metrics_path)
        .unwrap_or_default()
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&metrics_path, kept.concat())
        .map_err(io(format!("writing {}", metrics_path.display())))?;
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io(format!("opening {}", metrics_path.display())))?;
    let mut history: Vec<serde_json::Value> = read_history(&metrics_path, step);
    // TensorBoard: a new event file per invocation; a resumed run first marks where it continues,
    // so that steps an interrupted run logged after its checkpoint are dropped there too.
    let mut tb = EventWriter::create(&cfg.out_dir.join("tb"))?;
    if first_step > 0 {
        tb.session_start(first_step + 1)?;
    }
    let mut progress = Progress::new("train", cfg.steps).with_position(step);
    let mut losses = vec![];
    let mut last_checkpoint = None;
    let save = |task: &T, opt: &AdamW, step, epoch, cursor| -> Result<PathBuf> {
        let params = task.params();
        let refs: Vec<(String, &Tensor)> =
            params.iter().map(|(n, v)| (n.clone(), v.value())).collect();
        let state = TrainState {
            step,
            epoch,
            cursor,
            seed: cfg.seed,
            run_id: run_id.clone(),
            config: cfg.config_text.clone(),
            extra: serde_json::json!({ "task": task.state(epoch, cursor) }),
        };
        store.save(&refs, opt, &state)
    };
    let mut interrupted = false;
    let end = cfg.stop_after.map_or(cfg.steps, |s| s.min(cfg.steps));
    while step < end {
        let reads_before = lgaa_tensor::Device::readbacks();
        let splits_before = lgaa_tensor::Device::split_ops();
        let params = task.params();
        // The step's samples, backward, clipping and its one read of the logged scalars; a
        // computation that ran on a corrected guess (`Error::Retry`, e.g. the wgpu rasterizer's
        // pair capacity) runs again from the same samples before anything is updated.
        let start = (epoch, cursor);
        let mut retries = 0u32;
        let (grads, pending, values) = loop {
            (epoch, cursor) = start;
            match attempt_step(task, &params, cfg, step, &mut epoch, &mut cursor) {
                Ok(r) => break r,
                Err(e) if e.is_retry() && retries < 3 => {
                    retries += 1;
                    log(format!("step {}: {e}; recomputing it", step + 1));
                }
                Err(e) => return Err(e),
            }
        };
        let lr = cfg.schedule.lr(step);
        let mut named = params;
        opt.step(&mut named, &grads, lr)?;
        drop(grads);
        // A non-finite loss or norm stops the run before the new parameters are installed or
        // saved.
        let mut read = values.into_iter();
        let mut total = 0.0;
        let mut parts: BTreeMap<String, f64> = BTreeMap::new();
        for (e, c, _, p) in &pending {
            let l = read.next().unwrap_or(f64::NAN);
            if !l.is_finite() {
                return Err(Error::arg(
                    "train",
                    format!("loss is {l} at step {step} (epoch {e}, sample {c})"),
                ));
            }
            total += l / cfg.grad_accum as f64;
            for (k, _) in p {
                *parts.entry(k.clone()).or_default() +=
                    read.next().unwrap_or(f64::NAN) / cfg.grad_accum as f64;
            }
        }
        let gnorm = read.next().unwrap_or(f64::NAN);
        if !gnorm.is_finite() {
            return Err(Error::arg(
                "clip_grad_norm",
                format!("gradient norm is {gnorm} at step {step}"),
            ));
        }
        let vals: Vec<(String, Tensor)> = named
            .into_iter()
            .map(|(n, v)| (n, v.into_value()))
            .collect();
        task.set_params(&vals)?;
        // Device-to-host reads of the step (logged for device runs: the logged scalars and what
        // the kernels need, e.g. the rasterizer's intersection count).
        let reads = lgaa_tensor::Device::readbacks() - reads_before;
        // Ops that ran in chunks past the device's per-binding limit.
        let splits = lgaa_tensor::Device::split_ops() - splits_before;
        step += 1;
        losses.push((step, total));
        let mut rec = serde_json::json!({"step": step, "epoch": epoch, "loss": total, "lr": lr, "grad_norm": gnorm});
        for (k, v) in &parts {
            rec[k] = serde_json::json!(v);
        }
        if reads > 0 {
            rec["device_reads"] = serde_json::json!(reads);
        }
        if retries > 0 {
            rec["retries"] = serde_json::json!(retries);
        }
        if splits > 0 {
            rec["split_ops"] = serde_json::json!(splits);
        }
        let mut val_images = vec![];
        if cfg.validate_every > 0 && step % cfg.validate_every == 0 {
            let vdir = cfg.out_dir.join("val").join(format!("step-{step:08}"));
            std::fs::create_dir_all(&vdir).map_err(io(format!("creating {}", vdir.display())))?;
            for (k, v) in task.validate(step, &vdir)? {
                rec[format!("val_{k}")] = serde_json::json!(v);
            }
            val_images = png_files(&vdir)?;
        }
        writeln!(metrics, "{rec}").map_err(io(format!("writing {}", metrics_path.display())))?;
        // Every number metrics.jsonl records, under its key, and the validation images.
        tb.scalars(step, &tensorboard_scalars(&rec))?;
        for p in &val_images {
            let stem = p
                .file_stem()
                .map(|s| s.to_string_lossy())
                .unwrap_or_default();
            tb.png_file(&format!("val/{stem}"), step, p)?;
        }
        tb.flush()?;
        history.push(rec);
        progress.inc(1, &format!("loss {total:.4} lr {lr:.2e}"));
        if cfg.log_every > 0 && (step % cfg.log_every == 0 || step == cfg.steps) {
            plot_training_curves(&cfg.out_dir.join("loss.png"), &curves(&history), 960, 600)?;
        }
        let stopping = stop.load(Ordering::SeqCst);
        if (cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0) || step == end || stopping
        {
            last_checkpoint = Some(save(task, &opt, step, epoch, cursor)?);
        }
        if stopping {
            interrupted = true;
            log(format!("interrupted: checkpoint written at step {step}"));
            break;
        }
    }
    progress.finish("");
    Ok(Summary {
        first_step,
        last_step: step,
        losses,
        interrupted,
        last_checkpoint,
    })
}

/// What a run leaves in its `out_dir` besides the checkpoints.
const RUN_OUTPUTS: [&str; 5] = ["checkpoints", "metrics.jsonl", "loss.png", "val", "tb"];

/// Before a fresh run (nothing resumed): an `out_dir` that holds an earlier run's checkpoints or
/// metrics is refused, or with `overwrite` that run is moved into `out_dir/previous/<UTC time>/`.
/// Nothing is ever deleted, and the new run can then neither prune nor shadow the old one.
fn set_aside_earlier_run(
    cfg: &RunConfig,
    store: &CheckpointStore,
    log: &mut dyn FnMut(String),
) -> Result<()> {
    let checkpoints = store.list()?;
    let metrics = cfg.out_dir.join("metrics.jsonl");
    let logged = std::fs::read_to_string(&metrics)
        .map(|t| t.lines().any(|l| !l.trim().is_empty()))
        .unwrap_or(false);
    if checkpoints.is_empty() && !logged {
        return Ok(());
    }
    let what = match checkpoints.last() {
        Some((s, _)) => format!("{} checkpoints (the newest at step {s})", checkpoints.len()),
        None => format!("the metrics of an earlier run ({})", metrics.display()),
    };
    if !cfg.overwrite {
        return Err(Error::file(
            cfg.out_dir.display(),
            format!(
                "this run directory already holds {what}: continue that run with `--resume auto`, \
                 or pass `--overwrite` to move it aside into {}/previous/ (nothing is deleted)",
                cfg.out_dir.display()
            ),
        ));
    }
    let base = cfg.out_dir.join("previous").join(utc_stamp());
    let mut dest = base.clone();
    for n in 2.. {
        if !dest.exists() {
            break;
        }
        dest = PathBuf::from(format!("{}-{n}", base.display()));
    }
    std::fs::create_dir_all(&dest).map_err(io(format!("creating {}", dest.display())))?;
    for name in RUN_OUTPUTS {
        let from = cfg.out_dir.join(name);
        if from.exists() {
            let to = dest.join(name);
            std::fs::rename(&from, &to).map_err(io(format!(
                "moving {} to {}",
                from.display(),
                to.display()
            )))?;
        }
    }
    log(format!(
        "--overwrite: moved the earlier run ({what}) into {}",
        dest.display()
    ));
    Ok(())
}

/// The current UTC time as `YYYYMMDD-HHMMSS` (days to the civil calendar by Howard Hinnant's
/// algorithm; no time-zone database needed).
fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Per accumulated sample of a step: its epoch, its index, its loss and its parts (unread).
type Pending = Vec<(u64, u64, Tensor, LossParts)>;

/// One try at step `step`'s computation from data position (`epoch`, `cursor`), which it
/// advances: every accumulated sample's loss and backward, the clipping, and the step's logged
/// scalars read at once (the losses, their parts, then the gradient norm).
fn attempt_step<T: Task>(
    task: &mut T,
    params: &[(String, Var)],
    cfg: &RunConfig,
    step: u64,
    epoch: &mut u64,
    cursor: &mut u64,
) -> Result<(Gradients, Pending, Vec<f64>)> {
    let mut grads = Gradients::default();
    let mut pending = vec![];
    for _ in 0..cfg.grad_accum {
        let (loss, p) = task.loss(*epoch, *cursor, step)?;
        pending.push((*epoch, *cursor, loss.value().clone(), p));
        loss.scale(1.0 / cfg.grad_accum as f64)?
            .backward_into(&mut grads)?;
        *cursor += 1;
        if *cursor == task.epoch_len() {
            (*epoch, *cursor) = (*epoch + 1, 0);
        }
    }
    let gnorm =
        clip_grad_norm_deferred(params, &mut grads, cfg.clip_norm.unwrap_or(f64::INFINITY))?;
    let mut scalars = vec![];
    for (_, _, l, p) in &pending {
        scalars.push(l.clone());
        scalars.extend(p.iter().map(|(_, t)| t.clone()));
    }
    scalars.push(gnorm);
    let values = read_scalars(&scalars)?;
    Ok((grads, pending, values))
}

/// The records already in the metrics file up to step `upto` (the curves of a resumed run).
fn read_history(path: &std::path::Path, upto: u64) -> Vec<serde_json::Value> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return vec![];
    };
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["step"].as_u64().is_some_and(|s| s <= upto))
        .collect()
}

/// Keys of a metrics record that are not loss parts (the parts are whatever the task names).
const NOT_PARTS: [&str; 8] = [
    "step",
    "epoch",
    "loss",
    "lr",
    "grad_norm",
    "device_reads",
    "retries",
    "split_ops",
];

/// The curves of `loss.png` from the metrics records: the total, each part, each `val_*` metric.
fn curves(history: &[serde_json::Value]) -> Curves {
    let mut c = Curves::default();
    let mut parts: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    let mut val: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for r in history {
        let (Some(step), Some(obj)) = (r["step"].as_u64(), r.as_object()) else {
            continue;
        };
        let x = step as f64;
        for (k, v) in obj {
            let Some(v) = v.as_f64() else { continue };
            if k == "loss" {
                c.total.push((x, v));
            } else if let Some(m) = k.strip_prefix("val_") {
                val.entry(m.to_string()).or_default().push((x, v));
            } else if !NOT_PARTS.contains(&k.as_str()) {
                parts.entry(k.clone()).or_default().push((x, v));
            }
        }
    }
    c.parts = parts.into_iter().collect();
    c.validation = val.into_iter().collect();
    c
}

/// Every number of a metrics record but its step, as TensorBoard scalars under the same keys.
fn tensorboard_scalars(rec: &serde_json::Value) -> Vec<(String, f64)> {
    rec.as_object()
        .map(|o| {
            o.iter()
                .filter(|(k, _)| k.as_str() != "step")
                .filter_map(|(k, v)| Some((k.clone(), v.as_f64()?)))
                .collect()
        })
        .unwrap_or_default()
}

/// The PNG files of a validation folder, in name order.
fn png_files(dir: &std::path::Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(format!("reading {}", dir.display())))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    v.sort();
    Ok(v)
}
