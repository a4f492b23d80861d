//! `lgaa bench ops|losses`: one JSON object per line, `{"case", "device", "fwd_ms", "fwd_bwd_ms",
//! "gflops"}`, the median of several runs after a warm-up, on 2 threads unless `RAYON_NUM_THREADS`
//! says otherwise. `--device wgpu` runs every suite (ops, losses, render) on the wgpu device, each
//! timed run ending with a device synchronisation; a case that cannot run there prints
//! `{"case", "device", "error"}` instead. Memory figures count CPU allocations only.
//! `tests/reference/bench_torch.py` prints the same cases for PyTorch; `scripts/bench-vs-torch`
//! puts them side by side. forward+backward is `sum(op(x)·u).backward()` on both sides.

use lgaa_autodiff::Var;
use lgaa_tensor::{DType, Device, Tensor};
use std::time::Instant;

type Build = Box<dyn Fn() -> lgaa_tensor::Result<(Vec<Var>, Fwd)>>;

struct Case {
    name: String,
    /// Forward floating-point operations (for GFLOP/s); 0 when not meaningful.
    flops: f64,
    build: Build,
}

fn randn(seed: u64, shape: &[usize]) -> lgaa_tensor::Result<Tensor> {
    Tensor::randn(seed, 0.0, 1.0, shape, DType::F32, &Device::Cpu)
}

type Fwd = Box<dyn Fn(&[Var]) -> lgaa_tensor::Result<Var>>;

fn case(
    name: String,
    flops: f64,
    build: impl Fn() -> lgaa_tensor::Result<(Vec<Var>, Fwd)> + 'static,
) -> Case {
    Case {
        name,
        flops,
        build: Box::new(build),
    }
}

/// The cases of a suite; the names and shapes match `tests/reference/bench_torch.py`.
fn cases(suite: &str) -> Result<Vec<Case>, String> {
    let mut v = vec![];
    match suite {
        "ops" => {
            for n in [256usize, 1024, 2048] {
                v.push(case(
                    format!("matmul_{n}"),
                    2.0 * (n * n * n) as f64,
                    move || {
                        let xs = vec![
                            Var::param(randn(1, &[n, n])?),
                            Var::param(randn(2, &[n, n])?),
                        ];
                        Ok((xs, Box::new(|x: &[Var]| x[0].matmul(&x[1])) as Fwd))
                    },
                ));
            }
            for (b, c, h) in [
                (4usize, 320usize, 32usize),
                (4, 640, 16),
                (4, 1280, 8),
                (4, 128, 256),
                (4, 512, 64),
            ] {
                let flops = 2.0 * (b * c * h * h * c * 9) as f64;
                v.push(case(format!("conv3x3_{b}x{c}x{h}"), flops, move || {
                    let w = randn(4, &[c, c, 3, 3])?.scale(0.02)?;
                    let xs = vec![
                        Var::param(randn(3, &[b, c, h, h])?),
                        Var::param(w),
                        Var::param(randn(5, &[c])?),
                    ];
                    let p = lgaa_tensor::Conv2dParams {
                        padding: (1, 1),
                        ..Default::default()
                    };
                    Ok((
                        xs,
                        Box::new(move |x: &[Var]| x[0].conv2d(&x[1], Some(&x[2]), p)) as Fwd,
                    ))
                }));
            }
            v.push(case("group_norm_4x320x32".into(), 0.0, || {
                let xs = vec![
                    Var::param(randn(10, &[4, 320, 32, 32])?),
                    Var::param(randn(11, &[320])?),
                    Var::param(randn(12, &[320])?),
                ];
                Ok((
                    xs,
                    Box::new(|x: &[Var]| x[0].group_norm(32, Some(&x[1]), Some(&x[2]), 1e-5))
                        as Fwd,
                ))
            }));
            v.push(case(
                "attention_1x5x4096x64".into(),
                4.0 * 5.0 * 4096.0 * 4096.0 * 64.0,
                || {
                    let xs = (0..3)
                        .map(|i| randn(20 + i, &[1, 5, 4096, 64]).map(Var::param))
                        .collect::<lgaa_tensor::Result<Vec<_>>>()?;
                    Ok((
                        xs,
                        Box::new(|x: &[Var]| Var::sdpa(&x[0], &x[1], &x[2], 0.125, false)) as Fwd,
                    ))
                },
            ));
        }
        "losses" => {
            let shape = [8usize, 3, 256, 256];
            v.push(case("ssim_8x3x256".into(), 0.0, move || {
                let xs = vec![
                    Var::param(Tensor::rand(6, 0.0, 1.0, &shape, DType::F32, &Device::Cpu)?),
                    Var::constant(Tensor::rand(7, 0.0, 1.0, &shape, DType::F32, &Device::Cpu)?),
                ];
                Ok((
                    xs,
                    Box::new(|x: &[Var]| {
                        lgaa_losses::ssim_loss(&x[0], &x[1], lgaa_losses::SsimVariant::Kornia)
                    }) as Fwd,
                ))
            }));
            v.push(case("lpips_vgg_8x3x256".into(), 0.0, move || {
                let dir = lgaa_weights::default_weights_dir();
                let m = lgaa_losses::lpips::Lpips::load(
                    dir.join(lgaa_losses::lpips::Trunk::Vgg16.file_name()),
                    lgaa_losses::lpips::Trunk::Vgg16,
                )?;
                let xs = vec![
                    Var::param(Tensor::rand(
                        8,
                        -1.0,
                        1.0,
                        &shape,
                        DType::F32,
                        &Device::Cpu,
                    )?),
                    Var::constant(Tensor::rand(
                        9,
                        -1.0,
                        1.0,
                        &shape,
                        DType::F32,
                        &Device::Cpu,
                    )?),
                ];
                // The weights follow the inputs to their device once (the first, untimed call).
                let on_device = std::cell::OnceCell::new();
                Ok((
                    xs,
                    Box::new(move |x: &[Var]| {
                        if on_device.get().is_none() {
                            let _ = on_device.set(m.to_device(x[0].value().device())?);
                        }
                        let m = on_device.get().ok_or_else(|| {
                            lgaa_tensor::Error::arg(
                                "lpips",
                                "weights not moved (internal invariant)",
                            )
                        })?;
                        m.distance(&x[0], &x[1])
                    }) as Fwd,
                ))
            }));
        }
        other => {
            return Err(format!(
                "unknown benchmark `{other}` (available: ops, losses, render)"
            ))
        }
    }
    Ok(v)
}

