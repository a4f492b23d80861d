//! Tape semantics: frozen values, no-grad, accumulation, consumption, custom ops.

use lgaa_autodiff::{apply_custom, no_grad, CustomOp, Gradients, Var};
use lgaa_tensor::{DType, Device, Result, Tensor};
use std::sync::Arc;

fn t(v: Vec<f64>, s: &[usize]) -> Tensor {
    Tensor::from_vec(v, s).unwrap()
}

#[test]
fn frozen_weights_get_no_gradient_but_pass_it_to_their_inputs() {
    // y = sum((x·W)²) with W frozen: dy/dx = 2 (xW) Wᵀ, W gets nothing.
    let x = Var::param(t(vec![1.0, 2.0], &[1, 2]));
    let w = Var::constant(t(vec![1.0, -1.0, 0.5, 2.0], &[2, 2]));
    let y = x.matmul(&w).unwrap().powf(2.0).unwrap().sum_all().unwrap();
    let g = y.backward().unwrap();
    assert!(g.get(&w).is_none());
    // xW = [2, 3]; 2·[2,3]·Wᵀ = [2·(2·1 + 3·-1), 2·(2·0.5 + 3·2)] = [-2, 14]
    assert_eq!(g.get(&x).unwrap().to_vec_f64().unwrap(), vec![-2.0, 14.0]);
    assert_eq!(g.len(), 1);
}

#[test]
fn no_grad_records_nothing() {
    let x = Var::param(t(vec![1.0, 2.0], &[2]));
    let y = no_grad(|| x.exp().unwrap());
    assert!(!y.is_tracked());
    assert!(y.sum_all().unwrap().backward().unwrap().is_empty());
}

#[test]
fn gradients_accumulate_over_backward_calls() {
    let x = Var::param(t(vec![3.0], &[1]));
    let mut g = Gradients::default();
    for _ in 0..3 {
        x.mul(&x)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward_into(&mut g)
            .unwrap();
    }
    assert_eq!(g.get(&x).unwrap().to_vec_f64().unwrap(), vec![18.0]); // 3 × 2x
}

#[test]
fn a_consumed_graph_cannot_be_replayed() {
    let x = Var::param(t(vec![3.0], &[1]));
    let y = x.exp().unwrap().sum_all().unwrap();
    y.backward().unwrap();
    let e = y.backward().err().unwrap().to_string();
    assert!(e.contains("already consumed"), "{e}");
}

#[test]
fn shared_subexpressions_sum_their_gradients() {
    // y = a·b + a, with a used twice.
    let a = Var::param(t(vec![2.0], &[1]));
    let b = Var::param(t(vec![5.0], &[1]));
    let y = a.mul(&b).unwrap().add(&a).unwrap().sum_all().unwrap();
    let g = y.backward().unwrap();
    assert_eq!(g.get(&a).unwrap().to_vec_f64().unwrap(), vec![6.0]);
    assert_eq!(g.get(&b).unwrap().to_vec_f64().unwrap(), vec![2.0]);
}

struct Cube;
impl CustomOp for Cube {
    fn name(&self) -> &'static str {
        "cube_and_square"
    }
    fn cpu_forward(&self, x: &[&Tensor]) -> Result<Vec<Tensor>> {
        Ok(vec![x[0].powf(3.0)?, x[0].powf(2.0)?])
    }
    fn cpu_backward(
        &self,
        x: &[Tensor],
        _y: &[Tensor],
        g: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let mut acc = x[0].zeros_like()?;
        if let Some(g0) = &g[0] {
            acc = acc.add(&x[0].powf(2.0)?.scale(3.0)?.mul(g0)?)?;
        }
        if let Some(g1) = &g[1] {
            acc = acc.add(&x[0].scale(2.0)?.mul(g1)?)?;
        }
        Ok(vec![Some(acc)])
    }
}

#[test]
fn custom_ops_with_several_outputs_train_their_inputs() {
    let x = Var::param(Tensor::rand(1, 0.5, 1.5, &[4], DType::F64, &Device::Cpu).unwrap());
    let f = |v: &[Var]| -> Result<Var> {
        let ys = apply_custom(Arc::new(Cube), &[&v[0]])?;
        ys[0].add(&ys[1].scale(0.5)?)?.sum_all()
    };
    let r = lgaa_autodiff::gradcheck(f, &[x.value().clone()], 1e-6).unwrap();
    assert!(r.worst_error < 1e-8, "{r}");
    // Only the second output reaching the loss.
    let ys = apply_custom(Arc::new(Cube), &[&x]).unwrap();
    let g = ys[1].sum_all().unwrap().backward().unwrap();
    let expect: Vec<f64> = x
        .value()
        .to_vec_f64()
        .unwrap()
        .iter()
        .map(|v| 2.0 * v)
        .collect();
    assert_eq!(g.get(&x).unwrap().to_vec_f64().unwrap(), expect);
}
