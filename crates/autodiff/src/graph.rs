//! The tape: tracked values, graph nodes, and the reverse pass.
//!
//! A `Var` is a tensor plus an optional graph node. Ops record a node only when gradients are
//! enabled and at least one input is tracked, so a frozen weight (an untracked `Var`) costs no
//! gradient of its own while gradients still flow through the op to its tracked inputs — exactly
//! what the LGAA Wrapper needs. A node keeps only what its backward closure captured; `backward`
//! takes the closure out of the node when it runs, which frees the saved tensors as soon as the
//! reverse pass no longer needs them.

use lgaa_tensor::{Error, Result, Tensor};
use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Maps the gradients of a node's outputs to the gradients of its inputs (`None` = no gradient).
pub type BackwardFn = Box<dyn FnOnce(&[Option<Tensor>]) -> Result<Vec<Option<Tensor>>> + Send>;

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

fn next_id() -> u64 {
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

/// Every node created from now on has an id ≥ this value.
pub(crate) fn next_node_id() -> u64 {
    NEXT_ID.load(Ordering::Relaxed)
}

pub(crate) enum NodeKind {
    /// A trainable parameter: receives a gradient.
    Leaf,
    Op {
        name: &'static str,
        inputs: Vec<Option<NodeRef>>,
        backward: Mutex<Option<BackwardFn>>,
    },
}

pub(crate) struct Node {
    pub(crate) id: u64,
    pub(crate) kind: NodeKind,
    /// Shapes of the node's outputs, to check the gradients that backward rules produce.
    pub(crate) out_shapes: Vec<Vec<usize>>,
}

#[derive(Clone)]
pub(crate) struct NodeRef {
    pub(crate) node: Arc<Node>,
    pub(crate) output: usize,
}

/// A tensor that may be tracked by the tape.
#[derive(Clone)]
pub struct Var {
    value: Tensor,
    node: Option<NodeRef>,
}

impl std::fmt::Debug for Var {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Var({:?}{})",
            self.value,
            if self.is_tracked() { ", tracked" } else { "" }
        )
    }
}

thread_local! {
    static GRAD_ENABLED: Cell<bool> = const { Cell::new(true) };
    /// Leaf gradients produced inside a backward closure (recompute) for parameters the closure
    /// captured; the engine drains them after each closure.
    static SIDE_GRADS: RefCell<Vec<(u64, Tensor)>> = const { RefCell::new(Vec::new()) };
}

pub fn is_grad_enabled() -> bool {
    GRAD_ENABLED.with(|g| g.get())
}

/// Restores the previous grad mode when dropped.
pub struct GradModeGuard(bool);

impl GradModeGuard {
    pub fn new(enabled: bool) -> Self {
        GradModeGuard(GRAD_ENABLED.with(|g| g.replace(enabled)))
    }
}

impl Drop for GradModeGuard {
    fn drop(&mut self) {
        GRAD_ENABLED.with(|g| g.set(self.0));
    }
}

/// Runs `f` without recording any graph (the frozen prior passes).
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    let _g = GradModeGuard::new(false);
    f()
}

pub(crate) fn push_side_grad(id: u64, g: Tensor) {
    SIDE_GRADS.with(|s| s.borrow_mut().push((id, g)));
}

impl Var {
    /// An untracked value: a constant or a frozen weight. Gradients flow through ops that use it to
    /// their other inputs, but it gets none itself.
    pub fn constant(value: Tensor) -> Var {
        Var { value, node: None }
    }

    /// A trainable parameter (a leaf that receives a gradient).
    pub fn param(value: Tensor) -> Var {
        let node = Arc::new(Node {
            id: next_id(),
            kind: NodeKind::Leaf,
            out_shapes: vec![value.shape().to_vec()],
        });
        Var {
            value,
            node: Some(NodeRef { node, output: 0 }),
        }
    }

    pub fn value(&self) -> &Tensor {
        &self.value
    }

    pub fn into_value(self) -> Tensor {
        self.value
    }

    pub fn shape(&self) -> &[usize] {
        self.value.shape()
    }

    pub fn is_tracked(&self) -> bool {
        self.node.is_some()
    }

    pub fn is_param(&self) -> bool {
        matches!(&self.node, Some(n) if matches!(n.node.kind, NodeKind::Leaf))
    }

    /// Identity of a tracked value (gradients are looked up by it); `None` when untracked.
    pub fn id(&self) -> Option<u64> {
        self.node.as_ref().map(|n| n.node.id)
    }

