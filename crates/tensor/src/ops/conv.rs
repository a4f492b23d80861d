//! 2-D convolution and transposed convolution with PyTorch semantics and weight layouts, and their
//! fused backward kernels.
//!
//! Every kernel is im2col + gemm over tiles of output rows: a tile's receptive fields are copied
//! into a column matrix `[C/groups·kh·kw, rows·OW]` of bounded size ([`TILE_BYTES`]) and multiplied
//! by the weight (a 1×1 stride-1 conv reads the input in place instead). Three conv2d kernels serve
//! both ops: forward, input gradient (for stride 1 a forward conv of the output gradient with the
//! flipped weight, otherwise gemm + col2im) and weight gradient. The transposed convolution's
//! forward is conv2d's input gradient, its input gradient is conv2d's forward, and its weight
//! gradient is conv2d's weight gradient with input and output exchanged.
//!
//! Scheduling: when there are enough work items (tiles, images, groups) they run in parallel with
//! single-threaded gemm; otherwise they run in order with gemm and the im2col copies spread over
//! all threads. Tiles depend only on the problem, never on the thread count, and each output
//! element is accumulated in the same order under both schedules, so results are bit-identical for
//! any `RAYON_NUM_THREADS`.

use crate::dtype::FloatElem;
use crate::memory::ScratchGuard;
use crate::ops::matmul::{gemm_into, GemmElem, MatRef};
use crate::ops::unary::float_compute;
use crate::{bail_shape, DType, Error, Result, Tensor};
use rayon::prelude::*;
use std::sync::Mutex;

/// torch `conv2d` arguments: `(height, width)` pairs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dParams {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub dilation: (usize, usize),
    pub groups: usize,
}

impl Default for Conv2dParams {
    fn default() -> Self {
        Conv2dParams {
            stride: (1, 1),
            padding: (0, 0),
            dilation: (1, 1),
            groups: 1,
        }
    }
}

/// torch `conv_transpose2d` arguments: `(height, width)` pairs. `output_padding` adds rows and
/// columns at the bottom/right of the output (it must be smaller than the stride or the dilation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvTranspose2dParams {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub output_padding: (usize, usize),
    pub dilation: (usize, usize),
    pub groups: usize,
}

impl Default for ConvTranspose2dParams {
    fn default() -> Self {
        ConvTranspose2dParams {
            stride: (1, 1),
            padding: (0, 0),
            output_padding: (0, 0),
            dilation: (1, 1),
            groups: 1,
        }
    }
}

/// Bytes of per-tile scratch (column matrix plus output block) a kernel aims for: about one
/// core's L2, where im2col writes and gemm reads the column matrix (measured best of 0.5–16 MiB).
pub const TILE_BYTES: usize = 2 << 20;

/// Fewest output columns per tile (see [`Geom::rows_per_tile`]).
const MIN_TILE_COLS: usize = 256;

/// Work items run in parallel (single-threaded gemm each) when there are at least this many per
/// thread, or when they divide evenly over the threads; otherwise one after another with threaded
/// gemm, which balances better than a few uneven items.
const ITEMS_PER_THREAD: usize = 4;

/// The weight gradient of each group may be split into at most this many partial sums over
/// chunks of tiles (so that the chunks run in parallel), within [`PARTIAL_BYTES`] of partials.
/// Larger weights give threaded gemm enough work on their own.
const WEIGHT_CHUNKS: usize = 8;
const PARTIAL_BYTES: usize = 16 << 20;

/// A conv2d problem: input `[n, c, h, w]`, weight `[o, c/groups, kh, kw]`, output `[n, o, oh, ow]`.
/// For a transposed convolution, conv2d's input is the transposed op's output and vice versa.
#[derive(Clone, Copy, Debug)]
struct Geom {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    oh: usize,
    ow: usize,
    kh: usize,
    kw: usize,
    s: (usize, usize),
    p: (usize, usize),
    d: (usize, usize),
    groups: usize,
    /// Scratch budget per tile in bytes, and the fewest output columns a tile may have (tests
    /// shrink both to exercise tiling).
    tile_bytes: usize,
    min_tile_cols: usize,
}

impl Geom {
    fn cg(&self) -> usize {
        self.c / self.groups
    }
    fn og(&self) -> usize {
        self.o / self.groups
    }
    fn kk(&self) -> usize {
        self.kh * self.kw
    }
    /// Rows of the column matrix: one per (input channel of the group, kernel tap).
    fn ck(&self) -> usize {
        self.cg() * self.kk()
    }
    fn in_plane(&self) -> usize {
        self.h * self.w
    }
    fn out_plane(&self) -> usize {
        self.oh * self.ow
    }
    /// 1×1, stride 1, no padding, output grid = input grid: the input already is the column matrix.
    fn pointwise(&self) -> bool {
        self.kk() == 1
            && self.s == (1, 1)
            && self.p == (0, 0)
            && self.oh == self.h
            && self.ow == self.w
    }
    /// Output rows per tile so that `per_col` scratch elements per output column stay in budget,
    /// but at least `min_tile_cols` columns: narrower tiles would re-stream a large weight from
    /// memory for too little work.
    fn rows_per_tile(&self, per_col: usize, elem: usize) -> usize {
        let budget = self.tile_bytes / (per_col * self.ow * elem).max(1);
        budget.max(self.min_tile_cols.div_ceil(self.ow)).max(1)
    }
    /// Multiply-adds ×2 of the forward pass.
    fn flops(&self) -> usize {
        2 * self.n * self.o * self.out_plane() * self.ck()
    }
}

fn check_pairs(
    op: &'static str,
    stride: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
) -> Result<()> {
    if stride.0 == 0 || stride.1 == 0 || dilation.0 == 0 || dilation.1 == 0 || groups == 0 {
        crate::bail_arg!(
            op,
            "stride {stride:?}, dilation {dilation:?} and groups {groups} must be positive"
        );
    }
    Ok(())
}

fn conv2d_geom(op: &'static str, x: &[usize], wt: &[usize], p: Conv2dParams) -> Result<Geom> {
    if x.len() != 4 || wt.len() != 4 {
        bail_shape!(
            op,
            "input {x:?} must be [N, C, H, W] and weight {wt:?} [O, C/groups, kh, kw]"
        );
    }
    check_pairs(op, p.stride, p.dilation, p.groups)?;
    if x.contains(&0) || wt.contains(&0) {
        bail_shape!(op, "zero-sized input {x:?} or weight {wt:?}");
    }
    let (n, c, h, w) = (x[0], x[1], x[2], x[3]);
    let (o, cg, kh, kw) = (wt[0], wt[1], wt[2], wt[3]);
    let g = p.groups;
    if c % g != 0 || o % g != 0 {
        bail_shape!(op, "groups {g} must divide input channels {c} (input {x:?}) and output channels {o} (weight {wt:?})");
    }
    if cg != c / g {
        bail_shape!(
            op,
            "weight {wt:?} takes {cg} input channels per group, input {x:?} with groups {g} has {}",
            c / g
        );
    }
    let out = |axis: &str, len: usize, k: usize, s: usize, pad: usize, d: usize| -> Result<usize> {
        let span = d * (k - 1) + 1;
        if len + 2 * pad < span {
            bail_shape!(op, "kernel {axis} {k} with dilation {d} spans {span}, more than the padded input {axis} {len} + 2·{pad} (input {x:?}, weight {wt:?})");
        }
        Ok((len + 2 * pad - span) / s + 1)
    };
    let oh = out("height", h, kh, p.stride.0, p.padding.0, p.dilation.0)?;
    let ow = out("width", w, kw, p.stride.1, p.padding.1, p.dilation.1)?;
    Ok(Geom {
        n,
        c,
        h,
        w,
        o,
        oh,
        ow,
        kh,
        kw,
        s: p.stride,
        p: p.padding,
        d: p.dilation,
        groups: g,
        tile_bytes: TILE_BYTES,
        min_tile_cols: MIN_TILE_COLS,
    })
}

