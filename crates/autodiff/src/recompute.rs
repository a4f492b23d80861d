//! Recompute (gradient checkpointing): run a block without keeping its intermediates and run it
//! again during backward. The block must be deterministic (every kernel here is), which makes the
//! recomputed gradients bit-identical to the stored-graph ones.

use crate::graph::{backward_from, next_node_id, push_side_grad, GradModeGuard};
use crate::{Gradients, Var};
use lgaa_tensor::{Error, Result, Tensor};
use std::sync::Arc;

pub type Block = Arc<dyn Fn(&[Var]) -> Result<Vec<Var>> + Send + Sync>;

/// Runs `block(inputs)` keeping only its inputs and outputs. Trainable parameters the block
/// captures (leaves) receive their gradients as usual; a tracked non-leaf value that the block
/// captures instead of taking it as an input is an error at backward time.
pub fn checkpoint(inputs: &[&Var], block: Block) -> Result<Vec<Var>> {
    let values: Vec<Tensor> = inputs.iter().map(|v| v.value().clone()).collect();
    let outs = {
        let _g = GradModeGuard::new(false);
        let detached: Vec<Var> = values.iter().cloned().map(Var::constant).collect();
        block(&detached)?
    };
    let out_values: Vec<Tensor> = outs.into_iter().map(|v| v.into_value()).collect();
    let tracked: Vec<bool> = inputs.iter().map(|v| v.is_tracked()).collect();
    Ok(Var::from_op_multi(
        "checkpoint",
        out_values,
        inputs,
        move |grads| {
            let _g = GradModeGuard::new(true);
            let start = next_node_id();
            let fresh: Vec<Var> = values
                .iter()
                .zip(&tracked)
                .map(|(v, &t)| {
                    if t {
                        Var::param(v.clone())
                    } else {
                        Var::constant(v.clone())
                    }
                })
                .collect();
            let outs = block(&fresh)?;
            if outs.len() != grads.len() {
                return Err(Error::arg(
                    "checkpoint",
                    format!(
                        "block returned {} outputs on recompute, {} before",
                        outs.len(),
                        grads.len()
                    ),
                ));
            }
            let roots: Vec<(Var, Tensor)> = outs
                .into_iter()
                .zip(grads)
                .filter_map(|(o, g)| g.as_ref().map(|g| (o, g.clone())))
                .collect();
            let mut inner = Gradients::default();
            backward_from(&roots, &mut inner, start)?;
            let input_grads: Vec<Option<Tensor>> = fresh.iter().map(|v| inner.remove(v)).collect();
            for (id, g) in inner.drain() {
                push_side_grad(id, g);
            }
            Ok(input_grads)
        },
    ))
}

/// `f(x)` for a one-input, one-output block: under [`checkpoint`] when `recompute` is set (only
/// `x` and the output are kept; bit-identical values and gradients), else directly.
pub fn checkpoint_one(
    x: &Var,
    recompute: bool,
    f: impl Fn(&Var) -> Result<Var> + Send + Sync + 'static,
) -> Result<Var> {
    if !recompute {
        return f(x);
    }
    checkpoint(&[x], Arc::new(move |v: &[Var]| Ok(vec![f(&v[0])?])))?
        .into_iter()
        .next()
        .ok_or_else(|| Error::arg("checkpoint", "the block returned no output"))
}
