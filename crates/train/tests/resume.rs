//! Stopping and resuming reproduces an uninterrupted run bit for bit, through the same loop
//! `lgaa-train` uses; corrupt checkpoints are skipped; Ctrl-C (the stop flag) checkpoints and exits.

use lgaa_autodiff::Var;
use lgaa_tensor::{DType, Device, Result, Tensor};
use lgaa_train::schedule::{Decay, LrSchedule};
use lgaa_train::{train, AdamWConfig, LossParts, Resume, RunConfig, Task};
use std::sync::atomic::AtomicBool;

/// A two-layer MLP regression with per-step input noise (so the run depends on step-keyed RNG).
struct Mlp {
    w1: Var,
    w2: Var,
    x: Tensor,
    y: Tensor,
}

impl Mlp {
    fn new() -> Mlp {
        let r = |s, shape: &[usize], std| {
            Tensor::randn(s, 0.0, std, shape, DType::F32, &Device::Cpu).unwrap()
        };
        let x = r(1, &[32, 8], 1.0);
        let y = x.matmul(&r(2, &[8, 2], 1.0)).unwrap().sin().unwrap();
        Mlp {
            w1: Var::param(r(3, &[8, 16], 0.3)),
            w2: Var::param(r(4, &[16, 2], 0.3)),
            x,
            y,
        }
    }
}

impl Task for Mlp {
    fn params(&self) -> Vec<(String, Var)> {
        vec![
            ("w1".into(), self.w1.clone()),
            ("w2".into(), self.w2.clone()),
        ]
    }
    fn set_params(&mut self, p: &[(String, Tensor)]) -> Result<()> {
        for (n, t) in p {
            match n.as_str() {
                "w1" => self.w1.set_value(t.clone())?,
                _ => self.w2.set_value(t.clone())?,
            }
        }
        Ok(())
    }
    fn epoch_len(&self) -> u64 {
        8
    }
    fn loss(&mut self, epoch: u64, index: u64, step: u64) -> Result<(Var, LossParts)> {
        // Each sample is a block of 4 rows, visited in an epoch-dependent order.
        let order = (index + epoch * 3) % 8;
        let x = self.x.narrow(0, order as usize * 4, 4)?;
        let noise = Tensor::randn(1000 + step, 0.0, 0.01, x.shape(), DType::F32, &Device::Cpu)?;
        let x = Var::constant(x.add(&noise)?);
        let y = Var::constant(self.y.narrow(0, order as usize * 4, 4)?);
        let pred = x.matmul(&self.w1)?.tanh()?.matmul(&self.w2)?;
        let d = pred.sub(&y)?;
        Ok((d.mul(&d)?.mean_all()?, vec![]))
    }
}

