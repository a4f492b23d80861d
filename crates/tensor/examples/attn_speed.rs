//! Attention CPU timings at 1×5×4096×64 f32 (the UNet's largest self-attention), one line per
//! measurement: `sdpa <pass> causal=… shape=… ms=<best of reps> median_ms=…`.
//! Run with `RAYON_NUM_THREADS=2 cargo run -p lgaa-tensor --no-default-features --example attn_speed`
//! (the dev profile is optimised). Optional args: `L D reps H`.

use lgaa_tensor::{sdpa, sdpa_backward, sdpa_fwd, DType, Device, Tensor};
use std::time::Instant;

/// CPU seconds (user + system, all threads) this process has used; NaN where /proc is missing.
/// Reported next to wall time because a shared machine's load inflates wall time but not the
/// work done.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return f64::NAN };
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest.split_whitespace().skip(11).take(2).filter_map(|v| v.parse().ok()).collect();
    if f.len() == 2 {
        (f[0] + f[1]) / 100.0 // USER_HZ is 100 on Linux
    } else {
        f64::NAN
    }
}

/// (best wall ms, median wall ms, mean CPU ms per rep).
fn time(reps: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    f();
    let c0 = cpu_seconds();
    let mut ts: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let cpu = (cpu_seconds() - c0) * 1e3 / reps as f64;
    ts.sort_by(|a, b| a.total_cmp(b));
    (ts[0], ts[reps / 2], cpu)
}

fn main() -> lgaa_tensor::Result<()> {
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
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
