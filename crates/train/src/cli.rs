//! The `lgaa-train` command line, as a library function so that other tools' tests can train a
//! checkpoint in-process (`lgaa generate`'s CLI test): `lgaa-train --config FILE.toml [--resume
//! auto|DIR] [--set key=value …]` trains LGAA on a G-buffer dataset (creating the synthetic one
//! when the configured root is empty and `data.synth_objects > 0`), with a progress bar, JSON-lines
//! metrics, a loss-curve PNG, validation grids and atomic checkpoints; Ctrl-C finishes the step,
//! writes a checkpoint and exits.

use crate::config::from_toml;
use crate::config_lgaa::TrainConfig;
use crate::lgaa_task::LgaaTask;
use crate::schedule::{Decay, LrSchedule};
use crate::{train, AdamWConfig, Resume, RunConfig, Task};
use lgaa_tensor::{Error, Result};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// `lgaa-train`'s options.
#[derive(clap::Parser, Debug, Clone)]
#[command(
    name = "lgaa-train",
    version = crate::VERSION,
    about = "Train LGAA on a G-buffer dataset (configs/tiny.toml: a built-in synthetic set)",
    after_help = "Ctrl-C finishes the current step, writes a checkpoint and exits; continue with \
                  `--resume auto`. Logs: RUST_LOG=debug for more, RUST_LOG=warn for less."
)]
pub struct TrainArgs {
    /// The run's TOML config (configs/tiny.toml, configs/paper.toml)
    #[arg(long, value_name = "FILE.toml")]
    pub config: PathBuf,
    /// Continue a run: `auto` (the newest consistent checkpoint in run.out_dir) or a checkpoint
    /// directory
    #[arg(long, value_name = "auto|DIR")]
    pub resume: Option<String>,
    /// Move an earlier run in run.out_dir aside (into previous/<UTC time>/) instead of refusing
    #[arg(long)]
    pub overwrite: bool,
    /// Override a config key, e.g. `--set optim.lr=1e-4` (repeatable; unknown keys are refused)
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Print the effective config (the file with every --set applied and every default filled
    /// in) as TOML and exit
    #[arg(long)]
    pub print_config: bool,
}

impl TrainArgs {
    /// The command line these options spell (`lgaa-train --config …`), for a run's records: the
    /// same whether the binary parsed it or a caller of [`run_with`] built the options.
    pub fn command_line(&self) -> Vec<String> {
        let mut c = vec![
            "lgaa-train".to_string(),
            "--config".into(),
            self.config.display().to_string(),
        ];
        if let Some(r) = &self.resume {
            c.extend(["--resume".into(), r.clone()]);
        }
        if self.overwrite {
            c.push("--overwrite".into());
        }
        for s in &self.sets {
            c.extend(["--set".into(), s.clone()]);
        }
        c
    }
}

/// What a resumed `lgaa-train` run may change relative to its checkpoint's config. Safe (logged):
/// how long to run, how often to log, validate and checkpoint, where and on which device, the
/// loader's threads and skip tolerance, the synthetic-set size used only when the set is created.
/// The config's value wins (logged as a warning): the optimizer's hyper-parameters and the loss
/// weights, which change the rest of the run but not what the saved state means. Everything else
/// (model, priors, data root, index, filter, captions, resolution, batch size, augmentation,
/// gradient accumulation, seed, stage) refuses the resume with a key-by-key diff.
pub fn resume_policy() -> crate::config::ResumePolicy {
    let keys = |ks: &[&str]| ks.iter().map(|k| k.to_string()).collect();
    crate::config::ResumePolicy {
        safe: keys(&[
            "run.out_dir",
            "run.epochs",
            "run.max_steps",
            "run.checkpoint_every",
            "run.keep_checkpoints",
            "run.log_every",
            "run.validate_every",
            "run.device",
            "data.workers",
            "data.max_skip_fraction",
            "data.synth_objects",
            "data.synth_resolution",
        ]),
        current_wins: keys(&[
            "optim.lr",
            "optim.min_lr",
            "optim.warmup_steps",
            "optim.decay",
            "optim.beta1",
            "optim.beta2",
            "optim.eps",
            "optim.weight_decay",
            "optim.clip_norm",
            "loss.",
        ]),
        // Configs stored before `data.batch_size` existed trained one object per step.
        defaults: vec![
            ("data.batch_size".into(), toml::Value::Integer(1)),
            // …and before `model.prior_prediction`, with ε-prediction priors.
            (
                "model.prior_prediction".into(),
                toml::Value::String("eps".into()),
            ),
        ],
    }
}

/// Runs `lgaa-train` with `args` (without the program name), as the binary does but returning
/// usage errors instead of exiting (`--help` and `--version` print and return `Ok`).
pub fn run(args: &[String]) -> Result<()> {
    use clap::Parser;
    match TrainArgs::try_parse_from(
        std::iter::once("lgaa-train".to_string()).chain(args.iter().cloned()),
    ) {
        Ok(a) => run_with(&a),
        Err(e) if !e.use_stderr() => {
            print!("{e}");
            Ok(())
        }
        Err(e) => Err(Error::arg("lgaa-train", e.to_string())),
    }
}

/// Runs `lgaa-train` with parsed options.
pub fn run_with(args: &TrainArgs) -> Result<()> {
    let resume = match args.resume.as_deref() {
        None => Resume::No,
        Some("auto") => Resume::Auto,
        Some(d) => Resume::Dir(d.into()),
    };
    let (path, sets, overwrite) = (&args.config, &args.sets, args.overwrite);
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
        context: format!("reading {}", path.display()),
        source: e,
    })?;
    let source = path.display().to_string();
    // A `[prior]` section makes it a prior run (docs/priors.md).
    let is_prior = toml::from_str::<toml::Table>(&text)
        .map(|t| t.contains_key("prior"))
        .unwrap_or(false);
    if is_prior {
        return run_prior(args, &text, &source, resume);
    }
    let (cfg, table) = from_toml::<TrainConfig>(&text, &source, sets)?;
    // The config is stored in every checkpoint: one that cannot be written is an error now, not
    // an unreadable checkpoint later.
    let config_text = toml::to_string(&table).map_err(|e| {
        Error::file(
            &source,
            format!("the config cannot be serialised into the checkpoint: {e}"),
        )
    })?;
    crate::config_lgaa::validate(&cfg, &source)?;
    if args.print_config {
        let text = toml::to_string(&cfg).map_err(|e| {
            Error::file(
                &source,
                format!("the config cannot be written as TOML: {e}"),
            )
        })?;
        print!("{text}");
        return Ok(());
    }
    // Checked before the dataset is touched (a synthetic one may be written next).
    crate::lgaa_task::train_device(&cfg)?;
    // Ctrl-C stops cleanly from here on: during the first-run synthetic set (nothing half-written
    // is left to train on) and after the current step during training.
    let stop = stop_flag();
    let dataset = crate::lgaa_task::open_dataset_with_stop(&cfg, Some(stop.clone()))?;
    let mut log = |m: String| tracing::info!("{m}");
    let mut task = LgaaTask::new(cfg.clone(), dataset, &mut log)?;
    let steps = cfg.run.epochs * task.epoch_len() / cfg.optim.grad_accum.max(1);
    log(format!(
        "{} training objects in batches of {}, {} steps, {} trainable parameters",
        task.num_train_objects(),
        task.batch_size(),
        steps,
        task.num_trainable()
    ));
    let rc = run_config(
        &cfg.run,
        &cfg.optim,
        steps,
        config_text,
        overwrite,
        resume_policy(),
    )?;
    let summary = train(&mut task, &rc, resume, &stop, &mut log)?;
    report(&summary, &rc);
    Ok(())
}

