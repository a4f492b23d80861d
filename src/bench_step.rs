//! `lgaa bench step [--config FILE] [--runs N] [--device cpu|wgpu] [--only step|prior]
//! [--set key=value …]`: the training step, one JSON object per case (`{"case", "device",
//! "batch", …}`), the median of `--runs` after a warm-up (`--only` runs one of the two cases):
//!
//! - `lgaa_step_<config>`: one full `lgaa-train` step of the config on a batch of
//!   `data.batch_size` objects (sample → frozen priors →
//!   Wrapper/Switcher → decoder → 2DGS render of 8 views → every loss → backward → AdamW → parameter
//!   install), with `step_ms` and `peak_bytes` (the tensor allocator's peak above the level before
//!   the step);
//! - `prior_<config>_fwd_bwd`: the geometry prior alone at the step's shapes (`data.batch_size`
//!   objects of 4 views, the latent
//!   size `image_size / f` — 16² for tiny, whose VAE has f = 2 — and 77 context tokens), forward
//!   under no-grad (`fwd_ms`) and forward + backward to its input with frozen weights
//!   (`fwd_bwd_ms`) — what the Wrapper's gradient passes through.
//!
//! `lgaa_step_*` also gives `trainable`, the number of trainable parameters. `--device wgpu`
//! (the same as `--set run.device="wgpu"`) runs both on the wgpu device, each timed run ending
//! with a device synchronisation; there `device_peak_bytes` is the most GPU memory the buffer pool
//! held during a step (live plus cached buffers, parameters and optimizer state included), and
//! `peak_bytes` still counts host memory.
//! With `LGAA_WGPU_PROFILE=1` on wgpu, one `kernel_<config>` line per kernel follows the step:
//! its calls and milliseconds per step and its share of the kernels' time (each dispatch then runs
//! alone, so the step itself is slower than without).
//! `tests/reference/bench_step_torch.py` prints both cases for a PyTorch twin in float32 (the whole
//! step built from the functional references, the same trainable parameter count; its docstring
//! lists what differs); `scripts/bench-vs-torch step` puts them side by side.

use lgaa_autodiff::Var;
use lgaa_tensor::{memory, DType, Device, Tensor};
use lgaa_train::config::from_toml;
use lgaa_train::config_lgaa::TrainConfig;
use lgaa_train::lgaa_task::{open_dataset, LgaaTask};
use lgaa_train::{AdamW, AdamWConfig, Task};
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

pub fn main(args: &crate::bench::BenchArgs) -> Result<(), String> {
    if args.case.is_some() {
        return Err("--case is an option of `lgaa bench ops|losses|render`".into());
    }
    let config = args
        .config
        .clone()
        .unwrap_or_else(|| "configs/tiny.toml".to_string());
    let runs = args.runs.map_or(5, |r| r as usize);
    let mut sets = args.sets.clone();
    if let Some(d) = &args.device {
        sets.push(format!("run.device=\"{d}\""));
    }
    let only = args.only.clone();
    let runs = runs.max(1);
    let text = std::fs::read_to_string(&config).map_err(|e| format!("{config}: {e}"))?;
    let (cfg, _) = from_toml::<TrainConfig>(&text, &config, &sets).map_err(|e| e.to_string())?;
    let name = cfg.model.config.clone();
    let err = |e: lgaa_tensor::Error| e.to_string();
    let dataset = open_dataset(&cfg).map_err(err)?;
    let mut task =
        LgaaTask::new(cfg.clone(), dataset, &mut |m| tracing::info!("{m}")).map_err(err)?;
    let device = task.device().clone();
    let dev_name = if device.is_cpu() { "cpu" } else { "wgpu" };
    if only.as_deref() == Some("prior") {
        return prior(&task, &name, runs).map_err(err);
    }
    let mut opt = AdamW::new(AdamWConfig::default());
    let mut step = |i: u64| -> lgaa_tensor::Result<(f64, usize, u64)> {
        let base = memory::current_bytes();
        memory::reset_peak();
        pool_reset(&device);
        let t0 = Instant::now();
        memory::trace("before the step");
        let (loss, _) = task.loss(0, i % task.epoch_len(), i)?;
        memory::trace("after the losses");
        let grads = loss.backward()?;
        memory::trace("after backward");
        let mut params = task.params();
        opt.step(&mut params, &grads, cfg.optim.lr)?;
        drop(grads);
        let vals: Vec<(String, Tensor)> = params
            .into_iter()
            .map(|(n, v)| (n, v.into_value()))
            .collect();
        task.set_params(&vals)?;
        crate::bench::sync(&device)?;
        Ok((
            t0.elapsed().as_secs_f64() * 1e3,
            memory::peak_bytes().saturating_sub(base),
            pool_peak(&device),
        ))
    };
    // On wgpu the rasterizer sizes its pair buffers from a guess, as in lgaa-train; a step whose
    // guess was short reports `Error::Retry` at its synchronisation and is timed again (the
    // benchmark does not care that its parameters moved on a mis-sized render).
    let mut timed = |i: u64| loop {
        match step(i) {
            Err(e) if e.is_retry() => tracing::info!("{e}; timing that step again"),
            r => break r,
        }
    };
    timed(0).map_err(err)?;
    if let Device::Wgpu(d) = &device {
        d.reset_profile();
    }
    let (mut times, mut peak, mut dev_peak) = (vec![], 0, 0);
    for i in 0..runs {
        let (ms, p, d) = timed(1 + i as u64).map_err(err)?;
        times.push(ms);
        peak = peak.max(p);
        dev_peak = dev_peak.max(d);
    }
    let mut rec = serde_json::json!({"case": format!("lgaa_step_{name}"), "device": dev_name,
        "resolution": cfg.data.resolution, "batch": task.batch_size(), "trainable": task.num_trainable(),
        "step_ms": median(times), "peak_bytes": peak});
    if !device.is_cpu() {
        rec["device_peak_bytes"] = serde_json::json!(dev_peak);
    }
    println!("{rec}");
    if let Some(kernels) = match &device {
        Device::Wgpu(d) => d.profile(),
        Device::Cpu => None,
    } {
        let total: f64 = kernels.iter().map(|k| k.seconds).sum();
        for k in kernels {
            println!(
                "{}",
                serde_json::json!({"case": format!("kernel_{name}"), "device": dev_name,
                    "kernel": k.kernel, "calls_per_step": k.calls as f64 / runs as f64,
                    "ms_per_step": k.seconds * 1e3 / runs as f64, "share": k.seconds / total})
            );
        }
    }
    if only.is_none() {
        prior(&task, &name, runs).map_err(err)?;
    }
    Ok(())
}