pub(crate) fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    xs[xs.len() / 2]
}

fn time(runs: usize, mut f: impl FnMut() -> lgaa_tensor::Result<()>) -> lgaa_tensor::Result<f64> {
    f()?; // warm-up
    let mut ts = vec![];
    for _ in 0..runs {
        let t = Instant::now();
        f()?;
        ts.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(ts))
}

/// The options every suite takes.
pub struct Options {
    pub runs: usize,
    pub only: Option<String>,
    /// `--device cpu|wgpu` (default cpu): where the inputs live and the kernels run.
    pub device: Device,
}

/// `lgaa bench`'s options (`--config`, `--set` and `--only` are `step`'s, `--case` the others').
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// The suite: engine ops, losses, the 2DGS renderer, the training step, file reading (io) or
    /// `lgaa mesh` (mesh), or the refinement's lighting models compared (mesh-light)
    #[arg(value_name = "SUITE", value_parser = ["ops", "losses", "render", "step", "io", "mesh", "mesh-light"])]
    pub suite: String,
    /// Timed runs after the warm-up (the median is printed; default: 5, render 3)
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub runs: Option<u64>,
    /// Only the cases whose name contains this (ops, losses, render); mesh: sphere, cube or capsule
    #[arg(long, value_name = "NAME")]
    pub case: Option<String>,
    /// Where the inputs live and the kernels run (default cpu; for step, the config's run.device)
    #[arg(long, value_name = "cpu|wgpu", value_parser = ["cpu", "wgpu"])]
    pub device: Option<String>,
    /// step: the run config; mesh: the mesh config (default configs/mesh-tiny.toml)
    #[arg(long, value_name = "FILE.toml")]
    pub config: Option<String>,
    /// step: a config override (repeatable)
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// step: time only the step or only the geometry prior
    #[arg(long, value_name = "step|prior", value_parser = ["step", "prior"])]
    pub only: Option<String>,
    /// mesh: after the run, write the TSDF's inputs (views.safetensors, NNN.json), the cleaned
    /// TSDF mesh (clean.ply), a dense SDF grid and our stage seconds (bench.json) into DIR, for
    /// tests/reference/bench_mesh_ref.py
    #[arg(long, value_name = "DIR")]
    pub dump: Option<std::path::PathBuf>,
}