/// The conv2d whose input gradient is this transposed convolution: conv2d input = the transposed
/// output `[N, C_out, H_out, W_out]`, conv2d output = the transposed input `[N, C_in, H, W]`, and the
/// weight `[C_in, C_out/groups, kh, kw]` is read as a conv2d weight `[O, C/groups, kh, kw]`.
fn conv_transpose2d_geom(
    op: &'static str,
    x: &[usize],
    wt: &[usize],
    p: ConvTranspose2dParams,
) -> Result<Geom> {
    if x.len() != 4 || wt.len() != 4 {
        bail_shape!(
            op,
            "input {x:?} must be [N, C_in, H, W] and weight {wt:?} [C_in, C_out/groups, kh, kw]"
        );
    }
    check_pairs(op, p.stride, p.dilation, p.groups)?;
    if x.contains(&0) || wt.contains(&0) {
        bail_shape!(op, "zero-sized input {x:?} or weight {wt:?}");
    }
    let (n, cin, h, w) = (x[0], x[1], x[2], x[3]);
    let (wc, cog, kh, kw) = (wt[0], wt[1], wt[2], wt[3]);
    let g = p.groups;
    if cin % g != 0 {
        bail_shape!(
            op,
            "groups {g} must divide input channels {cin} (input {x:?})"
        );
    }
    if wc != cin {
        bail_shape!(
            op,
            "weight {wt:?} is for {wc} input channels, input {x:?} has {cin}"
        );
    }
    let out = |axis: &str,
               len: usize,
               k: usize,
               s: usize,
               pad: usize,
               d: usize,
               op_: usize|
     -> Result<usize> {
        if op_ >= s && op_ >= d {
            crate::bail_arg!(op, "output_padding {op_} ({axis}) must be smaller than the stride {s} or the dilation {d}");
        }
        let full = (len - 1) * s + d * (k - 1) + op_ + 1;
        if full <= 2 * pad {
            bail_shape!(op, "padding {pad} ({axis}) crops the whole output of {full} (input {x:?}, weight {wt:?})");
        }
        Ok(full - 2 * pad)
    };
    let hout = out(
        "height",
        h,
        kh,
        p.stride.0,
        p.padding.0,
        p.dilation.0,
        p.output_padding.0,
    )?;
    let wout = out(
        "width",
        w,
        kw,
        p.stride.1,
        p.padding.1,
        p.dilation.1,
        p.output_padding.1,
    )?;
    Ok(Geom {
        n,
        c: cog * g,
        h: hout,
        w: wout,
        o: cin,
        oh: h,
        ow: w,
        kh,
        kw,
        s: p.stride,
        p: p.padding,
        d: p.dilation,
        groups: g,
        tile_bytes: TILE_BYTES,
        min_tile_cols: MIN_TILE_COLS,
    })
}

// ----- tiles and im2col ----------------------------------------------------------------------------

/// Output rows `r0 .. r0 + rows`, counted over (image, output row): `r = n·OH + oh`. A tile may
/// span images.
#[derive(Clone, Copy, Debug)]
struct Tile {
    r0: usize,
    rows: usize,
}

impl Tile {
    fn cols(&self, g: &Geom) -> usize {
        self.rows * g.ow
    }
    /// `(image, first output row)` when the whole tile lies in one image.
    fn image(&self, g: &Geom) -> Option<(usize, usize)> {
        let n = self.r0 / g.oh;
        ((self.r0 + self.rows - 1) / g.oh == n).then_some((n, self.r0 % g.oh))
    }
    /// Calls `f(image, first output row, first tile row, rows)` for the part of the tile in each image.
    fn for_each_image(&self, g: &Geom, mut f: impl FnMut(usize, usize, usize, usize)) {
        let mut rr = 0;
        while rr < self.rows {
            let r = self.r0 + rr;
            let (n, y) = (r / g.oh, r % g.oh);
            let seg = (g.oh - y).min(self.rows - rr);
            f(n, y, rr, seg);
            rr += seg;
        }
    }
}

fn tiles(total_rows: usize, per_tile: usize) -> Vec<Tile> {
    (0..total_rows)
        .step_by(per_tile)
        .map(|r0| Tile {
            r0,
            rows: per_tile.min(total_rows - r0),
        })
        .collect()
}

/// For one kernel tap along an axis: the output positions `lo..hi` whose input position
/// `o·s + k·d − p` lies inside `0..len`, and the input position `first` of `lo`.
#[derive(Clone, Copy, Debug)]
struct Span {
    lo: usize,
    hi: usize,
    first: usize,
}

fn span(out: usize, len: usize, s: usize, p: usize, d: usize, k: usize) -> Span {
    let off = k * d;
    let lo = if off >= p { 0 } else { (p - off).div_ceil(s) };
    let hi = if len + p <= off {
        0
    } else {
        (len + p - off).div_ceil(s).min(out)
    };
    if lo >= hi {
        return Span {
            lo: 0,
            hi: 0,
            first: 0,
        };
    }
    Span {
        lo,
        hi,
        first: lo * s + off - p,
    }
}

/// Input row read by output row `y` at kernel row `ki`, if inside the image.
#[inline]
fn input_row(g: &Geom, y: usize, ki: usize) -> Option<usize> {
    let v = y * g.s.0 + ki * g.d.0;
    (v >= g.p.0 && v - g.p.0 < g.h).then(|| v - g.p.0)
}

fn width_spans(g: &Geom) -> Vec<Span> {
    (0..g.kw)
        .map(|kj| span(g.ow, g.w, g.s.1, g.p.1, g.d.1, kj))
        .collect()
}

/// Copies the receptive fields of absolute input channel `ci` for tile `t` into `dst`
/// (`[kh·kw, t.cols]`, one row per kernel tap), with zeros where a window hangs over the padding.
fn im2col_channel<T: GemmElem>(
    g: &Geom,
    x: &[T],
    ci: usize,
    t: Tile,
    spans: &[Span],
    dst: &mut [T],
) {
    let (ow, tp) = (g.ow, t.cols(g));
    for ki in 0..g.kh {
        for (kj, sp) in spans.iter().enumerate() {
            let row = &mut dst[(ki * g.kw + kj) * tp..][..tp];
            for rr in 0..t.rows {
                let (n, y) = ((t.r0 + rr) / g.oh, (t.r0 + rr) % g.oh);
                let seg = &mut row[rr * ow..][..ow];
                let Some(ih) = input_row(g, y, ki).filter(|_| sp.lo < sp.hi) else {
                    seg.fill(T::zero());
                    continue;
                };
                let src = &x[((n * g.c + ci) * g.h + ih) * g.w..][..g.w];
                seg[..sp.lo].fill(T::zero());
                seg[sp.hi..].fill(T::zero());
                let mid = &mut seg[sp.lo..sp.hi];
                if g.s.1 == 1 {
                    mid.copy_from_slice(&src[sp.first..sp.first + mid.len()]);
                } else {
                    for (k, v) in mid.iter_mut().enumerate() {
                        *v = src[sp.first + k * g.s.1];
                    }
                }
            }
        }
    }
}

/// The inverse of [`im2col_channel`] for output rows `y0 .. y0 + rows` of one image: adds the
/// column rows of one channel (`kh·kw` rows of `stride` elements, the image's columns starting at
/// `at`) into that channel's input-gradient plane `dxc` (`[h, w]`).
#[allow(clippy::too_many_arguments)]
fn col2im_channel<T: GemmElem>(
    g: &Geom,
    col: &[T],
    stride: usize,
    at: usize,
    y0: usize,
    rows: usize,
    spans: &[Span],
    dxc: &mut [T],
) {
    let ow = g.ow;
    for ki in 0..g.kh {
        for (kj, sp) in spans.iter().enumerate() {
            if sp.lo == sp.hi {
                continue;
            }
            let row = &col[(ki * g.kw + kj) * stride + at..];
            for rr in 0..rows {
                let Some(ih) = input_row(g, y0 + rr, ki) else {
                    continue;
                };
                let dst = &mut dxc[ih * g.w..][..g.w];
                let src = &row[rr * ow + sp.lo..rr * ow + sp.hi];
                if g.s.1 == 1 {
                    dst[sp.first..sp.first + src.len()]
                        .iter_mut()
                        .zip(src)
                        .for_each(|(d, &s)| *d += s);
                } else {
                    for (k, &s) in src.iter().enumerate() {
                        dst[sp.first + k * g.s.1] += s;
                    }
                }
            }
        }
    }
}