/// Restarts the wgpu buffer pool's peak tracking from what it holds now.
fn pool_reset(device: &Device) {
    if let Device::Wgpu(d) = device {
        d.reset_peak();
    }
}

/// The wgpu buffer pool's peak since [`pool_reset`] (0 on the CPU).
fn pool_peak(device: &Device) -> u64 {
    match device {
        Device::Cpu => 0,
        Device::Wgpu(d) => d.memory_stats().peak_bytes,
    }
}

/// The geometry prior at the step's shapes (`data.batch_size` objects of 4 views), on the task's
/// device.
fn prior(task: &LgaaTask, name: &str, runs: usize) -> lgaa_tensor::Result<()> {
    let unet = &task.model().geometry_prior;
    let device = task.device();
    let c = &task.model_cfg.prior;
    let (views, hw) = (task.model_cfg.num_views, task.model_cfg.latent_size());
    let (b, v) = (task.batch_size(), task.batch_size() * views);
    let x = Tensor::randn(
        1,
        0.0,
        1.0,
        &[v, c.in_channels, hw, hw],
        DType::F32,
        &Device::Cpu,
    )?;
    let ctx = Tensor::randn(
        2,
        0.0,
        1.0,
        &[v, 77, c.context_dim],
        DType::F32,
        &Device::Cpu,
    )?;
    let cam = Tensor::randn(3, 0.0, 1.0, &[v, 16], DType::F32, &Device::Cpu)?;
    let t = Tensor::from_vec(vec![500.0f32; v], &[v])?;
    let (x, ctx, cam) = (
        x.to_device(device)?,
        ctx.to_device(device)?,
        cam.to_device(device)?,
    );
    let (ctx, cam) = (Var::constant(ctx), Var::constant(cam));
    let time = |f: &mut dyn FnMut() -> lgaa_tensor::Result<()>| -> lgaa_tensor::Result<f64> {
        f()?;
        let mut ts = vec![];
        for _ in 0..runs {
            let t0 = Instant::now();
            f()?;
            crate::bench::sync(device)?;
            ts.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        Ok(median(ts))
    };
    let fwd = time(&mut || {
        lgaa_autodiff::no_grad(|| {
            unet.forward(&Var::constant(x.clone()), &t, Some(&ctx), Some(&cam), views)
        })
        .map(|_| ())
    })?;
    let fwd_bwd = time(&mut || {
        let xv = Var::param(x.clone());
        let out = unet.forward(&xv, &t, Some(&ctx), Some(&cam), views)?;
        out.out.sum_all()?.backward().map(|_| ())
    })?;
    println!(
        "{}",
        serde_json::json!({"case": format!("prior_{name}_fwd_bwd"),
            "device": if device.is_cpu() { "cpu" } else { "wgpu" }, "batch": b, "views": views,
            "latent": hw,
            "fwd_ms": fwd, "fwd_bwd_ms": fwd_bwd})
    );
    Ok(())
}