/// `--runs N`, `--case SUBSTRING` and `--device cpu|wgpu` of every suite but `step`; also pins
/// the pool to 2 threads unless `RAYON_NUM_THREADS` says otherwise.
pub fn options(args: &BenchArgs, default_runs: usize) -> Result<Options, String> {
    for (given, flag) in [
        (args.config.is_some(), "--config"),
        (!args.sets.is_empty(), "--set"),
        (args.only.is_some(), "--only"),
    ] {
        if given {
            return Err(format!("{flag} is an option of `lgaa bench step`"));
        }
    }
    let o = Options {
        runs: args.runs.map_or(default_runs, |r| r as usize),
        only: args.case.clone(),
        device: match args.device.as_deref() {
            Some("wgpu") => Device::wgpu().map_err(|e| format!("--device wgpu: {e}"))?,
            _ => Device::Cpu,
        },
    };
    if std::env::var("RAYON_NUM_THREADS").is_err() {
        rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build_global()
            .map_err(|e| e.to_string())?;
    }
    Ok(o)
}

/// Waits for the device's queued work (timings on wgpu include the GPU's time, not just the
/// submission).
pub fn sync(device: &Device) -> lgaa_tensor::Result<()> {
    match device {
        Device::Cpu => Ok(()),
        Device::Wgpu(d) => d.synchronize(),
    }
}

/// `x` on `device`, a parameter again if it was one.
fn moved(x: &Var, device: &Device) -> lgaa_tensor::Result<Var> {
    let t = x.value().to_device(device)?;
    Ok(if x.is_param() {
        Var::param(t)
    } else {
        Var::constant(t)
    })
}

pub fn main(args: BenchArgs) -> Result<(), String> {
    // Timings do not depend on the weights' values: a benchmark may run on randomly drawn ones
    // (the GPU benchmark draws them in a weights folder of its own).
    lgaa_weights::allow_random_weights();
    let what = args.suite.as_str();
    if args.dump.is_some() && what != "mesh" {
        return Err("--dump is an option of `lgaa bench mesh`".into());
    }
    if what == "render" {
        return render::main(&args);
    }
    if what == "step" {
        return crate::bench_step::main(&args);
    }
    if what == "mesh" {
        return crate::bench_mesh::main(&args);
    }
    if what == "mesh-light" {
        return crate::bench_mesh_light::main(&args);
    }
    if what == "io" {
        return crate::bench_io::main(args.runs.unwrap_or(5) as usize);
    }
    let suite = cases(what)?;
    let Options { runs, only, device } = options(&args, 5)?;
    let dev_name = if device.is_cpu() { "cpu" } else { "wgpu" };
    for c in suite {
        if only.as_ref().is_some_and(|o| !c.name.contains(o.as_str())) {
            continue;
        }
        let run = || -> lgaa_tensor::Result<(f64, f64)> {
            let (xs, f) = (c.build)()?;
            let xs: Vec<Var> = xs
                .iter()
                .map(|x| moved(x, &device))
                .collect::<lgaa_tensor::Result<_>>()?;
            let consts: Vec<Var> = xs
                .iter()
                .map(|x| Var::constant(x.value().clone()))
                .collect();
            let fwd = time(runs, || {
                lgaa_autodiff::no_grad(|| f(&consts))?;
                sync(&device)
            })?;
            let up = Var::constant(randn(99, f(&consts)?.shape())?.to_device(&device)?);
            let fwd_bwd = time(runs, || {
                let y = f(&xs)?;
                y.mul(&up)?.sum_all()?.backward()?;
                sync(&device)
            })?;
            Ok((fwd, fwd_bwd))
        };
        let (fwd, fwd_bwd) = match run() {
            Ok(r) => r,
            Err(e) if !device.is_cpu() => {
                // A case that does not run on this device yet says so and the suite goes on.
                println!(
                    "{}",
                    serde_json::json!({"case": c.name, "device": dev_name, "error": e.to_string()})
                );
                continue;
            }
            Err(e) => return Err(format!("{}: {e}", c.name)),
        };
        let gflops = if c.flops > 0.0 {
            serde_json::json!(c.flops / (fwd * 1e-3) / 1e9)
        } else {
            serde_json::Value::Null
        };
        println!(
            "{}",
            serde_json::json!({"case": c.name, "device": dev_name, "fwd_ms": fwd, "fwd_bwd_ms": fwd_bwd, "gflops": gflops})
        );
    }
    Ok(())
}

