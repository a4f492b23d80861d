//! The LGAA Wrapper's invariants: at initialisation the wrapped stream reproduces the prior's
//! decoder outputs exactly; gradients reach every zero conv through the frozen blocks and no
//! frozen weight receives one; recompute gives bit-identical gradients.

use lgaa_autodiff::{no_grad, Gradients, Var};
use lgaa_models::{ParamStore, UNet, UNetConfig, UNetOutput, Wrapper};
use lgaa_tensor::{DType, Device, Tensor};

struct Setup {
    store: ParamStore,
    wrapper: Wrapper,
    prior: UNetOutput,
    ctx: Var,
}

fn setup() -> Setup {
    let cfg = UNetConfig::tiny();
    let store = ParamStore::random(11);
    let unet = UNet::new(&cfg, &store.root().pp("prior").frozen()).unwrap();
    let wrapper = Wrapper::new(&unet, &store.root().pp("lgaa")).unwrap();
    let (n, views) = (4, 2);
    let cpu = Device::Cpu;
    let x = Var::constant(Tensor::randn(1, 0.0, 1.0, &[n, 4, 8, 8], DType::F32, &cpu).unwrap());
    let ctx = Var::constant(
        Tensor::randn(2, 0.0, 1.0, &[n, 3, cfg.context_dim], DType::F32, &cpu).unwrap(),
    );
    let cam = Var::constant(Tensor::randn(3, 0.0, 1.0, &[n, 16], DType::F32, &cpu).unwrap());
    let t = Tensor::from_vec(vec![150.0f32, 150.0, 700.0, 700.0], &[n]).unwrap();
    let prior = no_grad(|| unet.forward(&x, &t, Some(&ctx), Some(&cam), views)).unwrap();
    Setup {
        store,
        wrapper,
        prior,
        ctx,
    }
}

fn loss_grads(s: &Setup, recompute: bool) -> (Gradients, Vec<Var>) {
    let mut w = s.wrapper.clone();
    w.recompute = recompute;
    let out = w.forward(&s.prior, Some(&s.ctx), 2).unwrap();
    let last = out.outputs.last().unwrap();
    let up =
        Var::constant(Tensor::randn(9, 0.0, 1.0, last.shape(), DType::F32, &Device::Cpu).unwrap());
    let loss = last
        .mul(&up)
        .unwrap()
        .sum_all()
        .unwrap()
        .add(&out.middle.sum_all().unwrap())
        .unwrap();
    (loss.backward().unwrap(), vec![up])
}

#[test]
fn wrapper_at_init_reproduces_prior_decoder_exactly() {
    let s = setup();
    let out = s.wrapper.forward(&s.prior, Some(&s.ctx), 2).unwrap();
    let eq =
        |a: &Var, b: &Var| a.value().to_vec::<f32>().unwrap() == b.value().to_vec::<f32>().unwrap();
    assert!(
        eq(&out.middle, &s.prior.middle),
        "middle block differs at init"
    );
    for (i, (a, b)) in out.outputs.iter().zip(&s.prior.outputs).enumerate() {
        assert!(eq(a, b), "output block {i} differs at init");
    }
    let m = s.prior.middle.value().to_vec::<f32>().unwrap();
    assert!(
        m.iter().any(|v| *v != 0.0) && m.iter().all(|v| v.is_finite()),
        "degenerate prior features"
    );
}

#[test]
fn gradients_reach_every_zero_conv_and_no_frozen_weight() {
    let s = setup();
    let (g, up) = loss_grads(&s, false);
    let trainable = s.store.trainable().unwrap();
    assert_eq!(trainable.len(), 2 * (1 + 2 * s.wrapper.output_blocks.len()));
    assert!(
        trainable.iter().all(|(n, _)| n.starts_with("lgaa.")),
        "only the zero convs are trainable"
    );
    assert_eq!(
        g.len(),
        trainable.len(),
        "a frozen weight received a gradient"
    );
    for (name, v) in &trainable {
        let gv = g
            .get(v)
            .unwrap_or_else(|| panic!("no gradient for {name}"))
            .to_vec::<f32>()
            .unwrap();
        assert!(
            gv.iter().any(|x| *x != 0.0) && gv.iter().all(|x| x.is_finite()),
            "{name}: zero or non-finite gradient"
        );
    }
    // Independent check of one: Y' = … + ZC(Y) with ZC a 1×1 conv, so
    // dL/dW[o, i] = Σ_{n,h,w} up[n, o, h, w] · Y[n, i, h, w] for the last block, summed here in
    // f64 from the same f32 values. Our f32 sum of those K products may take any order (gemm's
    // blocking depends on the CPU's vector width and caches), and for every order the rounding
    // error is at most γ_K·Σ|products| with γ_K = K·u/(1 − K·u), u = 2⁻²⁴. So that is the bound:
    // it holds on any CPU, unlike an error relative to the sum itself, which is ill-conditioned
    // where the products cancel (an AVX2 machine measured 1.2e-4 of |sum| + 1e-2 at one element).
    // A wrong gradient (a dropped batch, a transposed weight) misses it by orders of magnitude.
    let wb = s.wrapper.output_blocks.last().unwrap();
    let y = s
        .prior
        .outputs
        .last()
        .unwrap()
        .value()
        .to_vec::<f64>()
        .unwrap();
    let u = up[0].value().to_vec::<f64>().unwrap();
    let sh = s.prior.outputs.last().unwrap().shape().to_vec();
    let (n, c, hw) = (sh[0], sh[1], sh[2] * sh[3]);
    let got = g
        .get(&wb.zc_out.as_ref().unwrap().weight)
        .unwrap()
        .to_vec::<f64>()
        .unwrap();
    let k = (n * hw) as f64;
    let unit = f64::from(f32::EPSILON) / 2.0;
    let gamma = k * unit / (1.0 - k * unit);
    // The worst element as a share of its bound (≤ 1 passes).
    let mut worst = (0.0f64, 0usize, 0.0f64, 0.0f64);
    for o in 0..c {
        for i in 0..c {
            let (mut want, mut abs) = (0.0, 0.0);
            for b in 0..n {
                for p in 0..hw {
                    let t = u[(b * c + o) * hw + p] * y[(b * c + i) * hw + p];
                    want += t;
                    abs += t.abs();
                }
            }
            let share = (got[o * c + i] - want).abs() / (gamma * abs).max(f64::MIN_POSITIVE);
            if !(share <= worst.0) {
                worst = (share, o * c + i, got[o * c + i], want);
            }
        }
    }
    println!(
        "zc_out weight gradient: worst error {:.3} of the f32 summation bound (K = {k})",
        worst.0
    );
    assert!(
        worst.0 <= 1.0,
        "zc_out weight gradient at {}: {} vs {} (f64), {:.3}× the f32 summation bound",
        worst.1,
        worst.2,
        worst.3,
        worst.0
    );
}

#[test]
fn recompute_gives_bit_identical_gradients() {
    let s = setup();
    let (a, _) = loss_grads(&s, false);
    let (b, _) = loss_grads(&s, true);
    for (name, v) in s.store.trainable().unwrap() {
        assert_eq!(
            a.get(&v).unwrap().to_vec::<f32>().unwrap(),
            b.get(&v).unwrap().to_vec::<f32>().unwrap(),
            "{name}"
        );
    }
}
