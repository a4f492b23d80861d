//! Central finite differences in f64 against the analytic gradient.

use crate::Var;
use lgaa_tensor::{DType, Device, Error, Result, Tensor};

#[derive(Debug, Clone)]
pub struct GradcheckReport {
    /// Largest `|analytic − numeric| / max(1, |numeric|)` over all inputs and elements.
    pub worst_error: f64,
    pub worst_input: usize,
    pub worst_index: usize,
    pub analytic: f64,
    pub numeric: f64,
}

impl std::fmt::Display for GradcheckReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "worst error {:.3e} at input {} element {}: analytic {:.12e}, numeric {:.12e}",
            self.worst_error, self.worst_input, self.worst_index, self.analytic, self.numeric
        )
    }
}

/// Checks `f` at `inputs` (f64 CPU tensors). A non-scalar output is reduced as `Σ out·r` with a fixed
/// random `r`, so every output element is tested.
pub fn gradcheck(
    f: impl Fn(&[Var]) -> Result<Var>,
    inputs: &[Tensor],
    eps: f64,
) -> Result<GradcheckReport> {
    for (i, t) in inputs.iter().enumerate() {
        if t.dtype() != DType::F64 {
            return Err(Error::arg(
                "gradcheck",
                format!("input {i} is {}, gradcheck runs in f64", t.dtype()),
            ));
        }
    }
    let mut upstream: Option<Tensor> = None;
    let mut loss = |xs: &[Var]| -> Result<Var> {
        let y = f(xs)?;
        if y.value().numel() == 1 {
            return y.sum_all();
        }
        let r = match &upstream {
            Some(r) => r.clone(),
            None => {
                let r =
                    Tensor::randn(0x6c_67_61_61, 0.0, 1.0, y.shape(), DType::F64, &Device::Cpu)?;
                upstream = Some(r.clone());
                r
            }
        };
        y.mul(&Var::constant(r))?.sum_all()
    };
    let params: Vec<Var> = inputs
        .iter()
        .map(|t| t.contiguous().map(Var::param))
        .collect::<Result<_>>()?;
    let l = loss(&params)?;
    let grads = l.backward()?;
    let mut report = GradcheckReport {
        worst_error: 0.0,
        worst_input: 0,
        worst_index: 0,
        analytic: 0.0,
        numeric: 0.0,
    };
    for (i, p) in params.iter().enumerate() {
        let analytic = match grads.get(p) {
            Some(g) => g.to_vec_f64()?,
            None => vec![0.0; p.value().numel()],
        };
        let base = p.value().to_vec_f64()?;
        for j in 0..base.len() {
            let mut eval = |delta: f64| -> Result<f64> {
                let mut v = base.clone();
                v[j] += delta;
                let xs: Vec<Var> = params
                    .iter()
                    .enumerate()
                    .map(|(k, q)| {
                        if k == i {
                            Tensor::from_vec(v.clone(), q.shape()).map(Var::constant)
                        } else {
                            Ok(Var::constant(q.value().clone()))
                        }
                    })
                    .collect::<Result<_>>()?;
                crate::no_grad(|| loss(&xs))?.value().to_scalar_f64()
            };
            let numeric = (eval(eps)? - eval(-eps)?) / (2.0 * eps);
            let err = (analytic[j] - numeric).abs() / numeric.abs().max(1.0);
            if err > report.worst_error || !err.is_finite() {
                report = GradcheckReport {
                    worst_error: err,
                    worst_input: i,
                    worst_index: j,
                    analytic: analytic[j],
                    numeric,
                };
            }
        }
    }
    Ok(report)
}
