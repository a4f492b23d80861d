//! Work on tensors past the adapter's per-binding limit (`max_storage_buffer_binding_size`).
//!
//! A tensor lives in one buffer of up to `max_buffer_size` bytes, but a kernel binds whole buffers,
//! and `dispatch` refuses one past the binding limit with [`Error::BindingLimit`]. An op whose work
//! falls apart into independent slices along a dimension catches that error and runs again in
//! chunks: each chunk's inputs are copied out of the big buffers (buffer-to-buffer copies have no
//! binding limit), the op runs on the chunk with its usual kernels, and the chunk results are
//! copied into place in one big output (`Join::Cat`) or summed (`Join::Sum`, the gradient of a
//! weight every chunk shares). The chunk count doubles until every chunk fits; an op whose chunks
//! may need splitting along another dim too runs them through itself (`split_rec`), and an op whose
//! single slice does not fit returns the error. A view of a big buffer whose elements fit is copied
//! out and takes the direct path; ops on tensors within the limit take it with no extra cost.
//!
//! Which ops split and along what is listed in `wgpu::ops`; the convolutions have four ways
//! (samples, bands of output rows in conv.rs, output channels for a large weight, input channels
//! for a large sample).

use super::tensor;
use crate::layout::numel;
use crate::wgpu::WgpuDevice;
use crate::{Error, Layout, Result, Storage, Tensor};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// Ops of the process that took the chunked path (see [`split_ops`]).
static SPLIT_OPS: AtomicUsize = AtomicUsize::new(0);

/// How many op calls of the process so far ran in chunks because of the binding limit (nested
/// calls count each): a diagnostic, like `WgpuDevice::readbacks`.
pub fn split_ops() -> usize {
    SPLIT_OPS.load(Ordering::Relaxed)
}

/// How the chunk results of one output are put together.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Join {
    /// Concatenated along this dimension of the output.
    Cat(usize),
    /// Summed (every chunk contributes to the whole output).
    Sum,
}

/// The first dimension of `shape` longer than 1 that is not in `avoid`: where to split.
pub(crate) fn outer_dim(shape: &[usize], avoid: &[usize]) -> Option<usize> {
    (0..shape.len()).find(|&k| shape[k] > 1 && !avoid.contains(&k))
}

/// The bytes of the buffer behind a wgpu tensor.
fn buffer_bytes(t: &Tensor) -> u64 {
    match &**t.storage() {
        Storage::Wgpu(s) => s.buffer().size(),
        _ => 0,
    }
}

/// Whether a kernel could not bind one of `ts` whole.
pub(crate) fn over_limit(d: &WgpuDevice, ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| buffer_bytes(t) > d.binding_limit())
}

/// Runs `f` on `inputs`, and when an input is past the limit or `f` binds a buffer past it, on
/// chunks: inputs paired with `Some(dim)` are split along `dim` (all such dims have one extent),
/// those with `None` are passed whole; output `i` of the chunks is joined by `joins[i]`.
pub(crate) fn split(
    d: &WgpuDevice,
    op: &'static str,
    inputs: &[(&Tensor, Option<usize>)],
    joins: &[Join],
    f: impl Fn(&[Tensor]) -> Result<Vec<Tensor>>,
) -> Result<Vec<Tensor>> {
    split_rec(d, op, inputs, joins, &f, &f)
}

