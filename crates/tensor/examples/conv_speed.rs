//! Conv2d throughput on the UNet-like 3×3 shapes: one machine-readable line per shape with the
//! forward and forward+backward GFLOP/s (backward = input and weight gradients, 2× the forward
//! flops, plus the bias gradient). Run with
//! `cargo run --release --example conv_speed -p lgaa-tensor --no-default-features [-- FILTER]`.

use lgaa_tensor::ops::conv::{conv2d_backward, conv2d_flops};
use lgaa_tensor::{Conv2dParams, DType, Device, Tensor};
use std::time::Instant;

fn time(min_reps: usize, budget_s: f64, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut best = f64::INFINITY;
    let start = Instant::now();
    let mut reps = 0;
    while reps < min_reps || start.elapsed().as_secs_f64() < budget_s {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
        reps += 1;
    }
    best
}

fn main() {
    let filter = std::env::args().nth(1).unwrap_or_default();
    let threads = rayon::current_num_threads();
    {
        // Reference: a large square matmul through the same gemm.
        let n = 2048;
        let a = Tensor::randn(1, 0.0, 1.0, &[n, n], DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::randn(2, 0.0, 1.0, &[n, n], DType::F32, &Device::Cpu).unwrap();
        let t = time(2, 1.0, || drop(a.matmul(&b).unwrap()));
        println!("matmul {n}x{n}x{n} threads={threads} gflops={:.1}", 2.0 * (n * n * n) as f64 / t / 1e9);
    }
    let shapes = [(4, 320, 32), (4, 640, 16), (4, 1280, 8), (4, 128, 256), (4, 512, 64)];
    for (n, c, hw) in shapes {
        let name = format!("{n}x{c}x{hw}x{hw}");
        if !name.contains(&filter) {
            continue;
        }
        let xs = [n, c, hw, hw];
        let ws = [c, c, 3, 3];
        let p = Conv2dParams { padding: (1, 1), ..Default::default() };
        let x = Tensor::randn(3, 0.0, 1.0, &xs, DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::randn(4, 0.0, 0.02, &ws, DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::randn(5, 0.0, 1.0, &[c], DType::F32, &Device::Cpu).unwrap();
        let gy = Tensor::randn(6, 0.0, 1.0, &xs, DType::F32, &Device::Cpu).unwrap();
        let flops = conv2d_flops(&xs, &ws, p).unwrap() as f64;
        let tf = time(2, 1.5, || drop(x.conv2d(&w, Some(&b), p).unwrap()));
        let tb = time(1, 1.5, || drop(conv2d_backward(&x, &w, &gy, p, (true, true, true)).unwrap()));
        let td = time(1, 0.5, || drop(conv2d_backward(&x, &w, &gy, p, (true, false, false)).unwrap()));
        let tw = time(1, 0.5, || drop(conv2d_backward(&x, &w, &gy, p, (false, true, false)).unwrap()));
        println!(
            "conv3x3 shape={name} threads={threads} fwd_ms={:.1} fwd_gflops={:.1} bwd_ms={:.1} fwdbwd_gflops={:.1} bwd_data_gflops={:.1} bwd_weight_gflops={:.1}",
            tf * 1e3,
            flops / tf / 1e9,
            tb * 1e3,
            3.0 * flops / (tf + tb) / 1e9,
            flops / td / 1e9,
            flops / tw / 1e9
        );
    }
}