/// The loop's settings from a run's `[run]` and `[optim]` sections.
fn run_config(
    run: &crate::config_lgaa::RunSection,
    optim: &crate::config_lgaa::OptimSection,
    steps: u64,
    config_text: String,
    overwrite: bool,
    resume_policy: crate::config::ResumePolicy,
) -> Result<RunConfig> {
    let decay = match optim.decay.as_str() {
        "cosine" => Decay::Cosine,
        "linear" => Decay::Linear,
        "constant" => Decay::Constant,
        other => return Err(Error::arg("config", format!("optim.decay = `{other}`"))),
    };
    Ok(RunConfig {
        out_dir: PathBuf::from(&run.out_dir),
        steps,
        stop_after: (run.max_steps > 0).then_some(run.max_steps),
        grad_accum: optim.grad_accum,
        clip_norm: (optim.clip_norm > 0.0).then_some(optim.clip_norm),
        schedule: LrSchedule {
            base_lr: optim.lr,
            min_lr: optim.min_lr,
            warmup_steps: optim.warmup_steps,
            total_steps: steps,
            decay,
        },
        adamw: AdamWConfig {
            beta1: optim.beta1,
            beta2: optim.beta2,
            eps: optim.eps,
            weight_decay: optim.weight_decay,
        },
        seed: run.seed,
        checkpoint_every: run.checkpoint_every,
        keep_checkpoints: run.keep_checkpoints,
        log_every: run.log_every,
        validate_every: run.validate_every,
        config_text,
        resume_policy,
        overwrite,
    })
}

