//! `lgaa bench ops|losses`: one JSON object per line, `{"case", "fwd_ms", "fwd_bwd_ms", "gflops"}`, the median
//! of several runs after a warm-up, on 2 threads unless `RAYON_NUM_THREADS` says otherwise.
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

fn case(name: String, flops: f64, build: impl Fn() -> lgaa_tensor::Result<(Vec<Var>, Fwd)> + 'static) -> Case {
    Case { name, flops, build: Box::new(build) }
}

/// The cases of a suite; the names and shapes match `tests/reference/bench_torch.py`.
fn cases(suite: &str) -> Result<Vec<Case>, String> {
    let mut v = vec![];
    match suite {
        "ops" => {
            for n in [256usize, 1024, 2048] {
                v.push(case(format!("matmul_{n}"), 2.0 * (n * n * n) as f64, move || {
                    let xs = vec![Var::param(randn(1, &[n, n])?), Var::param(randn(2, &[n, n])?)];
                    Ok((xs, Box::new(|x: &[Var]| x[0].matmul(&x[1])) as Fwd))
                }));
            }
            for (b, c, h) in [(4usize, 320usize, 32usize), (4, 640, 16), (4, 1280, 8), (4, 128, 256), (4, 512, 64)] {
                let flops = 2.0 * (b * c * h * h * c * 9) as f64;
                v.push(case(format!("conv3x3_{b}x{c}x{h}"), flops, move || {
                    let w = randn(4, &[c, c, 3, 3])?.scale(0.02)?;
                    let xs = vec![Var::param(randn(3, &[b, c, h, h])?), Var::param(w), Var::param(randn(5, &[c])?)];
                    let p = lgaa_tensor::Conv2dParams { padding: (1, 1), ..Default::default() };
                    Ok((xs, Box::new(move |x: &[Var]| x[0].conv2d(&x[1], Some(&x[2]), p)) as Fwd))
                }));
            }
            v.push(case("group_norm_4x320x32".into(), 0.0, || {
                let xs = vec![Var::param(randn(10, &[4, 320, 32, 32])?), Var::param(randn(11, &[320])?), Var::param(randn(12, &[320])?)];
                Ok((xs, Box::new(|x: &[Var]| x[0].group_norm(32, Some(&x[1]), Some(&x[2]), 1e-5)) as Fwd))
            }));
            v.push(case("attention_1x5x4096x64".into(), 4.0 * 5.0 * 4096.0 * 4096.0 * 64.0, || {
                let xs = (0..3).map(|i| randn(20 + i, &[1, 5, 4096, 64]).map(Var::param)).collect::<lgaa_tensor::Result<Vec<_>>>()?;
                Ok((xs, Box::new(|x: &[Var]| Var::sdpa(&x[0], &x[1], &x[2], 0.125, false)) as Fwd))
            }));
        }
        "losses" => {
            let shape = [8usize, 3, 256, 256];
            v.push(case("ssim_8x3x256".into(), 0.0, move || {
                let xs = vec![Var::param(Tensor::rand(6, 0.0, 1.0, &shape, DType::F32, &Device::Cpu)?), Var::constant(Tensor::rand(7, 0.0, 1.0, &shape, DType::F32, &Device::Cpu)?)];
                Ok((xs, Box::new(|x: &[Var]| lgaa_losses::ssim_loss(&x[0], &x[1], lgaa_losses::SsimVariant::Kornia)) as Fwd))
            }));
            v.push(case("lpips_vgg_8x3x256".into(), 0.0, move || {
                let dir = lgaa_losses::weights::default_weights_dir();
                let m = lgaa_losses::lpips::Lpips::load(dir.join(lgaa_losses::weights::Trunk::Vgg16.file_name()), lgaa_losses::weights::Trunk::Vgg16)?;
                let xs = vec![Var::param(Tensor::rand(8, -1.0, 1.0, &shape, DType::F32, &Device::Cpu)?), Var::constant(Tensor::rand(9, -1.0, 1.0, &shape, DType::F32, &Device::Cpu)?)];
                Ok((xs, Box::new(move |x: &[Var]| m.distance(&x[0], &x[1])) as Fwd))
            }));
        }
        other => return Err(format!("unknown benchmark `{other}` (available: ops, losses)")),
    }
    Ok(v)
}

fn median(mut xs: Vec<f64>) -> f64 {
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

pub fn main(args: &[String]) -> Result<(), String> {
    let suite = cases(args.first().map(String::as_str).unwrap_or(""))?;
    let mut runs = 5;
    let mut only: Option<String> = None;
    let mut it = args[1..].iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--runs" => runs = it.next().and_then(|v| v.parse().ok()).filter(|&n: &usize| n > 0).ok_or("--runs needs a positive integer")?,
            "--case" => only = Some(it.next().ok_or("--case needs a name")?.clone()),
            other => return Err(format!("unknown option `{other}`")),
        }
    }
    if std::env::var("RAYON_NUM_THREADS").is_err() {
        rayon::ThreadPoolBuilder::new().num_threads(2).build_global().map_err(|e| e.to_string())?;
    }
    for c in suite {
        if only.as_ref().is_some_and(|o| !c.name.contains(o.as_str())) {
            continue;
        }
        let run = || -> lgaa_tensor::Result<(f64, f64)> {
            let (xs, f) = (c.build)()?;
            let consts: Vec<Var> = xs.iter().map(|x| Var::constant(x.value().clone())).collect();
            let fwd = time(runs, || lgaa_autodiff::no_grad(|| f(&consts)).map(|_| ()))?;
            let up = Var::constant(randn(99, f(&consts)?.shape())?);
            let fwd_bwd = time(runs, || {
                let y = f(&xs)?;
                y.mul(&up)?.sum_all()?.backward().map(|_| ())
            })?;
            Ok((fwd, fwd_bwd))
        };
        let (fwd, fwd_bwd) = run().map_err(|e| format!("{}: {e}", c.name))?;
        let gflops = if c.flops > 0.0 { serde_json::json!(c.flops / (fwd * 1e-3) / 1e9) } else { serde_json::Value::Null };
        println!("{}", serde_json::json!({"case": c.name, "fwd_ms": fwd, "fwd_bwd_ms": fwd_bwd, "gflops": gflops}));
    }
    Ok(())
}