/// The column matrix `[ck, t.cols]` of tile `t` for group `grp`: a view of the input itself for a
/// pointwise conv whose tile lies in one image, else filled into `buf` by im2col (over all
/// threads when `threads > 1`).
fn column_matrix<'a, T: GemmElem>(
    g: &Geom,
    x: &'a [T],
    grp: usize,
    t: Tile,
    buf: &'a mut [T],
    threads: usize,
) -> MatRef<'a, T> {
    if g.pointwise() {
        if let Some((n, y0)) = t.image(g) {
            let at = (n * g.c + grp * g.cg()) * g.in_plane() + y0 * g.w;
            return MatRef {
                data: &x[at..],
                rs: g.in_plane() as isize,
                cs: 1,
            };
        }
    }
    let tp = t.cols(g);
    let buf = &mut buf[..g.ck() * tp];
    let spans = width_spans(g);
    let fill = |(c, dst): (usize, &mut [T])| im2col_channel(g, x, grp * g.cg() + c, t, &spans, dst);
    if threads > 1 {
        buf.par_chunks_mut(g.kk() * tp).enumerate().for_each(fill);
    } else {
        buf.chunks_mut(g.kk() * tp).enumerate().for_each(fill);
    }
    MatRef {
        data: buf,
        rs: tp as isize,
        cs: 1,
    }
}

/// The block `[og, t.cols]` of an output-shaped tensor `[n, o, oh, ow]` for group `grp` and tile
/// `t`: a strided view when the tile lies in one image, else gathered into `buf`.
fn output_block<'a, T: GemmElem>(
    g: &Geom,
    y: &'a [T],
    grp: usize,
    t: Tile,
    buf: &'a mut [T],
) -> MatRef<'a, T> {
    let op = g.out_plane();
    if let Some((n, y0)) = t.image(g) {
        return MatRef {
            data: &y[(n * g.o + grp * g.og()) * op + y0 * g.ow..],
            rs: op as isize,
            cs: 1,
        };
    }
    let tp = t.cols(g);
    let buf = &mut buf[..g.og() * tp];
    t.for_each_image(g, |n, y0, rr, seg| {
        for o in 0..g.og() {
            let src = &y[((n * g.o + grp * g.og() + o) * g.oh + y0) * g.ow..][..seg * g.ow];
            buf[o * tp + rr * g.ow..][..seg * g.ow].copy_from_slice(src);
        }
    });
    MatRef {
        data: buf,
        rs: tp as isize,
        cs: 1,
    }
}

/// Runs `f(item, scratch, gemm_threads)` for every item: in parallel with single-threaded gemm
/// when there are enough items (see [`ITEMS_PER_THREAD`]), else in order with gemm (and im2col)
/// over all threads. Each worker thread gets one `scratch_len`-element buffer for all its items.
fn run_items<T: GemmElem, I: Send>(
    items: Vec<I>,
    scratch_len: usize,
    f: impl Fn(I, &mut [T], usize) + Sync,
) {
    let threads = rayon::current_num_threads();
    let alloc = || {
        (
            vec![T::zero(); scratch_len],
            ScratchGuard::new(scratch_len * std::mem::size_of::<T>()),
        )
    };
    let k = items.len();
    if threads > 1 && (k >= threads * ITEMS_PER_THREAD || (k >= threads && k % threads == 0)) {
        type Slot<T> = Mutex<Option<(Vec<T>, ScratchGuard)>>;
        let slots: Vec<Slot<T>> = (0..threads).map(|_| Mutex::new(None)).collect();
        items.into_par_iter().with_max_len(1).for_each(|it| {
            // Only the worker with this index takes the slot. Should an item ever wait inside
            // rayon and this worker steal another item meanwhile, that one gets its own buffer.
            match slots[rayon::current_thread_index().unwrap_or(0) % threads].try_lock() {
                Ok(mut slot) => f(it, &mut slot.get_or_insert_with(alloc).0, 1),
                Err(_) => f(it, &mut alloc().0, 1),
            }
        });
    } else {
        let (mut buf, _guard) = alloc();
        for it in items {
            f(it, &mut buf, threads);
        }
    }
}

// ----- the three conv2d kernels --------------------------------------------------------------------

/// `y = conv2d(x, w) + b`, all contiguous.
fn conv_forward<T: GemmElem>(g: &Geom, x: &[T], wt: &[T], bias: Option<&[T]>) -> Vec<T> {
    let (og, ck, size) = (g.og(), g.ck(), std::mem::size_of::<T>());
    let per_tile = g.rows_per_tile(ck + og, size);
    let tile_cols = per_tile * g.ow;
    let items: Vec<(usize, Tile)> = (0..g.groups)
        .flat_map(|grp| {
            tiles(g.n * g.oh, per_tile)
                .into_iter()
                .map(move |t| (grp, t))
        })
        .collect();
    let mut y = vec![T::zero(); g.n * g.o * g.out_plane()];
    // Each element is written once, so the lock only orders the (cheap) copies out of the tiles.
    let out = Mutex::new(&mut y[..]);
    run_items(
        items,
        (ck + og) * tile_cols,
        |(grp, t), buf: &mut [T], threads| {
            let tp = t.cols(g);
            let (colbuf, acc) = buf.split_at_mut(ck * tile_cols);
            let acc = &mut acc[..og * tp];
            let col = column_matrix(g, x, grp, t, colbuf, threads);
            let w = MatRef {
                data: &wt[grp * og * ck..],
                rs: ck as isize,
                cs: 1,
            };
            gemm_into(og, tp, ck, acc, tp, false, w, col, threads);
            let mut y = out.lock().unwrap_or_else(|e| e.into_inner());
            t.for_each_image(g, |n, y0, rr, seg| {
                for o in 0..og {
                    let oc = grp * og + o;
                    let b = bias.map_or(T::zero(), |b| b[oc]);
                    let dst = &mut y[((n * g.o + oc) * g.oh + y0) * g.ow..][..seg * g.ow];
                    let src = &acc[o * tp + rr * g.ow..][..seg * g.ow];
                    dst.iter_mut().zip(src).for_each(|(d, &s)| *d = s + b);
                }
            });
        },
    );
    y
}

/// With stride 1 the input gradient is itself a convolution of `dy`: `dx = conv2d(dy, w′)` with
/// `w′[c, o, i, j] = w[o, c, kh−1−i, kw−1−j]` (within each group) and padding `d·(k−1) − p`. The
/// conv2d geometry of that forward pass, when it reproduces `dx`'s size exactly.
fn backward_data_as_forward(g: &Geom) -> Option<Geom> {
    let (sh, sw) = (g.d.0 * (g.kh - 1), g.d.1 * (g.kw - 1));
    let fits = g.s == (1, 1)
        && g.p.0 <= sh
        && g.p.1 <= sw
        && g.oh + sh == g.h + 2 * g.p.0
        && g.ow + sw == g.w + 2 * g.p.1;
    // The flipped weight is a full copy of w: worth it unless the weight dwarfs the work per
    // weight element (many channels on tiny images), where col2im's scatter is cheaper.
    let fits = fits && g.o <= 2 * g.n * g.h * g.w;
    fits.then_some(Geom {
        n: g.n,
        c: g.o,
        h: g.oh,
        w: g.ow,
        o: g.c,
        oh: g.h,
        ow: g.w,
        p: (sh - g.p.0, sw - g.p.1),
        ..*g
    })
}

/// `w′` of [`backward_data_as_forward`]: per group, input and output channels swapped and the
/// kernel rotated by 180°.
fn flipped_weight<T: GemmElem>(g: &Geom, wt: &[T]) -> Vec<T> {
    let (cg, og, kk) = (g.cg(), g.og(), g.kk());
    let mut out = vec![T::zero(); wt.len()];
    // One output row (group, input channel) per chunk: consecutive chunks read neighbouring
    // kernels of every output channel, so the strided reads stay in cache.
    out.par_chunks_mut(og * kk)
        .enumerate()
        .with_min_len(8)
        .for_each(|(row, dst)| {
            let (grp, ci) = (row / cg, row % cg);
            for (oi, d) in dst.chunks_mut(kk).enumerate() {
                let src = &wt[((grp * og + oi) * cg + ci) * kk..][..kk];
                d.iter_mut()
                    .zip(src.iter().rev())
                    .for_each(|(d, &s)| *d = s);
            }
        });
    out
}