/// `lgaa bench render`: the 2DGS rasterizer (`lgaa_render::render_splats`, f32 inputs, f64 inside)
/// on the splat sphere of `lgaa_render::scenes::sphere`, one JSON object per case:
/// `{"case", "splats", "views", "size", "threads", "fwd_ms", "fwd_bwd_ms", "fwd_cpu_ms",
/// "fwd_bwd_cpu_ms", "pairs", "pairs_per_s", "peak_bytes", "peak_rss_bytes"}`.
/// - forward is `render_splats` on constants; forward+backward renders parameters and back-propagates
///   `Σ_k sum(out_k · up_k)` over colour+material features, alpha, depth, world normals and
///   distortion with fixed random `up_k` (wall: median of `--runs`, after a warm-up; `*_cpu_ms`: CPU
///   time of all threads per run, for machines shared with other jobs);
/// - `pairs`: (pixel, splat) pairs the rules define, Σ over tiles of (tile list length × tile pixels),
///   over all views; `pairs_per_s` = pairs / forward time;
/// - `peak_bytes`: peak of `lgaa_tensor::memory` during one forward+backward above the level before
///   it — tensors plus the renderer's buffers, which register through `ScratchGuard` (the f64
///   images, each wave's projections and per-splat caches, the per-view state the graph keeps for the
///   reverse pass, the reverse pass's chunk of per-entry gradient slots and its per-splat sums; the
///   small per-tile buffers are not counted);
/// - `peak_rss_bytes`: the process's peak resident set (`VmHWM`) after resetting it, which includes
///   everything (allocator slack, the scene, the graph).
///
/// `tests/reference/bench_gs2d_torch.py` prints the `render_small` case for the dense PyTorch
/// reference.
mod render {
    use lgaa_autodiff::Var;
    use lgaa_render::{render_splats, render_view, scenes, Camera, Splats};
    use lgaa_tensor::{memory, DType, Device, Tensor};

    pub struct Case {
        pub name: &'static str,
        pub splats: usize,
        pub views: usize,
        pub size: usize,
    }

    pub const CASES: [Case; 2] = [
        Case {
            name: "render_small",
            splats: 1024,
            views: 2,
            size: 64,
        },
        Case {
            name: "render_262k",
            splats: 262_144,
            views: 8,
            size: 256,
        },
    ];

    /// FoV 39.6° (G-Objaverse's 0.6911 rad); distances 1.5 to 2, azimuths 45° apart, elevations
    /// alternating in [−30°, 45°].
    pub fn cameras(views: usize, size: usize) -> lgaa_tensor::Result<Vec<Camera>> {
        (0..views)
            .map(|v| {
                let f = if views > 1 {
                    v as f64 / (views - 1) as f64
                } else {
                    0.0
                };
                let elev = [20.0f64, -30.0, 45.0, 0.0][v % 4].to_radians();
                Camera::orbit(
                    elev,
                    (45.0 * v as f64).to_radians(),
                    1.5 + 0.5 * f,
                    39.6f64.to_radians(),
                    size,
                    size,
                )
            })
            .collect()
    }

    fn tensors(s: &Splats) -> lgaa_tensor::Result<Vec<Tensor>> {
        let n = s.len();
        let t = |v: Vec<f64>, shape: &[usize]| Tensor::from_vec(v, shape)?.to_dtype(DType::F32);
        Ok(vec![
            t(s.positions.concat(), &[n, 3])?,
            t(s.quaternions.concat(), &[n, 4])?,
            t(s.scales.concat(), &[n, 2])?,
            t(s.opacity.clone(), &[n, 1])?,
            t(s.features.clone(), &[n, s.channels])?,
            t(s.background.clone(), &[s.background.len()])?,
        ])
    }

    /// Linux: resets the peak RSS (`clear_refs` 5) so `VmHWM` measures from now.
    fn reset_rss_peak() {
        let _ = std::fs::write("/proc/self/clear_refs", "5");
    }

