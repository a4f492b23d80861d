//! Separable resampling of the last two dims through per-axis tap tables (shaders/resample.wgsl):
//! nearest 2× upsampling, bilinear resize and padding, forward and backward. The tables are built
//! by the device-generic ops (`crate::ops::resample::AxisTaps`, from the CPU's own tap rules) and
//! uploaded with each call; a backward pass uses the transposed tables.

use super::split::{split1, Join};
use super::{contiguous, f32_compute, kind, storage, tensor, u32_of, ELEM_WG};
use crate::ops::resample::AxisTaps;
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::RESAMPLE;
use crate::wgpu::WgpuDevice;
use crate::{Error, Result, Tensor};

/// `Resample` in resample.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ResampleParams {
    planes: u32,
    sh: u32,
    sw: u32,
    dh: u32,
    dw: u32,
    mode: u32,
    src_offset: u32,
    total: u32,
    row_off: u32,
    row_src: u32,
    row_w: u32,
    col_off: u32,
    col_src: u32,
    col_w: u32,
    _pad: [u32; 2],
}

/// Runs the kernel on `x` (contiguous, `[.., sh, sw]` with sh, sw the tables' source lengths).
fn run(
    d: &WgpuDevice,
    op: &'static str,
    x: &Tensor,
    rows: &AxisTaps,
    cols: &AxisTaps,
    mode: u32,
) -> Result<Tensor> {
    let r = x.rank();
    if r < 2 || x.shape()[r - 2] != rows.src_len || x.shape()[r - 1] != cols.src_len {
        return Err(Error::shape(
            op,
            format!(
                "input {:?} for tables over ({}, {}) (internal invariant)",
                x.shape(),
                rows.src_len,
                cols.src_len
            ),
        ));
    }
    let mut shape = x.shape().to_vec();
    (shape[r - 2], shape[r - 1]) = (rows.len(), cols.len());
    let n: usize = shape.iter().product();
    let half = mode == 2;
    let out = d.alloc(op, if half { n.div_ceil(2) * 4 } else { n * 4 })?;
    let dt = x.dtype();
    if n == 0 {
        return Ok(tensor(d, out, dt, &shape));
    }
    // The six tables in one buffer.
    let mut words: Vec<u32> = vec![];
    let mut put = |v: &[u32]| {
        let at = words.len() as u32;
        words.extend_from_slice(v);
        at
    };
    let f = |w: &[f32]| w.iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
    let (row_off, row_src, row_w) = (put(&rows.off), put(&rows.src), put(&f(&rows.w)));
    let (col_off, col_src, col_w) = (put(&cols.off), put(&cols.src), put(&f(&cols.w)));
    u32_of(op, "tap tables", words.len())?;
    let taps = d.upload(bytemuck::cast_slice(&words))?;
    let total = if half { n.div_ceil(2) } else { n };
    let p = ResampleParams {
        planes: u32_of(op, "planes", n / (rows.len() * cols.len()))?,
        sh: rows.src_len as u32,
        sw: cols.src_len as u32,
        dh: rows.len() as u32,
        dw: cols.len() as u32,
        mode,
        src_offset: u32_of(op, "offset", x.layout().offset())?,
        total: u32_of(op, "element count", total)?,
        row_off,
        row_src,
        row_w,
        col_off,
        col_src,
        col_w,
        _pad: [0; 2],
    };
    u32_of(op, "storage extent", x.layout().storage_extent())?;
    d.dispatch(
        &RESAMPLE,
        "resample",
        bytemuck::bytes_of(&p),
        &[Bind(1, storage(d, x, op)?.buffer()), Bind(2, &taps)],
        &[Bind(3, &out)],
        d.grid(total.div_ceil(ELEM_WG))?,
    )?;
    Ok(tensor(d, out, dt, &shape))
}

/// Moves elements bit for bit along the tables (unit taps, at most one per position; none gives
/// 0): padding and nearest upsampling, for every wgpu dtype.
pub(crate) fn resample_copy(
    d: &WgpuDevice,
    op: &'static str,
    x: &Tensor,
    rows: &AxisTaps,
    cols: &AxisTaps,
) -> Result<Tensor> {
    kind(op, x.dtype())?;
    let mode = if x.dtype().size_in_bytes() == 2 { 2 } else { 1 };
    by_planes(d, op, x, rows, cols, |p| {
        run(d, op, &contiguous(d, p)?, rows, cols, mode)
    })
}

/// `f` on `x` seen as `[planes, h, w]`, through `split` over the planes (which are independent),
/// its result reshaped to `x`'s leading dims and the tables' output size.
fn by_planes(
    d: &WgpuDevice,
    op: &'static str,
    x: &Tensor,
    rows: &AxisTaps,
    cols: &AxisTaps,
    f: impl Fn(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let r = x.rank();
    if r < 2 {
        return f(x);
    }
    let lead = &x.shape()[..r - 2];
    let planes: usize = lead.iter().product();
    let out_shape: Vec<usize> = lead
        .iter()
        .copied()
        .chain([rows.len(), cols.len()])
        .collect();
    let flat = x.reshape(&[planes, x.shape()[r - 2], x.shape()[r - 1]])?;
    let k = (planes > 1).then_some(0);
    split1(d, op, &[(&flat, k)], Join::Cat(0), |a| f(&a[0]))?.reshape(&out_shape)
}

/// The weighted sums of the tables in f32 (half inputs widened, the result rounded back once):
/// bilinear resize, and every backward pass.
pub(crate) fn resample_weighted(
    d: &WgpuDevice,
    op: &'static str,
    x: &Tensor,
    rows: &AxisTaps,
    cols: &AxisTaps,
) -> Result<Tensor> {
    storage(d, x, op)?;
    by_planes(d, op, x, rows, cols, |p| {
        let (xf, dt) = f32_compute(op, p)?;
        let xc = contiguous(d, &xf)?;
        run(d, op, &xc, rows, cols, 0)?.to_dtype(dt)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transposed_tables_list_each_reader_once_in_order() {
        let t = AxisTaps::bilinear(5, 12);
        let tt = t.transpose();
        assert_eq!(tt.len(), 5);
        assert_eq!(tt.src_len, 12);
        assert_eq!(tt.src.len(), t.src.len());
        for s in 0..5 {
            let readers = &tt.src[tt.off[s] as usize..tt.off[s + 1] as usize];
            assert!(readers.windows(2).all(|w| w[0] <= w[1]), "{readers:?}");
            for &dd in readers {
                let fwd = &t.src[t.off[dd as usize] as usize..t.off[dd as usize + 1] as usize];
                assert!(fwd.contains(&(s as u32)));
            }
        }
    }
}