    /// The same value, cut from the graph.
    pub fn detach(&self) -> Var {
        Var::constant(self.value.clone())
    }

    /// Replace the value of a parameter, keeping its identity (optimizer updates).
    pub fn set_value(&mut self, value: Tensor) -> Result<()> {
        if value.shape() != self.value.shape() || value.dtype() != self.value.dtype() {
            return Err(Error::shape(
                "Var::set_value",
                format!(
                    "{:?} {} replaced by {:?} {}",
                    self.value.shape(),
                    self.value.dtype(),
                    value.shape(),
                    value.dtype()
                ),
            ));
        }
        self.value = value;
        Ok(())
    }

    /// Mutable access to the value of a parameter (in-place optimizer updates).
    pub fn value_mut(&mut self) -> &mut Tensor {
        &mut self.value
    }

    /// Records an op with one output. `backward` maps the output gradient to one gradient per input.
    pub fn from_op(
        name: &'static str,
        value: Tensor,
        inputs: &[&Var],
        backward: impl FnOnce(&Tensor) -> Result<Vec<Option<Tensor>>> + Send + 'static,
    ) -> Var {
        let mut out = Var::from_op_multi(
            name,
            vec![value],
            inputs,
            move |g: &[Option<Tensor>]| match &g[0] {
                Some(g) => backward(g),
                None => Ok(vec![]),
            },
        );
        out.pop().unwrap() // invariant: one value in, one Var out
    }

    /// Records an op with several outputs (the 2DGS rasterizer, custom ops).
    pub fn from_op_multi(
        name: &'static str,
        values: Vec<Tensor>,
        inputs: &[&Var],
        backward: impl FnOnce(&[Option<Tensor>]) -> Result<Vec<Option<Tensor>>> + Send + 'static,
    ) -> Vec<Var> {
        if !is_grad_enabled() || inputs.iter().all(|v| !v.is_tracked()) {
            return values.into_iter().map(Var::constant).collect();
        }
        let node = Arc::new(Node {
            id: next_id(),
            kind: NodeKind::Op {
                name,
                inputs: inputs.iter().map(|v| v.node.clone()).collect(),
                backward: Mutex::new(Some(Box::new(backward))),
            },
            out_shapes: values.iter().map(|v| v.shape().to_vec()).collect(),
        });
        values
            .into_iter()
            .enumerate()
            .map(|(i, value)| Var {
                value,
                node: Some(NodeRef {
                    node: node.clone(),
                    output: i,
                }),
            })
            .collect()
    }

    /// Reverse pass from a one-element loss.
    pub fn backward(&self) -> Result<Gradients> {
        let mut g = Gradients::default();
        self.backward_into(&mut g)?;
        Ok(g)
    }

    /// Reverse pass adding into existing gradients (gradient accumulation).
    pub fn backward_into(&self, grads: &mut Gradients) -> Result<()> {
        if self.value.numel() != 1 {
            return Err(Error::shape(
                "backward",
                format!("loss must have one element, got shape {:?}", self.shape()),
            ));
        }
        let seed = self.value.ones_like()?;
        backward_from(&[(self.clone(), seed)], grads, 0)
    }
}

/// Gradients of parameters, keyed by the parameter's identity.
#[derive(Default)]
pub struct Gradients {
    map: HashMap<u64, Tensor>,
}

impl Gradients {
    pub fn get(&self, v: &Var) -> Option<&Tensor> {
        v.id().and_then(|id| self.map.get(&id))
    }

    pub fn get_by_id(&self, id: u64) -> Option<&Tensor> {
        self.map.get(&id)
    }

    pub fn remove(&mut self, v: &Var) -> Option<Tensor> {
        v.id().and_then(|id| self.map.remove(&id))
    }

    pub fn insert(&mut self, v: &Var, g: Tensor) -> Result<()> {
        let id = v
            .id()
            .ok_or_else(|| Error::arg("Gradients::insert", "value is not tracked"))?;
        self.map.insert(id, g);
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    pub fn clear(&mut self) {
        self.map.clear();
    }

    /// All (parameter id, gradient) pairs, emptying the store.
    pub fn drain(&mut self) -> impl Iterator<Item = (u64, Tensor)> + '_ {
        self.map.drain()
    }

    /// Add every gradient of `other` into this store.
    pub fn merge(&mut self, other: Gradients) -> Result<()> {
        for (id, g) in other.map {
            self.accumulate(id, g)?;
        }
        Ok(())
    }