/// [`split`] with the direct path `direct` and the chunks' own path `chunk`: an op whose chunks
/// may need splitting along another dim passes itself as `chunk` (each level narrows a dim, so
/// the recursion ends) and its kernels as `direct`.
pub(crate) fn split_rec(
    d: &WgpuDevice,
    op: &'static str,
    inputs: &[(&Tensor, Option<usize>)],
    joins: &[Join],
    direct: &dyn Fn(&[Tensor]) -> Result<Vec<Tensor>>,
    chunk: &dyn Fn(&[Tensor]) -> Result<Vec<Tensor>>,
) -> Result<Vec<Tensor>> {
    let ts: Vec<&Tensor> = inputs.iter().map(|(t, _)| *t).collect();
    // A view of a big buffer whose own elements fit is copied out; an input still past the limit
    // fails the direct path for sure: go straight to chunks.
    let whole = ts
        .iter()
        .map(|t| local(d, op, t))
        .collect::<Result<Vec<_>>>()?;
    let mut direct_err = None;
    if !over_limit(d, &whole.iter().collect::<Vec<_>>()) {
        match direct(&whole) {
            Err(e @ Error::BindingLimit { .. }) => direct_err = Some(e),
            r => return r,
        }
    }
    let mut extent = None;
    for (t, dim) in inputs {
        if let Some(k) = dim {
            let e = t.shape()[*k];
            if *extent.get_or_insert(e) != e {
                return Err(Error::shape(
                    op,
                    format!("split inputs disagree on their extent: {e} vs {extent:?} (internal invariant)"),
                ));
            }
        }
    }
    let Some(extent) = extent.filter(|&e| e > 1) else {
        // Nothing to split: the direct path's error (run it when it was skipped).
        return match direct_err {
            Some(e) => Err(e),
            None => direct(&whole),
        };
    };
    SPLIT_OPS.fetch_add(1, Ordering::Relaxed);
    let limit = d.binding_limit().max(1);
    // The most bytes a split input's view covers.
    let biggest = inputs
        .iter()
        .filter(|(_, dim)| dim.is_some())
        .map(|(t, _)| buffer_bytes(t).min((t.numel() * t.dtype().size_in_bytes()) as u64))
        .max()
        .unwrap_or(0);
    let mut chunks = (biggest.div_ceil(limit) as usize).clamp(2, extent);
    loop {
        let step = extent.div_ceil(chunks);
        match run_chunks(d, op, inputs, step, extent, chunk) {
            Ok(parts) => return join(d, op, parts, joins),
            Err(e @ Error::BindingLimit { .. }) if step == 1 => return Err(e),
            Err(Error::BindingLimit { .. }) => chunks = (chunks * 2).min(extent),
            Err(e) => return Err(e),
        }
    }
}

/// The `N` outputs of a [`split`] op as an array.
pub(crate) fn outputs<const N: usize>(op: &'static str, v: Vec<Tensor>) -> Result<[Tensor; N]> {
    v.try_into().map_err(|v: Vec<Tensor>| {
        Error::arg(
            op,
            format!("{} outputs, expected {N} (internal invariant)", v.len()),
        )
    })
}

/// [`split`] for a one-output op.
pub(crate) fn split1(
    d: &WgpuDevice,
    op: &'static str,
    inputs: &[(&Tensor, Option<usize>)],
    join: Join,
    f: impl Fn(&[Tensor]) -> Result<Tensor>,
) -> Result<Tensor> {
    split1_rec(d, op, inputs, join, &f, &f)
}

/// [`split_rec`] for a one-output op.
pub(crate) fn split1_rec(
    d: &WgpuDevice,
    op: &'static str,
    inputs: &[(&Tensor, Option<usize>)],
    join: Join,
    direct: impl Fn(&[Tensor]) -> Result<Tensor>,
    chunk: impl Fn(&[Tensor]) -> Result<Tensor>,
) -> Result<Tensor> {
    let direct = |a: &[Tensor]| Ok(vec![direct(a)?]);
    let chunk = |a: &[Tensor]| Ok(vec![chunk(a)?]);
    let mut out = split_rec(d, op, inputs, &[join], &direct, &chunk)?;
    Ok(out.remove(0))
}

fn run_chunks(
    d: &WgpuDevice,
    op: &'static str,
    inputs: &[(&Tensor, Option<usize>)],
    step: usize,
    extent: usize,
    f: &dyn Fn(&[Tensor]) -> Result<Vec<Tensor>>,
) -> Result<Vec<Vec<Tensor>>> {
    let mut parts = vec![];
    for start in (0..extent).step_by(step) {
        let len = step.min(extent - start);
        let args = inputs
            .iter()
            .map(|(t, dim)| match dim {
                Some(k) => local(d, op, &t.narrow(*k, start, len)?),
                // Copied out when its elements fit, else passed as is (an op called on it may
                // split it in turn).
                None => local(d, op, t),
            })
            .collect::<Result<Vec<_>>>()?;
        parts.push(f(&args)?);
    }
    Ok(parts)
}

/// Most buffer copies [`local`] records to gather one strided slice.
const MAX_COPIES: usize = 1 << 16;