/// `dx` of conv2d for output gradient `dy`: the forward kernel on `dy` for stride 1 (see
/// [`backward_data_as_forward`]), else [`backward_data_col2im`].
fn conv_backward_data<T: GemmElem>(g: &Geom, dy: &[T], wt: &[T]) -> Vec<T> {
    if let Some(fg) = backward_data_as_forward(g) {
        let _guard = ScratchGuard::new(std::mem::size_of_val(wt));
        return conv_forward(&fg, dy, &flipped_weight(g, wt), None);
    }
    backward_data_col2im(g, dy, wt)
}

/// `dx` as gemm for the column gradients `W_gᵀ · dy_tile` and col2im to add them into `dx`. A work
/// item owns the `dx` slabs (image, group) of its images and adds its tiles in order; pointwise
/// convs skip the columns and gemm straight into `dx`.
fn backward_data_col2im<T: GemmElem>(g: &Geom, dy: &[T], wt: &[T]) -> Vec<T> {
    let (og, cg, ck, plane) = (g.og(), g.cg(), g.ck(), g.in_plane());
    let pointwise = g.pointwise();
    let per_tile = if pointwise {
        g.oh
    } else {
        g.rows_per_tile(ck + og, std::mem::size_of::<T>())
    };
    // Small images go several to a tile (whole images only, so no two items touch the same
    // image); large ones are cut into row tiles that one item runs in order.
    let images = if pointwise {
        1
    } else {
        (per_tile / g.oh).clamp(1, g.n)
    };
    let per_tile = per_tile.min(g.oh);
    let tile_cols = images * per_tile * g.ow;
    let scratch = if pointwise { 0 } else { (ck + og) * tile_cols };
    let spans = width_spans(g);
    let mut dx = vec![T::zero(); g.n * g.c * plane];
    // Item (group, first image) owns the dx slabs (image, group) of its images.
    let mut slabs: Vec<Option<&mut [T]>> = dx.chunks_mut(cg * plane).map(Some).collect();
    let mut items: Vec<(usize, usize, Vec<&mut [T]>)> = vec![];
    for grp in 0..g.groups {
        for n0 in (0..g.n).step_by(images) {
            // invariant: each (image, group) slab is taken by exactly one item.
            let own = (n0..(n0 + images).min(g.n))
                .filter_map(|ni| slabs[ni * g.groups + grp].take())
                .collect();
            items.push((grp, n0, own));
        }
    }
    run_items(
        items,
        scratch,
        |(grp, n0, mut own), buf: &mut [T], threads| {
            // W_gᵀ: [ck, og].
            let wt_t = MatRef {
                data: &wt[grp * og * ck..],
                rs: 1,
                cs: ck as isize,
            };
            let tiles: Vec<Tile> = if own.len() > 1 {
                vec![Tile {
                    r0: n0 * g.oh,
                    rows: own.len() * g.oh,
                }]
            } else {
                (0..g.oh)
                    .step_by(per_tile)
                    .map(|y0| Tile {
                        r0: n0 * g.oh + y0,
                        rows: per_tile.min(g.oh - y0),
                    })
                    .collect()
            };
            for t in tiles {
                let tp = t.cols(g);
                // (Pointwise items have no scratch: their tile is one image, a view of dy.)
                let (col, dybuf) = buf.split_at_mut((ck * tile_cols).min(buf.len()));
                let dyt = output_block(g, dy, grp, t, dybuf);
                if pointwise {
                    let y0 = t.r0 % g.oh;
                    gemm_into(
                        cg,
                        tp,
                        og,
                        &mut own[0][y0 * g.w..],
                        plane,
                        false,
                        wt_t,
                        dyt,
                        threads,
                    );
                    continue;
                }
                let col = &mut col[..ck * tp];
                gemm_into(ck, tp, og, col, tp, false, wt_t, dyt, threads);
                let col = &*col;
                t.for_each_image(g, |ni, y0, rr, seg| {
                    let add = |(dxc, colc): (&mut [T], &[T])| {
                        col2im_channel(g, colc, tp, rr * g.ow, y0, seg, &spans, dxc)
                    };
                    let slab = &mut *own[ni - n0];
                    if threads > 1 {
                        slab.par_chunks_mut(plane)
                            .zip(col.par_chunks(g.kk() * tp))
                            .for_each(add);
                    } else {
                        slab.chunks_mut(plane)
                            .zip(col.chunks(g.kk() * tp))
                            .for_each(add);
                    }
                });
            }
        },
    );
    dx
}

/// `dw` of conv2d (`[o, c/groups, kh, kw]`): `Σ_tiles dy_tile · col_tileᵀ`, tiles in order. Small
/// weights with few groups sum tile chunks into separate partials first (so the items can run in
/// parallel), then add the partials in chunk order.
fn conv_backward_weight<T: GemmElem>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    let (og, ck) = (g.og(), g.ck());
    let per_tile = g.rows_per_tile(ck + og, std::mem::size_of::<T>());
    let tile_cols = per_tile * g.ow;
    let all = tiles(g.n * g.oh, per_tile);
    let fit = PARTIAL_BYTES / (g.groups * og * ck * std::mem::size_of::<T>());
    let chunks = fit.clamp(1, WEIGHT_CHUNKS).min(all.len());
    let per_chunk = all.len().div_ceil(chunks);
    let chunks = all.len().div_ceil(per_chunk);
    let mut dw = vec![T::zero(); g.o * ck];
    let mut partials = vec![
        T::zero();
        if chunks > 1 {
            g.groups * chunks * og * ck
        } else {
            0
        }
    ];
    let _guard = ScratchGuard::new(partials.len() * std::mem::size_of::<T>());
    let target: &mut [T] = if chunks > 1 { &mut partials } else { &mut dw };
    let items: Vec<(usize, &mut [T])> = target.chunks_mut(og * ck).enumerate().collect();
    run_items(
        items,
        (ck + og) * tile_cols,
        |(idx, acc), buf: &mut [T], threads| {
            let (grp, chunk) = (idx / chunks, idx % chunks);
            for (i, &t) in all
                .iter()
                .skip(chunk * per_chunk)
                .take(per_chunk)
                .enumerate()
            {
                let (colbuf, dybuf) = buf.split_at_mut(ck * tile_cols);
                let col = column_matrix(g, x, grp, t, colbuf, threads);
                let dyt = output_block(g, dy, grp, t, dybuf);
                let col_t = MatRef {
                    data: col.data,
                    rs: col.cs,
                    cs: col.rs,
                };
                // The first tile writes (0 + x = x exactly, so this only skips reading zeros).
                gemm_into(og, ck, t.cols(g), acc, ck, i > 0, dyt, col_t, threads);
            }
        },
    );
    if chunks > 1 {
        for (grp, dwg) in dw.chunks_mut(og * ck).enumerate() {
            for p in partials[grp * chunks * og * ck..][..chunks * og * ck].chunks(og * ck) {
                dwg.iter_mut().zip(p).for_each(|(d, &v)| *d += v);
            }
        }
    }
    dw
}

/// `Σ_{n, h, w} dy[n, c, h, w]` per channel, accumulated in f64 in a fixed order.
fn channel_sums<T: FloatElem>(dy: &[T], n: usize, c: usize, plane: usize) -> Vec<T> {
    (0..c)
        .into_par_iter()
        .map(|ci| {
            let s: f64 = (0..n)
                .map(|ni| {
                    dy[(ni * c + ci) * plane..][..plane]
                        .iter()
                        .map(|v| v.as_f64())
                        .sum::<f64>()
                })
                .sum();
            T::cast_f64(s)
        })
        .collect()
}

// ----- public ops ----------------------------------------------------------------------------------

/// Converts each tensor to the common compute dtype after checking that they share one float dtype.
fn compute_inputs<const K: usize>(
    op: &'static str,
    ts: [&Tensor; K],
) -> Result<([Tensor; K], DType)> {
    let dt = ts[0].dtype();
    for t in &ts[1..] {
        if t.dtype() != dt {
            return Err(Error::DTypeMismatch {
                op,
                lhs: dt,
                rhs: t.dtype(),
            });
        }
    }
    let mut out = Vec::with_capacity(K);
    for t in ts {
        out.push(float_compute(op, t)?.0);
    }
    // invariant: exactly K tensors were pushed.
    Ok((out.try_into().unwrap_or_else(|_| unreachable!()), dt))
}