fn config(dir: &std::path::Path, steps: u64) -> RunConfig {
    RunConfig {
        out_dir: dir.to_path_buf(),
        steps,
        stop_after: None,
        grad_accum: 2,
        clip_norm: Some(1.0),
        schedule: LrSchedule {
            base_lr: 3e-2,
            min_lr: 1e-3,
            warmup_steps: 3,
            total_steps: steps,
            decay: Decay::Cosine,
        },
        adamw: AdamWConfig::default(),
        seed: 7,
        checkpoint_every: 5,
        keep_checkpoints: 2,
        log_every: 5,
        validate_every: 0,
        config_text: String::new(),
        resume_policy: Default::default(),
        overwrite: false,
    }
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("lgaa-resume-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn resume_reproduces_the_uninterrupted_run_exactly() {
    let never = AtomicBool::new(false);
    let (a, b) = (tmp("a"), tmp("b"));
    let full = train(
        &mut Mlp::new(),
        &config(&a, 20),
        Resume::No,
        &never,
        &mut |_| {},
    )
    .unwrap();
    // First half, then a fresh process-equivalent (new task object) resumes from the checkpoint.
    let mut first_cfg = config(&b, 20);
    first_cfg.checkpoint_every = 10;
    let stop_at_10 = AtomicBool::new(false);
    let mut t = Mlp::new();
    let mut losses = vec![];
    // Run 10 steps by setting the stop flag after step 10 via a 10-step config sharing the schedule.
    let mut half = first_cfg.clone();
    half.steps = 10;
    half.schedule.total_steps = 20;
    losses.extend(
        train(&mut t, &half, Resume::No, &stop_at_10, &mut |_| {})
            .unwrap()
            .losses,
    );
    let second = train(
        &mut Mlp::new(),
        &first_cfg,
        Resume::Auto,
        &never,
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(second.first_step, 10);
    losses.extend(second.losses);
    assert_eq!(full.losses.len(), 20);
    for ((s1, l1), (s2, l2)) in full.losses.iter().zip(&losses) {
        assert_eq!(s1, s2);
        assert_eq!(
            l1.to_bits(),
            l2.to_bits(),
            "step {s1}: {l1} vs resumed {l2}"
        );
    }
    assert!(
        full.losses[19].1 < full.losses[0].1 * 0.5,
        "loss did not fall: {:?}",
        full.losses
    );
    // The loss curve and metrics exist; metrics has exactly one line per step.
    assert!(b.join("loss.png").exists());
    let lines = std::fs::read_to_string(b.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(lines, 20);
    std::fs::remove_dir_all(&a).ok();
    std::fs::remove_dir_all(&b).ok();
}

#[test]
fn corrupt_checkpoints_are_skipped_and_stop_flag_checkpoints() {
    let d = tmp("c");
    let stop = AtomicBool::new(true);
    // The stop flag is already set: one step runs, a checkpoint is written, the run ends cleanly.
    let s = train(
        &mut Mlp::new(),
        &config(&d, 20),
        Resume::No,
        &stop,
        &mut |_| {},
    )
    .unwrap();
    assert!(s.interrupted && s.last_step == 1);
    let never = AtomicBool::new(false);
    let mut cfg = config(&d, 12);
    cfg.schedule.total_steps = 20;
    train(&mut Mlp::new(), &cfg, Resume::Auto, &never, &mut |_| {}).unwrap();
    // Corrupt the newest checkpoint (step 12): resume falls back to step 10 with a warning.
    std::fs::write(
        d.join("checkpoints/step-00000012/params.safetensors"),
        b"garbage",
    )
    .unwrap();
    let mut warnings = vec![];
    let mut cfg2 = config(&d, 14);
    cfg2.schedule.total_steps = 20;
    let r = train(&mut Mlp::new(), &cfg2, Resume::Auto, &never, &mut |w| {
        warnings.push(w)
    })
    .unwrap();
    assert_eq!(r.first_step, 10);
    assert!(
        warnings.iter().any(
            |w| w.contains("skipping corrupt or inconsistent checkpoint")
                && w.contains("step-00000012")
        ),
        "{warnings:?}"
    );
    // An incompatible checkpoint (other parameter names) is a clear error.
    struct Other(Mlp);
    impl Task for Other {
        fn params(&self) -> Vec<(String, Var)> {
            vec![("encoder.w".into(), self.0.w1.clone())]
        }
        fn set_params(&mut self, _: &[(String, Tensor)]) -> Result<()> {
            Ok(())
        }
        fn epoch_len(&self) -> u64 {
            8
        }
        fn loss(&mut self, e: u64, i: u64, s: u64) -> Result<(Var, LossParts)> {
            self.0.loss(e, i, s)
        }
    }
    let e = train(
        &mut Other(Mlp::new()),
        &cfg2,
        Resume::Auto,
        &never,
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("encoder.w") && e.contains("incompatible"), "{e}");
    std::fs::remove_dir_all(&d).ok();
}

/// A computation that reports `Error::Retry` (as the wgpu rasterizer does when its guessed pair
/// capacity was short) is recomputed from the same samples before anything is updated: the run's
/// losses equal those of a run that never retried, bit for bit, and the step logs `retries`.
#[test]
fn a_retried_step_reproduces_the_run_and_is_logged() {
    /// The MLP whose second sample of step 4 fails once with a retry (grad_accum is 2).
    struct Flaky(Mlp, bool);
    impl Task for Flaky {
        fn params(&self) -> Vec<(String, Var)> {
            self.0.params()
        }
        fn set_params(&mut self, p: &[(String, Tensor)]) -> Result<()> {
            self.0.set_params(p)
        }
        fn epoch_len(&self) -> u64 {
            self.0.epoch_len()
        }
        fn loss(&mut self, e: u64, i: u64, s: u64) -> Result<(Var, LossParts)> {
            if s == 3 && i % 2 == 1 && !self.1 {
                self.1 = true;
                return Err(lgaa_tensor::Error::Retry {
                    op: "test",
                    details: "a short guess".into(),
                });
            }
            self.0.loss(e, i, s)
        }
    }
    let never = AtomicBool::new(false);
    let (a, b) = (tmp("plain"), tmp("retried"));
    let plain = train(
        &mut Mlp::new(),
        &config(&a, 8),
        Resume::No,
        &never,
        &mut |_| {},
    )
    .unwrap();
    let mut log = vec![];
    let mut flaky = Flaky(Mlp::new(), false);
    let retried = train(&mut flaky, &config(&b, 8), Resume::No, &never, &mut |w| {
        log.push(w)
    })
    .unwrap();
    assert!(flaky.1, "the retry never happened");
    assert_eq!(plain.losses, retried.losses);
    assert!(
        log.iter()
            .any(|w| w.contains("step 4") && w.contains("recomputing")),
        "{log:?}"
    );
    let metrics = std::fs::read_to_string(b.join("metrics.jsonl")).unwrap();
    let step4: serde_json::Value = serde_json::from_str(metrics.lines().nth(3).unwrap()).unwrap();
    assert_eq!(step4["step"], 4);
    assert_eq!(step4["retries"], 1, "{step4}");
}

/// Completed checkpoint step numbers under `dir/checkpoints`.
fn steps_in(dir: &std::path::Path) -> Vec<u64> {
    lgaa_train::CheckpointStore::new(dir.join("checkpoints"), 1)
        .list()
        .unwrap()
        .into_iter()
        .map(|(s, _)| s)
        .collect()
}

/// A fresh run never deletes or shadows an earlier run in its directory: it refuses, naming the
/// directory and both ways on; `--overwrite` moves the earlier run aside intact; and pruning
/// removes only the current run's checkpoints, so a later run's own Ctrl-C checkpoint survives
/// next to an older run's later-numbered ones.
#[test]
fn a_fresh_run_never_deletes_or_shadows_an_earlier_run() {
    let never = AtomicBool::new(false);
    let d = tmp("fresh");
    let cfg = config(&d, 20);
    train(&mut Mlp::new(), &cfg, Resume::No, &never, &mut |_| {}).unwrap();
    assert_eq!(steps_in(&d), vec![15, 20]);
    let before = std::fs::read(d.join("checkpoints/step-00000020/params.safetensors")).unwrap();
    let e = train(&mut Mlp::new(), &cfg, Resume::No, &never, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&d.display().to_string())
            && e.contains("--resume auto")
            && e.contains("--overwrite")
            && e.contains("step 20"),
        "{e}"
    );
    assert_eq!(steps_in(&d), vec![15, 20], "the refusal touched nothing");
    // A run that died before its first checkpoint still left metrics: refused as well.
    let m = tmp("metrics-only");
    std::fs::create_dir_all(&m).unwrap();
    std::fs::write(m.join("metrics.jsonl"), "{\"step\": 1, \"loss\": 1.0}\n").unwrap();
    assert!(train(
        &mut Mlp::new(),
        &config(&m, 3),
        Resume::No,
        &never,
        &mut |_| {}
    )
    .is_err());

    // --overwrite: the earlier run moves into previous/<time>/ byte for byte; the new one starts
    // at step 0 and its Ctrl-C checkpoint (step 1) is the only one in checkpoints/.
    let mut over = config(&d, 20);
    over.overwrite = true;
    let mut logs = vec![];
    let stop = AtomicBool::new(true);
    let s = train(&mut Mlp::new(), &over, Resume::No, &stop, &mut |l| {
        logs.push(l)
    })
    .unwrap();
    assert!(s.interrupted && s.first_step == 0 && s.last_step == 1);
    assert_eq!(steps_in(&d), vec![1]);
    let prev: Vec<_> = std::fs::read_dir(d.join("previous"))
        .unwrap()
        .flatten()
        .collect();
    assert_eq!(prev.len(), 1, "one dated folder");
    let old = prev[0].path();
    assert_eq!(steps_in(&old), vec![15, 20]);
    assert_eq!(
        std::fs::read(old.join("checkpoints/step-00000020/params.safetensors")).unwrap(),
        before
    );
    assert_eq!(
        std::fs::read_to_string(old.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count(),
        20
    );
    assert!(
        logs.iter().any(|l| l.contains("moved the earlier run")),
        "{logs:?}"
    );

    // Pruning is per run: an older run's step-30 checkpoint copied in stays, and `keep` (2)
    // applies to this run's own checkpoints only.
    let foreign = d.join("checkpoints/step-00000030");
    copy_dir(&old.join("checkpoints/step-00000020"), &foreign);
    let mut state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(foreign.join("state.json")).unwrap()).unwrap();
    state["run_id"] = "another-run".into();
    std::fs::write(foreign.join("state.json"), state.to_string()).unwrap();
    let mut cont = config(&d, 20);
    cont.stop_after = Some(16);
    let r = train(
        &mut Mlp::new(),
        &cont,
        Resume::Dir(d.join("checkpoints/step-00000001")),
        &never,
        &mut |_| {},
    )
    .unwrap();
    assert_eq!((r.first_step, r.last_step), (1, 16));
    assert_eq!(
        steps_in(&d),
        vec![15, 16, 30],
        "this run keeps 2; the other run's is untouched"
    );
    for dir in [d, m] {
        std::fs::remove_dir_all(dir).ok();
    }
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

/// Optimizer moments that do not belong to the parameters are an error naming the file and the
/// tensor; `--resume auto` skips such a checkpoint for the previous consistent one.
#[test]
fn inconsistent_optimizer_moments_are_refused_by_name() {
    let never = AtomicBool::new(false);
    let d = tmp("moments");
    train(
        &mut Mlp::new(),
        &config(&d, 10),
        Resume::No,
        &never,
        &mut |_| {},
    )
    .unwrap();
    let newest = d.join("checkpoints/step-00000010");
    // Replace the optimizer file with one whose `m.w2` has the wrong shape.
    let optim = newest.join("optim.safetensors");
    let st = lgaa_tensor::safetensors::load(&optim).unwrap();
    let mut tensors: Vec<(String, Tensor)> = st
        .tensors
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                Tensor::from_vec(v.to_vec::<f32>().unwrap(), v.shape()).unwrap(),
            )
        })
        .collect();
    for (k, v) in tensors.iter_mut() {
        if k == "m.w2" {
            *v = Tensor::zeros(&[2, 16], DType::F32, &Device::Cpu).unwrap();
        }
    }
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    lgaa_tensor::safetensors::save(&optim, &refs, &st.metadata).unwrap();
    let Err(e) = lgaa_train::CheckpointStore::load(&newest) else {
        panic!("an inconsistent checkpoint loaded");
    };
    let e = e.to_string();
    assert!(
        e.contains("optim.safetensors") && e.contains("m.w2") && e.contains("[2, 16]"),
        "{e}"
    );
    let mut warnings = vec![];
    let r = train(
        &mut Mlp::new(),
        &config(&d, 10),
        Resume::Auto,
        &never,
        &mut |w| warnings.push(w),
    )
    .unwrap();
    assert_eq!(
        r.first_step, 5,
        "resumed from the consistent step-5 checkpoint"
    );
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("inconsistent") && w.contains("m.w2")),
        "{warnings:?}"
    );
    // A moment for a parameter the model lacks (here: a model whose parameter is named
    // differently but shaped alike) is refused by name when loading into that model.
    let ck = lgaa_train::CheckpointStore::load(&d.join("checkpoints/step-00000010")).unwrap();
    let w1 = Tensor::zeros(&[8, 16], DType::F32, &Device::Cpu).unwrap();
    let w2 = Tensor::zeros(&[16, 2], DType::F32, &Device::Cpu).unwrap();
    assert!(ck
        .check_against(&[("w1".into(), &w1), ("w2".into(), &w2)])
        .is_ok());
    let wrong = Tensor::zeros(&[16, 3], DType::F32, &Device::Cpu).unwrap();
    let e = ck
        .check_against(&[("w1".into(), &w1), ("w2".into(), &wrong)])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("params.safetensors") && e.contains("`w2`") && e.contains("[16, 3]"),
        "{e}"
    );
    let e = ck
        .check_against(&[("w1".into(), &w1)])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("optim.safetensors") && e.contains("w2") && e.contains("no parameter"),
        "{e}"
    );
    std::fs::remove_dir_all(&d).ok();
}