/// `t` itself when its buffer can be bound; otherwise its elements in a buffer of their own:
/// the byte window the view spans (strides kept) when that fits, else the view made contiguous run
/// by run (both by buffer copies). A slice too big for either stays as it is: the op it goes to
/// splits it further or reports the limit.
pub(crate) fn local(d: &WgpuDevice, op: &'static str, t: &Tensor) -> Result<Tensor> {
    let Storage::Wgpu(s) = &**t.storage() else {
        return Ok(t.clone());
    };
    let limit = d.binding_limit();
    if s.buffer().size() <= limit || t.numel() == 0 {
        return Ok(t.clone());
    }
    let es = t.dtype().size_in_bytes() as u64;
    let l = t.layout();
    let start = l.offset() as u64 * es;
    let end = l.storage_extent() as u64 * es;
    let (lo, hi) = (start & !3, end.next_multiple_of(4));
    if hi - lo <= limit {
        let buf = d.alloc(op, (hi - lo) as usize)?;
        d.copy(s.buffer(), lo, &buf, 0, hi - lo);
        let layout = Layout::new(
            l.shape().to_vec(),
            l.strides().to_vec(),
            ((start - lo) / es) as usize,
        );
        return Ok(rebuilt(d, buf, t, layout));
    }
    let bytes = t.numel() as u64 * es;
    if bytes > limit {
        return Ok(t.clone());
    }
    // (source byte offset, bytes) of each run in view order; 2-byte elements must pair up.
    let mut runs: Vec<(u64, u64)> = vec![];
    let mut fits = true;
    l.for_each_run(|first, len, stride| {
        if !fits {
            return;
        }
        if stride == 1 {
            runs.push((first as u64 * es, len as u64 * es));
        } else {
            runs.extend((0..len).map(|i| ((first + i * stride) as u64 * es, es)));
        }
        fits = runs.len() <= MAX_COPIES;
    });
    if !fits || runs.iter().any(|&(src, n)| src % 4 != 0 || n % 4 != 0) {
        return Ok(t.clone());
    }
    let buf = d.alloc(op, bytes as usize)?;
    let mut at = 0u64;
    for (src, n) in runs {
        d.copy(s.buffer(), src, &buf, at, n);
        at += n;
    }
    Ok(tensor(d, buf, t.dtype(), t.shape()))
}

fn rebuilt(d: &WgpuDevice, buf: super::DeviceBuffer, like: &Tensor, layout: Layout) -> Tensor {
    let storage = crate::wgpu::WgpuStorage::new(buf, like.dtype(), layout.storage_extent());
    Tensor::from_storage(
        Arc::new(Storage::Wgpu(storage)),
        layout,
        crate::Device::Wgpu(d.clone()),
    )
}

fn join(
    d: &WgpuDevice,
    op: &'static str,
    parts: Vec<Vec<Tensor>>,
    joins: &[Join],
) -> Result<Vec<Tensor>> {
    let mut cols: Vec<Vec<Tensor>> = joins.iter().map(|_| vec![]).collect();
    for p in parts {
        if p.len() != joins.len() {
            return Err(Error::arg(
                op,
                format!(
                    "{} outputs for {} joins (internal invariant)",
                    p.len(),
                    joins.len()
                ),
            ));
        }
        for (c, t) in cols.iter_mut().zip(p) {
            c.push(t);
        }
    }
    cols.into_iter()
        .zip(joins)
        .map(|(c, j)| match j {
            Join::Cat(dim) => cat_by_copies(d, op, &c, *dim),
            Join::Sum => {
                let mut it = c.into_iter();
                let first = it.next().ok_or_else(|| Error::arg(op, "no chunks"))?;
                it.try_fold(first, |acc, t| acc.add(&t))
            }
        })
        .collect()
}

/// Concatenation along `dim` into one new buffer by buffer copies (no kernel binds the output).
pub(crate) fn cat_by_copies(
    d: &WgpuDevice,
    op: &'static str,
    parts: &[Tensor],
    dim: usize,
) -> Result<Tensor> {
    let first = parts.first().ok_or_else(|| Error::arg(op, "no chunks"))?;
    let dt = first.dtype();
    let es = dt.size_in_bytes() as u64;
    let mut shape = first.shape().to_vec();
    shape[dim] = parts.iter().map(|t| t.shape()[dim]).sum();
    let inner = numel(&shape[dim + 1..]) as u64;
    let leading = numel(&shape[..dim]) as u64;
    let row = shape[dim] as u64 * inner * es;
    let out = d.alloc(op, numel(&shape) * es as usize)?;
    let mut at = 0u64;
    for p in parts {
        let p = p.contiguous()?;
        let Storage::Wgpu(s) = &**p.storage() else {
            return Err(Error::arg(
                op,
                "a chunk left the device (internal invariant)",
            ));
        };
        let block = p.shape()[dim] as u64 * inner * es;
        let base = p.layout().offset() as u64 * es;
        if block > 0 {
            if (base | block | at | row) % 4 != 0 {
                return Err(Error::BindingLimit {
                    op: format!(
                        "{op} (joining {dt} chunks of shape {:?} at a 2-byte boundary)",
                        p.shape()
                    ),
                    bytes: numel(&shape) as u64 * es,
                    limit: d.binding_limit(),
                    adapter: d.name(),
                });
            }
            for l in 0..leading {
                d.copy(s.buffer(), base + l * block, &out, l * row + at, block);
            }
        }
        at += block;
    }
    Ok(tensor(d, out, dt, &shape))
}
