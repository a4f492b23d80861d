//! Conv2d throughput on 3×3, padding-1 shapes of a UNet. One machine-readable line per shape:
//! forward, backward (input + weight + bias gradients; 2× the forward flops) and forward+backward
//! GFLOP/s from the best wall time, and `*_cpu` figures from the CPU time of this process's
//! threads scaled by the thread count (stable on a shared machine: time-slicing by other
//! processes does not count). Run with
//! `cargo run --release --example conv_speed -p lgaa-tensor --no-default-features [-- FILTER]`.

use lgaa_tensor::ops::conv::{conv2d_backward, conv2d_flops};
use lgaa_tensor::{Conv2dParams, DType, Device, Tensor};
use std::time::Instant;

/// Nanoseconds of CPU time used by all threads of this process (Linux schedstat; 0 elsewhere).
fn cpu_ns() -> u64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return 0;
    };
    dir.filter_map(|e| std::fs::read_to_string(e.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum()
}

/// Best wall seconds and best CPU seconds of one call over at least `min_reps` calls and `budget_s`.
fn time(min_reps: usize, budget_s: f64, mut f: impl FnMut()) -> (f64, f64) {
    f(); // warm-up
    let (mut wall, mut cpu) = (f64::INFINITY, f64::INFINITY);
    let start = Instant::now();
    let mut reps = 0;
    while reps < min_reps || start.elapsed().as_secs_f64() < budget_s {
        let (t, c) = (Instant::now(), cpu_ns());
        f();
        wall = wall.min(t.elapsed().as_secs_f64());
        cpu = cpu.min((cpu_ns() - c) as f64 * 1e-9);
        reps += 1;
    }
    (wall, cpu)
}

fn main() {
    let filter = std::env::args().nth(1).unwrap_or_default();
    let threads = rayon::current_num_threads();
    let per_thread = |cpu: f64| cpu / threads as f64;
    if filter.is_empty() {
        // Reference: a large square matmul through the same gemm.
        let n = 2048;
        let a = Tensor::randn(1, 0.0, 1.0, &[n, n], DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::randn(2, 0.0, 1.0, &[n, n], DType::F32, &Device::Cpu).unwrap();
        let (t, c) = time(2, 1.0, || drop(a.matmul(&b).unwrap()));
        let fl = 2.0 * (n * n * n) as f64;
        println!(
            "matmul {n}x{n}x{n} threads={threads} gflops={:.1} gflops_cpu={:.1}",
            fl / t / 1e9,
            fl / per_thread(c) / 1e9
        );
    }
    let shapes = [
        (4, 320, 32),
        (4, 640, 16),
        (4, 1280, 8),
        (4, 128, 256),
        (4, 512, 64),
    ];
    for (n, c, hw) in shapes {
        let name = format!("{n}x{c}x{hw}x{hw}");
        if !name.contains(&filter) {
            continue;
        }
        let xs = [n, c, hw, hw];
        let ws = [c, c, 3, 3];
        let p = Conv2dParams {
            padding: (1, 1),
            ..Default::default()
        };
        let x = Tensor::randn(3, 0.0, 1.0, &xs, DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::randn(4, 0.0, 0.02, &ws, DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::randn(5, 0.0, 1.0, &[c], DType::F32, &Device::Cpu).unwrap();
        let gy = Tensor::randn(6, 0.0, 1.0, &xs, DType::F32, &Device::Cpu).unwrap();
        let fl = conv2d_flops(&xs, &ws, p).unwrap() as f64 / 1e9;
        let (tf, cf) = time(3, 1.0, || drop(x.conv2d(&w, Some(&b), p).unwrap()));
        let (tb, cb) = time(2, 1.0, || {
            drop(conv2d_backward(&x, &w, &gy, p, (true, true, true)).unwrap())
        });
        let (_, cd) = time(2, 0.5, || {
            drop(conv2d_backward(&x, &w, &gy, p, (true, false, false)).unwrap())
        });
        let (_, cw) = time(2, 0.5, || {
            drop(conv2d_backward(&x, &w, &gy, p, (false, true, false)).unwrap())
        });
        println!(
            "conv3x3 shape={name} threads={threads} fwd_ms={:.1} fwd_gflops={:.1} fwdbwd_gflops={:.1} \
             fwd_gflops_cpu={:.1} fwdbwd_gflops_cpu={:.1} bwd_data_gflops_cpu={:.1} bwd_weight_gflops_cpu={:.1}",
            tf * 1e3,
            fl / tf,
            3.0 * fl / (tf + tb),
            fl / per_thread(cf),
            3.0 * fl / per_thread(cf + cb),
            fl / per_thread(cd),
            fl / per_thread(cw),
        );
    }
}
