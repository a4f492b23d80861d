//! Attention CPU timings at 1×5×4096×64 f32 (the UNet's largest self-attention), one line per
//! measurement: `sdpa <pass> causal=… shape=… ms=<best of reps> median_ms=… cpu_ms=<mean>`.
//! Run with `RAYON_NUM_THREADS=2 cargo run -p lgaa-tensor --no-default-features --example attn_speed`
//! (the dev profile is optimised). Optional args: `L D reps H`.

#[path = "bench_util/mod.rs"]
mod bench_util;

use bench_util::time;
use lgaa_tensor::{sdpa, sdpa_backward, sdpa_fwd, DType, Device, Tensor};

fn main() -> lgaa_tensor::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let b = 1;
    let l = args.first().copied().unwrap_or(4096);
    let d = args.get(1).copied().unwrap_or(64);
    let reps = args.get(2).copied().unwrap_or(5);
    let h = args.get(3).copied().unwrap_or(5);
    let dev = Device::Cpu;
    let q = Tensor::randn(1, 0.0, 1.0, &[b, h, l, d], DType::F32, &dev)?;
    let k = Tensor::randn(2, 0.0, 1.0, &[b, h, l, d], DType::F32, &dev)?;
    let v = Tensor::randn(3, 0.0, 1.0, &[b, h, l, d], DType::F32, &dev)?;
    let g = Tensor::randn(4, 0.0, 1.0, &[b, h, l, d], DType::F32, &dev)?;
    let scale = 1.0 / (d as f64).sqrt();
    let threads = rayon::current_num_threads();
    for causal in [false, true] {
        let shape = format!("{b}x{h}x{l}x{d}");
        let (best, med, cpu) = time(reps, || {
            sdpa(&q, &k, &v, scale, causal).unwrap();
        });
        println!("sdpa fwd causal={causal} shape={shape} threads={threads} ms={best:.1} median_ms={med:.1} cpu_ms={cpu:.0}");
        let (best, med, cpu) = time(reps, || {
            let (o, lse) = sdpa_fwd(&q, &k, &v, scale, causal).unwrap();
            sdpa_backward(&q, &k, &v, &o, &lse, &g, scale, causal).unwrap();
        });
        println!("sdpa fwd+bwd causal={causal} shape={shape} threads={threads} ms={best:.1} median_ms={med:.1} cpu_ms={cpu:.0}");
    }
    Ok(())
}
