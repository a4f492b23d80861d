//! The memory counters are process-global, so this is its own test binary with a single test.

use lgaa_tensor::{memory, sdpa_backward, sdpa_fwd, DType, Device, Tensor};

/// Forward + backward attention at B=1, H=5, L=4096, D=64 (f32) keeps its working memory — the
/// peak of CPU tensor storage and registered scratch beyond the inputs, outputs and gradients —
/// at what the README states (15.7 MiB on 2 threads), with and without the causal mask. A
/// materialised score matrix alone would be 5·4096²·4 B = 320 MiB. Measured: 15.44 MiB on one
/// thread (10.12 causal), plus 0.28 MiB per further rayon thread (the per-worker block scratch;
/// 19.66 MiB on 16); the bounds are those with about 2 % to spare.
#[test]
fn sdpa_forward_backward_working_memory_is_bounded_by_blocks() {
    let (b, h, l, d) = (1, 5, 4096, 64);
    let dev = Device::Cpu;
    let threads = rayon::current_num_threads() as f64;
    for causal in [false, true] {
        let base = memory::current_bytes();
        memory::reset_peak();
        let q = Tensor::randn(1, 0.0, 1.0, &[b, h, l, d], DType::F32, &dev).unwrap();
        let k = Tensor::randn(2, 0.0, 1.0, &[b, h, l, d], DType::F32, &dev).unwrap();
        let v = Tensor::randn(3, 0.0, 1.0, &[b, h, l, d], DType::F32, &dev).unwrap();
        let dout = Tensor::randn(4, 0.0, 1.0, &[b, h, l, d], DType::F32, &dev).unwrap();
        let scale = 1.0 / (d as f64).sqrt();
        let (out, lse) = sdpa_fwd(&q, &k, &v, scale, causal).unwrap();
        let (dq, dk, dv) = sdpa_backward(&q, &k, &v, &out, &lse, &dout, scale, causal).unwrap();
        let held: usize = [&q, &k, &v, &out, &lse, &dout, &dq, &dk, &dv]
            .iter()
            .map(|t| t.numel() * t.dtype().size_in_bytes())
            .sum();
        let extra = memory::peak_bytes() - base - held;
        println!(
            "sdpa_memory B={b} H={h} L={l} D={d} causal={causal} held_bytes={held} extra_peak_bytes={extra} extra_peak_mib={:.2}",
            extra as f64 / (1 << 20) as f64
        );
        let mib = if causal { 10.0 } else { 15.3 } + 0.3 * threads;
        assert!(
            (extra as f64) <= mib * (1 << 20) as f64,
            "causal={causal}: fwd+bwd working memory {extra} bytes > {mib:.2} MiB on {threads} threads"
        );
    }
}