/// conv operands in their common dtype ([`Tensor::widen_mixed`]): a half-precision weight or
/// bias next to an f32 input is widened for this call.
fn widen_conv(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    Ok(match bias {
        Some(b) => {
            let [x, w, b] = Tensor::widen_mixed([x, w, b])?;
            (x, w, Some(b))
        }
        None => {
            let [x, w] = Tensor::widen_mixed([x, w])?;
            (x, w, None)
        }
    })
}

fn check_bias(op: &'static str, bias: Option<&Tensor>, channels: usize) -> Result<()> {
    if let Some(b) = bias {
        if b.shape() != [channels] {
            bail_shape!(op, "bias {:?} must be [{channels}]", b.shape());
        }
    }
    Ok(())
}

fn check_grad_out(op: &'static str, grad: &Tensor, want: [usize; 4]) -> Result<()> {
    if grad.shape() != want {
        bail_shape!(
            op,
            "grad_out {:?} must be the output shape {want:?}",
            grad.shape()
        );
    }
    Ok(())
}

/// Which gradients a backward call returns: `(input, weight, bias)`.
pub type ConvGrads = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

impl Tensor {
    /// torch `conv2d`: input `[N, C, H, W]`, weight `[O, C/groups, kh, kw]`, bias `[O]` →
    /// `[N, O, OH, OW]` with `OH = ⌊(H + 2·pad − dil·(kh − 1) − 1) / stride⌋ + 1`.
    pub fn conv2d(
        &self,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2dParams,
    ) -> Result<Tensor> {
        let op = "conv2d";
        let (x, weight, bias) = widen_conv(self, weight, bias)?;
        let (this, weight, bias) = (&x, &weight, bias.as_ref());
        let g = conv2d_geom(op, this.shape(), weight.shape(), p)?;
        check_bias(op, bias, g.o)?;
        let operands: Vec<&Tensor> = [this, weight].into_iter().chain(bias).collect();
        crate::backend::dispatch(op, &operands)?.conv2d(this, weight, bias, p)
    }

    /// torch `conv_transpose2d`: input `[N, C_in, H, W]`, weight `[C_in, C_out/groups, kh, kw]`,
    /// bias `[C_out]` → `[N, C_out, H_out, W_out]` with
    /// `H_out = (H − 1)·stride − 2·pad + dil·(kh − 1) + output_pad + 1`.
    pub fn conv_transpose2d(
        &self,
        weight: &Tensor,
        bias: Option<&Tensor>,
        p: ConvTranspose2dParams,
    ) -> Result<Tensor> {
        let op = "conv_transpose2d";
        let (x, weight, bias) = widen_conv(self, weight, bias)?;
        let (this, weight, bias) = (&x, &weight, bias.as_ref());
        let g = conv_transpose2d_geom(op, this.shape(), weight.shape(), p)?;
        check_bias(op, bias, g.c)?;
        let operands: Vec<&Tensor> = [this, weight].into_iter().chain(bias).collect();
        crate::backend::dispatch(op, &operands)?.conv_transpose2d(this, weight, bias, p)
    }
}

/// The CPU kernel of [`Tensor::conv2d`].
pub(crate) fn conv2d_cpu(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    p: Conv2dParams,
) -> Result<Tensor> {
    let op = "conv2d";
    let g = conv2d_geom(op, x.shape(), weight.shape(), p)?;
    forward_op(op, &g, x, weight, bias)
}

/// `(H_out, W_out)` of a transposed convolution.
pub(crate) fn conv_transpose2d_out_hw(
    x: &[usize],
    w: &[usize],
    p: ConvTranspose2dParams,
) -> Result<(usize, usize)> {
    let g = conv_transpose2d_geom("conv_transpose2d", x, w, p)?;
    Ok((g.h, g.w))
}

/// The CPU kernel of [`Tensor::conv_transpose2d`].
pub(crate) fn conv_transpose2d_cpu(
    this: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    p: ConvTranspose2dParams,
) -> Result<Tensor> {
    let op = "conv_transpose2d";
    let g = conv_transpose2d_geom(op, this.shape(), weight.shape(), p)?;
    let ts = match bias {
        Some(b) => compute_inputs(op, [this, weight, b])?.0.to_vec(),
        None => compute_inputs(op, [this, weight])?.0.to_vec(),
    };
    let dt = this.dtype();
    let out = float_dispatch!(op, ts[0].dtype(), T => {
        let mut y = conv_backward_data::<T>(&g, &ts[0].cpu_data::<T>(op)?, &ts[1].cpu_data::<T>(op)?);
        if let Some(b) = ts.get(2) {
            let b = b.cpu_data::<T>(op)?;
            y.par_chunks_mut(g.in_plane()).enumerate().for_each(|(i, plane)| {
                let bc = b[i % g.c];
                plane.iter_mut().for_each(|v| *v += bc);
            });
        }
        Tensor::from_vec(y, &[g.n, g.c, g.h, g.w])?
    });
    out.to_dtype(dt)
}

/// conv2d forward on `g` (shared by conv2d and the transposed convolution's input gradient).
fn forward_op(
    op: &'static str,
    g: &Geom,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let ts = match bias {
        Some(b) => compute_inputs(op, [x, w, b])?.0.to_vec(),
        None => compute_inputs(op, [x, w])?.0.to_vec(),
    };
    let out = float_dispatch!(op, ts[0].dtype(), T => {
        let b = ts.get(2).map(|b| b.cpu_data::<T>(op)).transpose()?;
        let y = conv_forward::<T>(g, &ts[0].cpu_data::<T>(op)?, &ts[1].cpu_data::<T>(op)?, b.as_deref());
        Tensor::from_vec(y, &[g.n, g.o, g.oh, g.ow])?
    });
    out.to_dtype(x.dtype())
}

/// Fused conv2d backward: `(grad_input, grad_weight, grad_bias)` for the gradients asked for in
/// `need` (the others are `None`).
pub fn conv2d_backward(
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    p: Conv2dParams,
    need: (bool, bool, bool),
) -> Result<ConvGrads> {
    let op = "conv2d_backward";
    let [x, w, grad_out] = Tensor::widen_mixed([x, w, grad_out])?;
    let (x, w, grad_out) = (&x, &w, &grad_out);
    let g = conv2d_geom(op, x.shape(), w.shape(), p)?;
    check_grad_out(op, grad_out, [g.n, g.o, g.oh, g.ow])?;
    crate::backend::dispatch(op, &[x, w, grad_out])?.conv2d_backward(x, w, grad_out, p, need)
}

/// The CPU kernel of [`conv2d_backward`].
pub(crate) fn conv2d_backward_cpu(
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    p: Conv2dParams,
    need: (bool, bool, bool),
) -> Result<ConvGrads> {
    let op = "conv2d_backward";
    let g = conv2d_geom(op, x.shape(), w.shape(), p)?;
    let ([x, w, dy], dt) = compute_inputs(op, [x, w, grad_out])?;
    let grads = float_dispatch!(op, x.dtype(), T => {
        let dy_d = dy.cpu_data::<T>(op)?;
        let dx = if need.0 {
            Some(Tensor::from_vec(conv_backward_data::<T>(&g, &dy_d, &w.cpu_data::<T>(op)?), &[g.n, g.c, g.h, g.w])?)
        } else {
            None
        };
        let dw = if need.1 {
            Some(Tensor::from_vec(conv_backward_weight::<T>(&g, &x.cpu_data::<T>(op)?, &dy_d), &[g.o, g.cg(), g.kh, g.kw])?)
        } else {
            None
        };
        let db = if need.2 { Some(Tensor::from_vec(channel_sums::<T>(&dy_d, g.n, g.o, g.out_plane()), &[g.o])?) } else { None };
        (dx, dw, db)
    });
    narrow_grads(grads, dt)
}