/// The closing log line of a run.
fn report(summary: &crate::Summary, rc: &RunConfig) {
    let (first, last) = (
        summary.losses.first().map(|l| l.1),
        summary.losses.last().map(|l| l.1),
    );
    tracing::info!(
        "steps {}–{}{}; loss {} → {}; metrics {}/metrics.jsonl, curve {}/loss.png, TensorBoard {}/tb, checkpoint {}",
        summary.first_step,
        summary.last_step,
        if summary.interrupted { " (interrupted)" } else { "" },
        first.map(|v| format!("{v:.4}")).unwrap_or("-".into()),
        last.map(|v| format!("{v:.4}")).unwrap_or("-".into()),
        rc.out_dir.display(),
        rc.out_dir.display(),
        rc.out_dir.display(),
        summary.last_checkpoint.as_ref().map(|p| p.display().to_string()).unwrap_or("-".into())
    );
}

/// Ctrl-C stops after the current step from here on (a second one is not caught specially).
fn stop_flag() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let _ = ctrlc::set_handler(move || {
        tracing::info!("stopping (Ctrl-C)…");
        s.store(true, Ordering::SeqCst);
    });
    stop
}

/// A prior run (`[prior]` in the config; docs/priors.md): trains the configured network of the
/// prior set and writes `prior.safetensors` and `prior.json` into `run.out_dir` at the end.
fn run_prior(args: &TrainArgs, text: &str, source: &str, resume: Resume) -> Result<()> {
    use crate::config_prior::PriorConfig;
    let (cfg, table) = from_toml::<PriorConfig>(text, source, &args.sets)?;
    let config_text = toml::to_string(&table).map_err(|e| {
        Error::file(
            source,
            format!("the config cannot be serialised into the checkpoint: {e}"),
        )
    })?;
    crate::config_prior::validate(&cfg, source)?;
    if args.print_config {
        let text = toml::to_string(&cfg).map_err(|e| {
            Error::file(source, format!("the config cannot be written as TOML: {e}"))
        })?;
        print!("{text}");
        return Ok(());
    }
    if cfg.run.device != "cpu" {
        return Err(Error::file(
            source,
            format!(
                "run.device = `{}`: prior training runs on the CPU",
                cfg.run.device
            ),
        ));
    }
    let stop = stop_flag();
    let dataset = crate::lgaa_task::open_data(&cfg.data, cfg.run.seed, 1, Some(stop.clone()))?;
    let mut log = |m: String| tracing::info!("{m}");
    let mut task = crate::prior_task::PriorTask::new(cfg.clone(), dataset, &mut log)?;
    let steps = cfg.run.epochs * task.epoch_len() / cfg.optim.grad_accum.max(1);
    log(format!(
        "prior training ({}): {} training objects in batches of {}, {} steps, {} trainable parameters",
        task.kind.name(),
        task.num_train_objects(),
        cfg.data.batch_size,
        steps,
        task.num_trainable()
    ));
    // Prior configs have had every key but `prior.export_dtype` (added later, f32 before; it does
    // not change what a checkpoint holds) and `prior.train_text_tower` (false before).
    let mut policy = crate::config::ResumePolicy {
        defaults: vec![
            (
                "prior.export_dtype".into(),
                toml::Value::String("f32".into()),
            ),
            ("prior.train_text_tower".into(), toml::Value::Boolean(false)),
        ],
        ..resume_policy()
    };
    policy.safe.push("prior.export_dtype".into());
    let rc = run_config(
        &cfg.run,
        &cfg.optim,
        steps,
        config_text.clone(),
        args.overwrite,
        policy,
    )?;
    let summary = train(&mut task, &rc, resume, &stop, &mut log)?;
    report(&summary, &rc);
    crate::prior_task::export_prior_set(
        &mut task,
        &rc.out_dir,
        &config_text,
        &args.command_line(),
        summary.last_step,
        &mut log,
    )?;
    Ok(())
}