    /// On-CPU seconds of this process's threads so far (the scheduler's nanosecond counters in
    /// `/proc/self/task/*/schedstat`; the rayon workers live for the whole process): on a machine
    /// shared with other jobs, `cpu / threads` is closer to the unloaded wall time than the wall time.
    fn cpu_s() -> f64 {
        let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
            return f64::NAN;
        };
        dir.filter_map(|e| e.ok())
            .filter_map(|e| std::fs::read_to_string(e.path().join("schedstat")).ok())
            .filter_map(|s| {
                s.split_whitespace()
                    .next()
                    .and_then(|v| v.parse::<f64>().ok())
            })
            .sum::<f64>()
            * 1e-9
    }

    /// Median wall ms and mean CPU ms per run (after a warm-up).
    fn time_cpu(
        runs: usize,
        mut f: impl FnMut() -> lgaa_tensor::Result<()>,
    ) -> lgaa_tensor::Result<(f64, f64)> {
        f()?;
        let c0 = cpu_s();
        let wall = time_runs(runs, &mut f)?;
        Ok((wall, (cpu_s() - c0) * 1e3 / runs as f64))
    }

    fn time_runs(
        runs: usize,
        f: &mut impl FnMut() -> lgaa_tensor::Result<()>,
    ) -> lgaa_tensor::Result<f64> {
        let mut ts = vec![];
        for _ in 0..runs {
            let t = std::time::Instant::now();
            f()?;
            ts.push(t.elapsed().as_secs_f64() * 1e3);
        }
        ts.sort_by(|a, b| a.total_cmp(b));
        Ok(ts[ts.len() / 2])
    }

    fn peak_rss() -> Option<u64> {
        let s = std::fs::read_to_string("/proc/self/status").ok()?;
        let l = s.lines().find(|l| l.starts_with("VmHWM:"))?;
        Some(l.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
    }

    pub fn main(args: &super::BenchArgs) -> Result<(), String> {
        let o = super::options(args, 3)?;
        for c in &CASES {
            if o.only
                .as_ref()
                .is_some_and(|x| !c.name.contains(x.as_str()))
            {
                continue;
            }
            run(c, o.runs, &o.device).map_err(|e| format!("{}: {e}", c.name))?;
        }
        Ok(())
    }

    fn run(c: &Case, runs: usize, device: &Device) -> lgaa_tensor::Result<()> {
        let splats = scenes::sphere(c.splats, 0.5).to_splats(&[1.0, 1.0, 1.0])?;
        let cams = cameras(c.views, c.size)?;
        let pairs: usize = cams
            .iter()
            .map(|cam| {
                let (_, st) = render_view(&splats, cam);
                (0..st.bins.ranges.len())
                    .map(|t| {
                        let (s, e) = st.bins.ranges[t];
                        let (tx, ty) = (t % st.bins.tiles_x, t / st.bins.tiles_x);
                        let pw = (cam.width - tx * 16).min(16);
                        let ph = (cam.height - ty * 16).min(16);
                        (e - s) * pw * ph
                    })
                    .sum::<usize>()
            })
            .sum();
        let xs: Vec<Tensor> = tensors(&splats)?
            .iter()
            .map(|t| t.to_device(device))
            .collect::<lgaa_tensor::Result<_>>()?;
        let consts: Vec<Var> = xs.iter().map(|x| Var::constant(x.clone())).collect();
        let params: Vec<Var> = xs.iter().map(|x| Var::param(x.clone())).collect();
        let (fwd, fwd_cpu) = time_cpu(runs, || {
            lgaa_autodiff::no_grad(|| {
                render_splats(
                    &consts[0], &consts[1], &consts[2], &consts[3], &consts[4], &consts[5], &cams,
                )
            })?;
            super::sync(device)
        })?;
        let (v, s, ch) = (c.views, c.size, splats.channels);
        let ups: Vec<Var> = [ch, 1, 1, 3, 1]
            .iter()
            .enumerate()
            .map(|(k, &chans)| {
                Tensor::randn(
                    10 + k as u64,
                    0.0,
                    1.0,
                    &[v, chans, s, s],
                    DType::F32,
                    &Device::Cpu,
                )
                .and_then(|t| t.to_device(device))
                .map(Var::constant)
            })
            .collect::<lgaa_tensor::Result<_>>()?;
        let step = || -> lgaa_tensor::Result<()> {
            let o = render_splats(
                &params[0], &params[1], &params[2], &params[3], &params[4], &params[5], &cams,
            )?;
            let mut loss = o.features.mul(&ups[0])?.sum_all()?;
            for (out, up) in [&o.alpha, &o.depth, &o.normal_world, &o.distortion]
                .into_iter()
                .zip(&ups[1..])
            {
                loss = loss.add(&out.mul(up)?.sum_all()?)?;
            }
            loss.backward()?;
            super::sync(device)
        };
        let (fwd_bwd, fwd_bwd_cpu) = time_cpu(runs, step)?;
        let base = memory::current_bytes();
        memory::reset_peak();
        reset_rss_peak();
        step()?;
        let peak = memory::peak_bytes().saturating_sub(base);
        println!(
            "{}",
            serde_json::json!({
                "case": c.name, "device": if device.is_cpu() { "cpu" } else { "wgpu" }, "splats": c.splats, "views": c.views, "size": c.size,
                "threads": rayon::current_num_threads(), "fwd_ms": fwd, "fwd_bwd_ms": fwd_bwd,
                "fwd_cpu_ms": fwd_cpu, "fwd_bwd_cpu_ms": fwd_bwd_cpu,
                "pairs": pairs, "pairs_per_s": pairs as f64 / (fwd * 1e-3),
                "peak_bytes": peak, "peak_rss_bytes": peak_rss(),
            })
        );
        Ok(())
    }
}