/// Fused conv_transpose2d backward: `(grad_input, grad_weight, grad_bias)` for the gradients asked
/// for in `need`. The input gradient is a conv2d forward of `grad_out`; the weight gradient is
/// conv2d's weight gradient with `grad_out` as the conv2d input and `x` as its output gradient.
pub fn conv_transpose2d_backward(
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    p: ConvTranspose2dParams,
    need: (bool, bool, bool),
) -> Result<ConvGrads> {
    let op = "conv_transpose2d_backward";
    let [x, w, grad_out] = Tensor::widen_mixed([x, w, grad_out])?;
    let (x, w, grad_out) = (&x, &w, &grad_out);
    let g = conv_transpose2d_geom(op, x.shape(), w.shape(), p)?;
    check_grad_out(op, grad_out, [g.n, g.c, g.h, g.w])?;
    crate::backend::dispatch(op, &[x, w, grad_out])?
        .conv_transpose2d_backward(x, w, grad_out, p, need)
}

/// The CPU kernel of [`conv_transpose2d_backward`].
pub(crate) fn conv_transpose2d_backward_cpu(
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    p: ConvTranspose2dParams,
    need: (bool, bool, bool),
) -> Result<ConvGrads> {
    let op = "conv_transpose2d_backward";
    let g = conv_transpose2d_geom(op, x.shape(), w.shape(), p)?;
    let ([x, w, dy], dt) = compute_inputs(op, [x, w, grad_out])?;
    let grads = float_dispatch!(op, x.dtype(), T => {
        let dy_d = dy.cpu_data::<T>(op)?;
        let dx = if need.0 {
            Some(Tensor::from_vec(conv_forward::<T>(&g, &dy_d, &w.cpu_data::<T>(op)?, None), &[g.n, g.o, g.oh, g.ow])?)
        } else {
            None
        };
        let dw = if need.1 {
            Some(Tensor::from_vec(conv_backward_weight::<T>(&g, &dy_d, &x.cpu_data::<T>(op)?), &[g.o, g.cg(), g.kh, g.kw])?)
        } else {
            None
        };
        let db = if need.2 { Some(Tensor::from_vec(channel_sums::<T>(&dy_d, g.n, g.c, g.in_plane()), &[g.c])?) } else { None };
        (dx, dw, db)
    });
    narrow_grads(grads, dt)
}

fn narrow_grads((a, b, c): ConvGrads, dt: DType) -> Result<ConvGrads> {
    let cast = |t: Option<Tensor>| t.map(|t| t.to_dtype(dt)).transpose();
    Ok((cast(a)?, cast(b)?, cast(c)?))
}

