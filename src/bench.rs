//! `lgaa bench ops`: one JSON object per line, `{"case", "fwd_ms", "fwd_bwd_ms", "gflops"}`, the median
//! of several runs after a warm-up, on 2 threads unless `RAYON_NUM_THREADS` says otherwise.
//! `tests/reference/bench_torch.py` prints the same cases for PyTorch; `scripts/bench-vs-torch`
//! puts them side by side. forward+backward is `sum(op(x)·u).backward()` on both sides.

use lgaa_autodiff::Var;
use lgaa_tensor::{DType, Device, Tensor};
use std::time::Instant;

type Build = Box<dyn Fn() -> lgaa_tensor::Result<(Vec<Var>, Box<dyn Fn(&[Var]) -> lgaa_tensor::Result<Var>>)>>;

struct Case {
    name: String,
    /// Forward floating-point operations (for GFLOP/s); 0 when not meaningful.
    flops: f64,
    build: Build,
}

fn randn(seed: u64, shape: &[usize]) -> lgaa_tensor::Result<Tensor> {
    Tensor::randn(seed, 0.0, 1.0, shape, DType::F32, &Device::Cpu)
}

fn cases() -> Vec<Case> {
    let mut v = vec![];
    for n in [256usize, 1024, 2048] {
        v.push(Case {
            name: format!("matmul_{n}"),
            flops: 2.0 * (n * n * n) as f64,
            build: Box::new(move || {
                let xs = vec![Var::param(randn(1, &[n, n])?), Var::param(randn(2, &[n, n])?)];
                Ok((xs, Box::new(|x: &[Var]| x[0].matmul(&x[1])) as Box<dyn Fn(&[Var]) -> _>))
            }),
        });
    }
    v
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
    let what = args.first().map(String::as_str).unwrap_or("");
    if what != "ops" {
        return Err(format!("unknown benchmark `{what}` (available: ops)"));
    }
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
    for c in cases() {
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
