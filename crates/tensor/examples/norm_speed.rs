//! Group norm CPU timings at the UNet's typical size (4×320×32×32, 32 groups), one line per
//! measurement: `group_norm <pass> shape=… ms=<best of reps> median_ms=…`.
//! Run with `RAYON_NUM_THREADS=2 cargo run --release -p lgaa-tensor --no-default-features --example norm_speed`.

use lgaa_tensor::{DType, Device, Tensor};
use std::time::Instant;

fn time(reps: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut ts: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ts.sort_by(|a, b| a.total_cmp(b));
    (ts[0], ts[reps / 2])
}

fn main() -> lgaa_tensor::Result<()> {
    let (n, c, h, w, g) = (4, 320, 32, 32, 32);
    let dev = Device::Cpu;
    let x = Tensor::randn(1, 0.0, 1.0, &[n, c, h, w], DType::F32, &dev)?;
    let wt = Tensor::randn(2, 1.0, 0.1, &[c], DType::F32, &dev)?;
    let b = Tensor::randn(3, 0.0, 0.1, &[c], DType::F32, &dev)?;
    let dy = Tensor::randn(4, 0.0, 1.0, &[n, c, h, w], DType::F32, &dev)?;
    let shape = format!("{n}x{c}x{h}x{w}/g{g}");
    let reps = 50;
    let (best, med) = time(reps, || {
        x.group_norm(g, Some(&wt), Some(&b), 1e-5).unwrap();
    });
    println!("group_norm fwd shape={shape} threads={} ms={best:.3} median_ms={med:.3}", rayon::current_num_threads());
    let (best, med) = time(reps, || {
        let (_, m, r) = x.group_norm_fwd(g, Some(&wt), Some(&b), 1e-5).unwrap();
        x.group_norm_backward(Some(&wt), &m, &r, &dy, g).unwrap();
    });
    println!("group_norm fwd+bwd shape={shape} threads={} ms={best:.3} median_ms={med:.3}", rayon::current_num_threads());
    Ok(())
}