/// Resume compares the stored config with the current one: a key that changes what the state
/// means refuses with a key-by-key diff, a safe key is logged, and the optimizer's settings are the
/// current config's (logged), not the checkpoint's.
#[test]
fn resume_checks_the_config_and_uses_the_current_optimizer_settings() {
    let never = AtomicBool::new(false);
    let d = tmp("policy");
    let policy = lgaa_train::config::ResumePolicy {
        safe: vec!["run.max_steps".into()],
        current_wins: vec!["optim.".into()],
        defaults: vec![],
    };
    let with = |text: &str, steps| {
        let mut c = config(&d, steps);
        c.config_text = text.to_string();
        c.resume_policy = policy.clone();
        c
    };
    let base = "[run]\nmax_steps = 5\nseed = 7\n[optim]\nbeta2 = 0.999\n";
    let mut first = with(base, 20);
    first.stop_after = Some(5);
    train(&mut Mlp::new(), &first, Resume::No, &never, &mut |_| {}).unwrap();
    let e = train(
        &mut Mlp::new(),
        &with(
            "[run]\nmax_steps = 5\nseed = 8\n[optim]\nbeta2 = 0.999\n",
            20,
        ),
        Resume::Auto,
        &never,
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("run.seed: checkpoint 7 → config 8") && e.contains("state.json"),
        "{e}"
    );
    // Safe and optimizer changes go through; the AdamW settings are the config's.
    let mut next = with(
        "[run]\nmax_steps = 8\nseed = 7\n[optim]\nbeta2 = 0.99\n",
        20,
    );
    next.adamw.beta2 = 0.99;
    next.stop_after = Some(6);
    let mut logs = vec![];
    train(&mut Mlp::new(), &next, Resume::Auto, &never, &mut |l| {
        logs.push(l)
    })
    .unwrap();
    assert!(
        logs.iter()
            .any(|l| l.contains("run.max_steps: checkpoint 5 → config 8")),
        "{logs:?}"
    );
    assert!(
        logs.iter().any(|l| l.contains("WARNING optim.beta2")),
        "{logs:?}"
    );
    assert!(
        logs.iter().any(|l| l.contains("AdamW settings")),
        "{logs:?}"
    );
    let ck = lgaa_train::CheckpointStore::load(&d.join("checkpoints/step-00000006")).unwrap();
    assert_eq!(
        ck.optim.config.beta2, 0.99,
        "the step after resume used the config's beta2"
    );
    std::fs::remove_dir_all(&d).ok();
}