    pub(crate) fn accumulate(&mut self, id: u64, g: Tensor) -> Result<()> {
        match self.map.remove(&id) {
            Some(prev) => {
                self.map.insert(id, prev.add(&g)?);
            }
            None => {
                self.map.insert(id, g);
            }
        }
        Ok(())
    }
}

/// The reverse pass from `roots` (value, upstream gradient). Only nodes with `id > min_id` are
/// traversed as ops (recompute runs a nested pass over its own fresh nodes); an older op node met on
/// the way is an error, because its backward belongs to the outer pass.
pub(crate) fn backward_from(
    roots: &[(Var, Tensor)],
    grads: &mut Gradients,
    min_id: u64,
) -> Result<()> {
    // Iterative DFS post-order over the nodes reachable from the roots.
    let mut order: Vec<Option<Arc<Node>>> = Vec::new();
    let mut visited: HashMap<u64, ()> = HashMap::new();
    let mut stack: Vec<(Arc<Node>, bool)> = Vec::new();
    for (v, _) in roots {
        if let Some(n) = &v.node {
            stack.push((n.node.clone(), false));
        }
    }
    while let Some((node, expanded)) = stack.pop() {
        if expanded {
            order.push(Some(node));
            continue;
        }
        if visited.insert(node.id, ()).is_some() {
            continue;
        }
        if let NodeKind::Op { name, inputs, .. } = &node.kind {
            if node.id < min_id {
                return Err(Error::arg(
                    "backward",
                    format!("a recomputed block captured the tracked output of `{name}`; pass it as an input of the block"),
                ));
            }
            stack.push((node.clone(), true));
            for inp in inputs.iter().flatten() {
                if !visited.contains_key(&inp.node.id) {
                    stack.push((inp.node.clone(), false));
                }
            }
        } else {
            order.push(Some(node));
        }
    }

    let mut pending: HashMap<u64, Vec<Option<Tensor>>> = HashMap::new();
    let add_pending = |pending: &mut HashMap<u64, Vec<Option<Tensor>>>,
                       r: &NodeRef,
                       g: Tensor,
                       op: &str|
     -> Result<()> {
        let shape = &r.node.out_shapes[r.output];
        if g.shape() != shape.as_slice() {
            return Err(Error::shape(
                "backward",
                format!(
                    "gradient from `{op}` has shape {:?}, its input has shape {shape:?}",
                    g.shape()
                ),
            ));
        }
        let slot = pending
            .entry(r.node.id)
            .or_insert_with(|| vec![None; r.node.out_shapes.len()]);
        slot[r.output] = Some(match slot[r.output].take() {
            Some(prev) => prev.add(&g)?,
            None => g,
        });
        Ok(())
    };
    for (v, g) in roots {
        if let Some(r) = &v.node {
            add_pending(&mut pending, r, g.clone(), "loss")?;
        }
    }

    for i in (0..order.len()).rev() {
        let node = order[i].take().unwrap(); // invariant: each slot is taken once
        let Some(outs) = pending.remove(&node.id) else {
            continue;
        };
        match &node.kind {
            NodeKind::Leaf => {
                if let Some(g) = outs.into_iter().next().flatten() {
                    grads.accumulate(node.id, g)?;
                }
            }
            NodeKind::Op {
                name,
                inputs,
                backward,
            } => {
                let f = backward.lock().map_err(|_| Error::arg("backward", "poisoned node"))?.take().ok_or_else(|| {
                    Error::arg("backward", format!("the graph through `{name}` was already consumed by an earlier backward"))
                })?;
                let in_grads = f(&outs)?;
                drop(outs);
                let side: Vec<(u64, Tensor)> =
                    SIDE_GRADS.with(|s| std::mem::take(&mut *s.borrow_mut()));
                for (id, g) in side {
                    grads.accumulate(id, g)?;
                }
                if in_grads.len() > inputs.len() {
                    return Err(Error::arg(
                        "backward",
                        format!(
                            "`{name}` returned {} gradients for {} inputs",
                            in_grads.len(),
                            inputs.len()
                        ),
                    ));
                }
                for (inp, g) in inputs.iter().zip(in_grads) {
                    if let (Some(inp), Some(g)) = (inp, g) {
                        add_pending(&mut pending, inp, g, name)?;
                    }
                }
            }
        }
    }
    Ok(())
}
