//! Recompute drops the peak memory of a deep block chain and gives bit-identical gradients.
//! One test in this binary: the memory counters are process-wide.

use lgaa_autodiff::{checkpoint, Var};
use lgaa_tensor::{memory, DType, Device, Result, Tensor};
use std::sync::Arc;

/// A recomputable segment: inputs to outputs.
type Segment = Arc<dyn Fn(&[Var]) -> Result<Vec<Var>> + Send + Sync>;

/// A residual MLP block `x + tanh(x·W)`, 8 of them with a parameter each.
fn block(w: Var) -> Segment {
    Arc::new(move |xs: &[Var]| {
        let x = &xs[0];
        let mut h = x.clone();
        for _ in 0..4 {
            h = h.matmul(&w)?.tanh()?;
        }
        Ok(vec![x.add(&h)?])
    })
}

fn run(recompute: bool, ws: &[Var], x0: &Tensor) -> (usize, Vec<Vec<f32>>) {
    memory::reset_peak();
    let before = memory::current_bytes();
    let mut x = Var::param(x0.clone());
    let xin = x.clone();
    for w in ws {
        let b = block(w.clone());
        x = if recompute {
            checkpoint(&[&x], b).unwrap().remove(0)
        } else {
            b(&[x]).unwrap().remove(0)
        };
    }
    let loss = x.sum_all().unwrap();
    let g = loss.backward().unwrap();
    drop(loss);
    drop(x);
    let peak = memory::peak_bytes() - before;
    let mut grads: Vec<Vec<f32>> = ws
        .iter()
        .map(|w| g.get(w).unwrap().to_vec::<f32>().unwrap())
        .collect();
    grads.push(g.get(&xin).unwrap().to_vec::<f32>().unwrap());
    (peak, grads)
}

#[test]
fn recompute_lowers_peak_memory_with_bit_identical_gradients() {
    let (n, d) = (256, 256);
    let x0 = Tensor::randn(1, 0.0, 1.0, &[n, d], DType::F32, &Device::Cpu).unwrap();
    let ws: Vec<Var> = (0..8)
        .map(|i| {
            Var::param(Tensor::randn(10 + i, 0.0, 0.05, &[d, d], DType::F32, &Device::Cpu).unwrap())
        })
        .collect();
    let (peak_plain, g_plain) = run(false, &ws, &x0);
    let (peak_rc, g_rc) = run(true, &ws, &x0);
    println!(
        "peak working memory: stored graph {} KiB, recompute {} KiB",
        peak_plain / 1024,
        peak_rc / 1024
    );
    assert_eq!(
        g_plain, g_rc,
        "recomputed gradients differ from the stored-graph ones"
    );
    assert!(
        peak_rc * 2 < peak_plain,
        "recompute peak {peak_rc} not well below {peak_plain}"
    );
}