/// Forward multiply-add count ×2 of a conv2d (for benchmarks' GFLOP/s).
pub fn conv2d_flops(x: &[usize], w: &[usize], p: Conv2dParams) -> Result<usize> {
    Ok(conv2d_geom("conv2d_flops", x, w, p)?.flops())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_util::{assert_close, check_grad, dot, rand_vec, t64};

    /// Direct 7-loop conv2d in f64, independent of the tiled kernels.
    fn naive_conv2d(
        x: &[f64],
        xs: [usize; 4],
        w: &[f64],
        ws: [usize; 4],
        b: Option<&[f64]>,
        p: Conv2dParams,
    ) -> (Vec<f64>, [usize; 4]) {
        let [n, c, h, wd] = xs;
        let [o, cg, kh, kw] = ws;
        let og = o / p.groups;
        let oh = (h + 2 * p.padding.0 - p.dilation.0 * (kh - 1) - 1) / p.stride.0 + 1;
        let ow = (wd + 2 * p.padding.1 - p.dilation.1 * (kw - 1) - 1) / p.stride.1 + 1;
        let mut y = vec![0.0; n * o * oh * ow];
        for ni in 0..n {
            for oc in 0..o {
                let grp = oc / og;
                for yi in 0..oh {
                    for xi in 0..ow {
                        let mut s = b.map_or(0.0, |b| b[oc]);
                        for ci in 0..cg {
                            for ki in 0..kh {
                                for kj in 0..kw {
                                    let ih = (yi * p.stride.0 + ki * p.dilation.0) as isize
                                        - p.padding.0 as isize;
                                    let iw = (xi * p.stride.1 + kj * p.dilation.1) as isize
                                        - p.padding.1 as isize;
                                    if ih < 0 || iw < 0 || ih >= h as isize || iw >= wd as isize {
                                        continue;
                                    }
                                    let xc = grp * cg + ci;
                                    s += x[((ni * c + xc) * h + ih as usize) * wd + iw as usize]
                                        * w[((oc * cg + ci) * kh + ki) * kw + kj];
                                }
                            }
                        }
                        y[((ni * o + oc) * oh + yi) * ow + xi] = s;
                    }
                }
            }
        }
        let _ = c;
        (y, [n, o, oh, ow])
    }

    /// Direct scatter form of conv_transpose2d in f64.
    fn naive_conv_transpose2d(
        x: &[f64],
        xs: [usize; 4],
        w: &[f64],
        ws: [usize; 4],
        b: Option<&[f64]>,
        p: ConvTranspose2dParams,
    ) -> (Vec<f64>, [usize; 4]) {
        let [n, cin, h, wd] = xs;
        let [_, cog, kh, kw] = ws;
        let g = p.groups;
        let (cig, cout) = (cin / g, cog * g);
        let hout = (h - 1) * p.stride.0 + p.dilation.0 * (kh - 1) + p.output_padding.0 + 1
            - 2 * p.padding.0;
        let wout = (wd - 1) * p.stride.1 + p.dilation.1 * (kw - 1) + p.output_padding.1 + 1
            - 2 * p.padding.1;
        let mut y = vec![0.0; n * cout * hout * wout];
        for ni in 0..n {
            for ci in 0..cin {
                let grp = ci / cig;
                for yi in 0..h {
                    for xi in 0..wd {
                        for co in 0..cog {
                            for ki in 0..kh {
                                for kj in 0..kw {
                                    let oy = (yi * p.stride.0 + ki * p.dilation.0) as isize
                                        - p.padding.0 as isize;
                                    let ox = (xi * p.stride.1 + kj * p.dilation.1) as isize
                                        - p.padding.1 as isize;
                                    if oy < 0
                                        || ox < 0
                                        || oy >= hout as isize
                                        || ox >= wout as isize
                                    {
                                        continue;
                                    }
                                    let oc = grp * cog + co;
                                    y[((ni * cout + oc) * hout + oy as usize) * wout
                                        + ox as usize] += x[((ni * cin + ci) * h + yi) * wd + xi]
                                        * w[((ci * cog + co) * kh + ki) * kw + kj];
                                }
                            }
                        }
                    }
                }
            }
        }
        if let Some(b) = b {
            for (i, v) in y.iter_mut().enumerate() {
                *v += b[(i / (hout * wout)) % cout];
            }
        }
        (y, [n, cout, hout, wout])
    }

    fn cp(stride: usize, padding: usize, dilation: usize, groups: usize) -> Conv2dParams {
        Conv2dParams {
            stride: (stride, stride),
            padding: (padding, padding),
            dilation: (dilation, dilation),
            groups,
        }
    }

    /// (input shape, weight shape, params): odd sizes, strides, dilation, padding, groups,
    /// depthwise, rectangular kernels and the 1×1 fast path.
    fn conv_cases() -> Vec<([usize; 4], [usize; 4], Conv2dParams)> {
        vec![
            ([2, 3, 7, 5], [4, 3, 3, 3], cp(1, 1, 1, 1)),
            ([1, 4, 11, 10], [6, 4, 3, 3], cp(2, 1, 1, 1)),
            ([1, 2, 12, 9], [3, 2, 3, 3], cp(1, 2, 2, 1)),
            ([2, 6, 7, 7], [9, 2, 3, 3], cp(1, 1, 1, 3)),
            ([1, 4, 8, 8], [4, 1, 5, 5], cp(2, 2, 1, 4)),
            ([2, 5, 6, 7], [3, 5, 1, 1], cp(1, 0, 1, 1)),
            ([2, 4, 6, 7], [6, 2, 1, 1], cp(1, 0, 1, 2)),
            ([1, 3, 9, 8], [2, 3, 1, 1], cp(2, 0, 1, 1)),
            (
                [1, 3, 10, 7],
                [2, 3, 3, 1],
                Conv2dParams {
                    stride: (2, 1),
                    padding: (1, 0),
                    dilation: (1, 2),
                    groups: 1,
                },
            ),
            (
                [3, 2, 5, 9],
                [4, 2, 2, 4],
                Conv2dParams {
                    stride: (1, 3),
                    padding: (0, 2),
                    dilation: (2, 1),
                    groups: 1,
                },
            ),
        ]
    }

    /// `(x, w, b)` values for a case.
    fn data(seed: u64, xs: [usize; 4], ws: [usize; 4]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        (
            rand_vec(seed, xs.iter().product()),
            rand_vec(seed + 1, ws.iter().product()),
            rand_vec(seed + 2, ws[0]),
        )
    }

    #[test]
    fn conv2d_matches_direct_loops() {
        for (i, (xs, ws, p)) in conv_cases().into_iter().enumerate() {
            let (x, w, b) = data(10 * i as u64, xs, ws);
            let (want, ys) = naive_conv2d(&x, xs, &w, ws, Some(&b), p);
            let y = t64(&x, &xs)
                .conv2d(&t64(&w, &ws), Some(&t64(&b, &[ws[0]])), p)
                .unwrap();
            assert_eq!(y.shape(), ys, "case {i} {p:?}");
            assert_close(
                &format!("conv2d f64 case {i} {xs:?} {ws:?} {p:?}"),
                &y.to_vec_f64().unwrap(),
                &want,
                1e-12,
                1e-12,
            );
            let y32 = t64(&x, &xs).to_dtype(DType::F32).unwrap().conv2d(
                &t64(&w, &ws).to_dtype(DType::F32).unwrap(),
                Some(&t64(&b, &[ws[0]]).to_dtype(DType::F32).unwrap()),
                p,
            );
            assert_close(
                &format!("conv2d f32 case {i}"),
                &y32.unwrap().to_vec_f64().unwrap(),
                &want,
                1e-5,
                1e-5,
            );
        }
    }

    #[test]
    fn conv2d_reads_permuted_views_and_half_inputs() {
        // x stored as [N, H, C, W] and viewed as [N, C, H, W].
        let (xs, ws, p) = ([2, 3, 6, 5], [4, 3, 3, 3], cp(1, 1, 1, 1));
        let (x, w, _) = data(7, xs, ws);
        let (want, _) = naive_conv2d(&x, xs, &w, ws, None, p);
        let stored = t64(&x, &xs)
            .permute(&[0, 2, 1, 3])
            .unwrap()
            .contiguous()
            .unwrap();
        let view = stored.permute(&[0, 2, 1, 3]).unwrap();
        assert!(!view.is_contiguous());
        let y = view.conv2d(&t64(&w, &ws), None, p).unwrap();
        assert_close(
            "conv2d of a permuted view",
            &y.to_vec_f64().unwrap(),
            &want,
            1e-12,
            1e-12,
        );
        let (xh, wh) = (
            view.to_dtype(DType::BF16).unwrap(),
            t64(&w, &ws).to_dtype(DType::BF16).unwrap(),
        );
        let yh = xh.conv2d(&wh, None, p).unwrap();
        assert_eq!(yh.dtype(), DType::BF16);
        let (want_h, _) = naive_conv2d(
            &xh.to_vec_f64().unwrap(),
            xs,
            &wh.to_vec_f64().unwrap(),
            ws,
            None,
            p,
        );
        assert_close(
            "conv2d bf16",
            &yh.to_vec_f64().unwrap(),
            &want_h,
            1e-2,
            1e-2,
        );
    }

    #[test]
    fn conv_transpose2d_matches_direct_scatter() {
        let tp = |s: usize, p: usize, op: usize, d: usize, g: usize| ConvTranspose2dParams {
            stride: (s, s),
            padding: (p, p),
            output_padding: (op, op),
            dilation: (d, d),
            groups: g,
        };
        let cases = [
            ([1, 4, 5, 6], [4, 3, 3, 3], tp(2, 1, 1, 1, 1)),
            ([2, 4, 4, 4], [4, 3, 3, 3], tp(2, 0, 0, 1, 2)),
            ([1, 2, 5, 5], [2, 2, 3, 3], tp(1, 1, 0, 2, 1)),
            ([1, 2, 4, 3], [2, 2, 3, 3], tp(1, 0, 1, 2, 1)),
            ([2, 3, 4, 5], [3, 4, 1, 1], tp(1, 0, 0, 1, 1)),
            (
                [1, 6, 3, 4],
                [6, 1, 4, 2],
                ConvTranspose2dParams {
                    stride: (3, 2),
                    padding: (1, 0),
                    output_padding: (2, 1),
                    dilation: (1, 1),
                    groups: 6,
                },
            ),
        ];
        for (i, (xs, ws, p)) in cases.into_iter().enumerate() {
            let (x, w, _) = data(100 + i as u64, xs, ws);
            let b = rand_vec(5, ws[1] * p.groups);
            let (want, ys) = naive_conv_transpose2d(&x, xs, &w, ws, Some(&b), p);
            let y = t64(&x, &xs)
                .conv_transpose2d(&t64(&w, &ws), Some(&t64(&b, &[b.len()])), p)
                .unwrap();
            assert_eq!(y.shape(), ys, "case {i} {p:?}");
            assert_close(
                &format!("conv_transpose2d case {i} {xs:?} {ws:?} {p:?}"),
                &y.to_vec_f64().unwrap(),
                &want,
                1e-12,
                1e-12,
            );
        }
    }

    #[test]
    fn conv2d_backward_matches_finite_differences() {
        for (i, (xs, ws, p)) in conv_cases().into_iter().enumerate() {
            let (x, w, b) = data(1000 + 10 * i as u64, xs, ws);
            let (y, ys) = naive_conv2d(&x, xs, &w, ws, None, p);
            let up = rand_vec(77 + i as u64, y.len());
            let (tx, tw, tb) = (t64(&x, &xs), t64(&w, &ws), t64(&b, &[ws[0]]));
            let (dx, dw, db) =
                conv2d_backward(&tx, &tw, &t64(&up, &ys), p, (true, true, true)).unwrap();
            let loss =
                |x: &Tensor, w: &Tensor, b: &Tensor| dot(&x.conv2d(w, Some(b), p).unwrap(), &up);
            let name = format!("case {i} {xs:?} {ws:?} {p:?}");
            check_grad(
                &format!("conv2d dx {name}"),
                &x,
                &dx.unwrap().to_vec_f64().unwrap(),
                |v| loss(&t64(v, &xs), &tw, &tb),
            );
            check_grad(
                &format!("conv2d dw {name}"),
                &w,
                &dw.unwrap().to_vec_f64().unwrap(),
                |v| loss(&tx, &t64(v, &ws), &tb),
            );
            check_grad(
                &format!("conv2d db {name}"),
                &b,
                &db.unwrap().to_vec_f64().unwrap(),
                |v| loss(&tx, &tw, &t64(v, &[ws[0]])),
            );
        }
    }

    #[test]
    fn conv_transpose2d_backward_matches_finite_differences() {
        let cases = [
            (
                [1, 4, 3, 4],
                [4, 3, 3, 3],
                ConvTranspose2dParams {
                    stride: (2, 2),
                    padding: (1, 1),
                    output_padding: (1, 1),
                    ..Default::default()
                },
            ),
            (
                [2, 4, 3, 3],
                [4, 1, 3, 2],
                ConvTranspose2dParams {
                    stride: (1, 2),
                    padding: (0, 1),
                    groups: 2,
                    dilation: (2, 1),
                    ..Default::default()
                },
            ),
            ([2, 3, 3, 4], [3, 2, 1, 1], ConvTranspose2dParams::default()),
        ];
        for (i, (xs, ws, p)) in cases.into_iter().enumerate() {
            let (x, w, _) = data(2000 + i as u64, xs, ws);
            let b = rand_vec(9, ws[1] * p.groups);
            let bs = [b.len()];
            let (y, ys) = naive_conv_transpose2d(&x, xs, &w, ws, None, p);
            let up = rand_vec(88 + i as u64, y.len());
            let (tx, tw, tb) = (t64(&x, &xs), t64(&w, &ws), t64(&b, &bs));
            let (dx, dw, db) =
                conv_transpose2d_backward(&tx, &tw, &t64(&up, &ys), p, (true, true, true)).unwrap();
            let loss = |x: &Tensor, w: &Tensor, b: &Tensor| {
                dot(&x.conv_transpose2d(w, Some(b), p).unwrap(), &up)
            };
            let name = format!("case {i} {xs:?} {ws:?} {p:?}");
            check_grad(
                &format!("conv_transpose2d dx {name}"),
                &x,
                &dx.unwrap().to_vec_f64().unwrap(),
                |v| loss(&t64(v, &xs), &tw, &tb),
            );
            check_grad(
                &format!("conv_transpose2d dw {name}"),
                &w,
                &dw.unwrap().to_vec_f64().unwrap(),
                |v| loss(&tx, &t64(v, &ws), &tb),
            );
            check_grad(
                &format!("conv_transpose2d db {name}"),
                &b,
                &db.unwrap().to_vec_f64().unwrap(),
                |v| loss(&tx, &tw, &t64(v, &bs)),
            );
        }
    }

    /// Runs forward, input and weight gradients of `g` on the tiled kernels directly.
    fn kernels(
        g: &Geom,
        x: &[f32],
        w: &[f32],
        dy: &[f32],
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        (
            conv_forward(g, x, w, None),
            conv_backward_data(g, dy, w),
            conv_backward_weight(g, x, dy),
            backward_data_col2im(g, dy, w),
        )
    }

    #[test]
    fn small_tiles_and_any_thread_count_give_identical_bits() {
        // Tiny tile budgets force tiles that span images, many tiles per image and chunked weight
        // partials; the same problem must give the same bits on 1, 2 and 3 threads.
        for (xs, ws, p) in [
            ([3, 8, 9, 7], [6, 4, 3, 3], cp(1, 1, 1, 2)),
            ([2, 6, 5, 6], [5, 6, 1, 1], cp(1, 0, 1, 1)),
            ([2, 32, 16, 16], [48, 32, 3, 3], cp(2, 1, 1, 1)),
            ([5, 4, 3, 4], [6, 2, 3, 3], cp(1, 1, 2, 2)),
        ] {
            let mut g = conv2d_geom("test", &xs, &ws, p).unwrap();
            let (x, w, _) = data(5, xs, ws);
            let dy = rand_vec(6, g.n * g.o * g.out_plane());
            let f = |v: &[f64]| v.iter().map(|&v| v as f32).collect::<Vec<f32>>();
            let (x32, w32, dy32) = (f(&x), f(&w), f(&dy));
            let (want_y, _) = naive_conv2d(&x, xs, &w, ws, None, p);
            let reference = kernels(&g, &x32, &w32, &dy32);
            for bytes in [64, 700, 5000, TILE_BYTES] {
                g.tile_bytes = bytes;
                g.min_tile_cols = 0;
                let base = rayon::ThreadPoolBuilder::new()
                    .num_threads(1)
                    .build()
                    .unwrap()
                    .install(|| kernels(&g, &x32, &w32, &dy32));
                let y: Vec<f64> = base.0.iter().map(|&v| v as f64).collect();
                assert_close(
                    &format!("tiled forward {xs:?} budget {bytes}"),
                    &y,
                    &want_y,
                    1e-5,
                    1e-5,
                );
                let dxs: Vec<f64> = base.1.iter().map(|&v| v as f64).collect();
                let dws: Vec<f64> = base.2.iter().map(|&v| v as f64).collect();
                let rdx: Vec<f64> = reference.1.iter().map(|&v| v as f64).collect();
                let rdw: Vec<f64> = reference.2.iter().map(|&v| v as f64).collect();
                assert_close(
                    &format!("tiled dx {xs:?} budget {bytes}"),
                    &dxs,
                    &rdx,
                    1e-5,
                    1e-5,
                );
                let dxc: Vec<f64> = base.3.iter().map(|&v| v as f64).collect();
                assert_close(
                    &format!("tiled col2im dx {xs:?} budget {bytes}"),
                    &dxc,
                    &rdx,
                    1e-5,
                    1e-5,
                );
                assert_close(
                    &format!("tiled dw {xs:?} budget {bytes}"),
                    &dws,
                    &rdw,
                    1e-4,
                    1e-4,
                );
                for threads in [2, 3] {
                    let got = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap()
                        .install(|| kernels(&g, &x32, &w32, &dy32));
                    assert!(
                        got == base,
                        "{xs:?} {ws:?} budget {bytes}: {threads} threads differ from 1 thread"
                    );
                }
            }
        }
    }

    #[test]
    fn stride1_input_gradient_as_forward_matches_col2im() {
        for (xs, ws, p) in [
            ([2, 6, 7, 5], [4, 3, 3, 3], cp(1, 1, 1, 2)),
            ([1, 3, 9, 8], [5, 3, 3, 2], cp(1, 2, 2, 1)),
            ([2, 4, 5, 5], [4, 1, 3, 3], cp(1, 0, 1, 4)),
        ] {
            let g = conv2d_geom("test", &xs, &ws, p).unwrap();
            assert!(backward_data_as_forward(&g).is_some(), "{p:?}");
            let (_, w, _) = data(3, xs, ws);
            let dy = rand_vec(4, g.n * g.o * g.out_plane());
            assert_close(
                &format!("dx paths {xs:?} {ws:?} {p:?}"),
                &conv_backward_data(&g, &dy, &w),
                &backward_data_col2im(&g, &dy, &w),
                1e-13,
                1e-13,
            );
        }
    }

    #[test]
    fn bad_shapes_are_errors_naming_the_op() {
        let x = Tensor::zeros(&[1, 4, 5, 5], DType::F32, &crate::Device::Cpu).unwrap();
        let w = |s: &[usize]| Tensor::zeros(s, DType::F32, &crate::Device::Cpu).unwrap();
        let err = |r: Result<Tensor>| r.unwrap_err().to_string();
        let d = Conv2dParams::default();
        assert!(err(x.conv2d(&w(&[2, 4, 3]), None, d)).contains("conv2d"));
        assert!(err(x
            .reshape(&[4, 5, 5])
            .unwrap()
            .conv2d(&w(&[2, 4, 3, 3]), None, d))
        .contains("[N, C, H, W]"));
        assert!(err(x.conv2d(&w(&[2, 3, 3, 3]), None, d)).contains("input channels"));
        assert!(err(x.conv2d(&w(&[3, 2, 3, 3]), None, cp(1, 0, 1, 2))).contains("groups"));
        assert!(err(x.conv2d(&w(&[2, 4, 3, 3]), None, cp(1, 0, 1, 3))).contains("groups"));
        assert!(err(x.conv2d(&w(&[2, 4, 7, 3]), None, d)).contains("padded input"));
        assert!(err(x.conv2d(&w(&[2, 4, 3, 3]), None, cp(1, 0, 3, 1))).contains("padded input"));
        assert!(err(x.conv2d(&w(&[2, 4, 3, 3]), Some(&w(&[3])), d)).contains("bias"));
        assert!(err(x.conv2d(&w(&[2, 4, 3, 3]), None, cp(0, 0, 1, 1))).contains("stride"));
        assert!(err(w(&[0, 4, 5, 5]).conv2d(&w(&[2, 4, 3, 3]), None, d)).contains("zero-sized"));
        assert!(
            err(x.conv2d(&w(&[2, 4, 3, 3]).to_dtype(DType::F64).unwrap(), None, d))
                .contains("dtype mismatch")
        );
        let gy = w(&[1, 2, 4, 4]);
        assert!(
            conv2d_backward(&x, &w(&[2, 4, 3, 3]), &gy, d, (true, true, true))
                .unwrap_err()
                .to_string()
                .contains("grad_out")
        );
        let t = ConvTranspose2dParams {
            stride: (2, 2),
            output_padding: (2, 0),
            ..Default::default()
        };
        assert!(err(x.conv_transpose2d(&w(&[4, 2, 3, 3]), None, t)).contains("output_padding"));
        assert!(
            err(x.conv_transpose2d(&w(&[3, 2, 3, 3]), None, Default::default()))
                .contains("input channels")
        );
        let crop = ConvTranspose2dParams {
            padding: (4, 4),
            ..Default::default()
        };
        assert!(err(x.conv_transpose2d(&w(&[4, 2, 3, 3]), None, crop)).contains("crops"));
    }
}
