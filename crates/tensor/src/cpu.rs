//! Shared CPU kernel plumbing: parallel maps over (possibly strided, broadcast) inputs.
//!
//! Work is split into fixed-size chunks of the output, so every element is computed by the same
//! code path whatever the thread count: results are bit-identical for any `RAYON_NUM_THREADS`.

use crate::layout::Layout;
use rayon::prelude::*;

/// Below this many elements a map runs on the calling thread.
pub const PAR_MIN: usize = 1 << 15;
/// Output chunk for parallel maps.
pub const CHUNK: usize = 1 << 14;

/// Storage offset of the `row`-th run along the last dimension of `l`.
#[inline]
fn row_offset(l: &Layout, mut row: usize) -> usize {
    let shape = l.shape();
    let strides = l.strides();
    let r = shape.len();
    let mut off = l.offset();
    for d in (0..r.saturating_sub(1)).rev() {
        let i = row % shape[d];
        row /= shape[d];
        off += i * strides[d];
    }
    off
}

/// `out[i] = f(src[offset_i])` for the elements of `l` in row-major order.
pub fn map1<T: Copy + Send + Sync, U: Copy + Send + Sync + Default>(
    src: &[T],
    l: &Layout,
    f: impl Fn(T) -> U + Sync + Send,
) -> Vec<U> {
    let n = l.numel();
    let mut out = vec![U::default(); n];
    if l.is_contiguous() {
        let s = &src[l.offset()..l.offset() + n];
        if n >= PAR_MIN {
            out.par_chunks_mut(CHUNK)
                .zip(s.par_chunks(CHUNK))
                .for_each(|(o, s)| {
                    o.iter_mut().zip(s).for_each(|(o, &x)| *o = f(x));
                });
        } else {
            out.iter_mut().zip(s).for_each(|(o, &x)| *o = f(x));
        }
        return out;
    }
    let inner = l.shape().last().copied().unwrap_or(1).max(1);
    let stride = l.strides().last().copied().unwrap_or(1);
    let body = |row: usize, o: &mut [U]| {
        let base = row_offset(l, row);
        for (i, o) in o.iter_mut().enumerate() {
            *o = f(src[base + i * stride]);
        }
    };
    if n >= PAR_MIN {
        out.par_chunks_mut(inner)
            .enumerate()
            .for_each(|(r, o)| body(r, o));
    } else {
        out.chunks_mut(inner)
            .enumerate()
            .for_each(|(r, o)| body(r, o));
    }
    out
}

/// `out[i] = f(a[i], b[i])` where `la` and `lb` have the same shape (already broadcast).
pub fn map2<T: Copy + Send + Sync, V: Copy + Send + Sync, U: Copy + Send + Sync + Default>(
    a: &[T],
    la: &Layout,
    b: &[V],
    lb: &Layout,
    f: impl Fn(T, V) -> U + Sync + Send,
) -> Vec<U> {
    debug_assert_eq!(la.shape(), lb.shape());
    let n = la.numel();
    let mut out = vec![U::default(); n];
    if la.is_contiguous() && lb.is_contiguous() {
        let sa = &a[la.offset()..la.offset() + n];
        let sb = &b[lb.offset()..lb.offset() + n];
        let body = |o: &mut [U], x: &[T], y: &[V]| {
            o.iter_mut()
                .zip(x)
                .zip(y)
                .for_each(|((o, &x), &y)| *o = f(x, y))
        };
        if n >= PAR_MIN {
            out.par_chunks_mut(CHUNK)
                .zip(sa.par_chunks(CHUNK))
                .zip(sb.par_chunks(CHUNK))
                .for_each(|((o, x), y)| body(o, x, y));
        } else {
            body(&mut out, sa, sb);
        }
        return out;
    }
    let inner = la.shape().last().copied().unwrap_or(1).max(1);
    let (st_a, st_b) = (
        la.strides().last().copied().unwrap_or(1),
        lb.strides().last().copied().unwrap_or(1),
    );
    let body = |row: usize, o: &mut [U]| {
        let (oa, ob) = (row_offset(la, row), row_offset(lb, row));
        for (i, o) in o.iter_mut().enumerate() {
            *o = f(a[oa + i * st_a], b[ob + i * st_b]);
        }
    };
    if n >= PAR_MIN {
        out.par_chunks_mut(inner)
            .enumerate()
            .for_each(|(r, o)| body(r, o));
    } else {
        out.chunks_mut(inner)
            .enumerate()
            .for_each(|(r, o)| body(r, o));
    }
    out
}

/// Three-input version of [`map2`] (used by `where` and fused backward kernels).
pub fn map3<
    A: Copy + Send + Sync,
    B: Copy + Send + Sync,
    C: Copy + Send + Sync,
    U: Copy + Send + Sync + Default,
>(
    a: (&[A], &Layout),
    b: (&[B], &Layout),
    c: (&[C], &Layout),
    f: impl Fn(A, B, C) -> U + Sync + Send,
) -> Vec<U> {
    let n = a.1.numel();
    let mut out = vec![U::default(); n];
    let inner = a.1.shape().last().copied().unwrap_or(1).max(1);
    let last = |l: &Layout| l.strides().last().copied().unwrap_or(1);
    let (sa, sb, sc) = (last(a.1), last(b.1), last(c.1));
    let body = |row: usize, o: &mut [U]| {
        let (oa, ob, oc) = (
            row_offset(a.1, row),
            row_offset(b.1, row),
            row_offset(c.1, row),
        );
        for (i, o) in o.iter_mut().enumerate() {
            *o = f(a.0[oa + i * sa], b.0[ob + i * sb], c.0[oc + i * sc]);
        }
    };
    if n >= PAR_MIN {
        out.par_chunks_mut(inner)
            .enumerate()
            .for_each(|(r, o)| body(r, o));
    } else {
        out.chunks_mut(inner)
            .enumerate()
            .for_each(|(r, o)| body(r, o));
    }
    out
}
