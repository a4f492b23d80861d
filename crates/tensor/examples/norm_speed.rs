//! Group norm CPU timings at the UNet's typical size (4×320×32×32, 32 groups), one line per
//! measurement: `group_norm <pass> shape=… ms=<best of reps> median_ms=… cpu_ms=<mean>`.
//! Run with `RAYON_NUM_THREADS=2 cargo run -p lgaa-tensor --no-default-features --example norm_speed`.

#[path = "bench_util/mod.rs"]
mod bench_util;

use bench_util::time;
use lgaa_tensor::{DType, Device, Tensor};

fn main() -> lgaa_tensor::Result<()> {
    let (n, c, h, w, g) = (4, 320, 32, 32, 32);
    let dev = Device::Cpu;
    let x = Tensor::randn(1, 0.0, 1.0, &[n, c, h, w], DType::F32, &dev)?;
    let wt = Tensor::randn(2, 1.0, 0.1, &[c], DType::F32, &dev)?;
    let b = Tensor::randn(3, 0.0, 0.1, &[c], DType::F32, &dev)?;
    let dy = Tensor::randn(4, 0.0, 1.0, &[n, c, h, w], DType::F32, &dev)?;
    let shape = format!("{n}x{c}x{h}x{w}/g{g}");
    let reps = 200;
    let threads = rayon::current_num_threads();
    let (best, med, cpu) = time(reps, || {
        x.group_norm(g, Some(&wt), Some(&b), 1e-5).unwrap();
    });
    println!("group_norm fwd shape={shape} threads={threads} ms={best:.3} median_ms={med:.3} cpu_ms={cpu:.3}");
    let (best, med, cpu) = time(reps, || {
        let (_, m, r) = x.group_norm_fwd(g, Some(&wt), Some(&b), 1e-5).unwrap();
        x.group_norm_backward(Some(&wt), &m, &r, &dy, g).unwrap();
    });
    println!("group_norm fwd+bwd shape={shape} threads={threads} ms={best:.3} median_ms={med:.3} cpu_ms={cpu:.3}");
    Ok(())
}
