//! [`super::rasterize`] for positions on a wgpu device, with the kernel of
//! `shaders/mesh_raster.wgsl`. The host does what the CPU path does before its per-pixel loop —
//! the triangle setups in f64 and the binning into 16×16 tiles — and uploads, per (tile, triangle)
//! entry in tile-list order, the edge values as planes in the tile's local pixel index (computed
//! in f64, rounded to f32: see the header of the WGSL for why) and the depth numerator; one
//! invocation per pixel walks its tile's list in id order (coverage, z-test with ties to the lower
//! id, barycentrics, depth in f32). The result is read back: a [`Rasterization`] is host data.
//!
//! Differences from the CPU path, by design: barycentrics and depths carry f32 rounding (~1e-6
//! relative for triangles that are not tiny on screen), and a pixel within rounding of a
//! triangle's edge, or where two depths are equal to f32 rounding, may pick the other triangle.
//! Bad input is found on the host, so errors are those of the CPU path.
//!
//! The kernels of `interpolate`, `texture` and `antialias` live in the `gpu_ops` module; their
//! compositions ([`families`], for validation) and `texture`'s gradient-scatter choice are
//! re-exported here.

use super::rasterize::{Binned, Setup};
use super::{pixel_ray, Rasterization, TILE};
use glam::DVec3;
use lgaa_render::Camera;
use lgaa_tensor::wgpu::{Binding, Family, WgpuDevice};
use lgaa_tensor::{Error, Result};

pub use super::gpu_ops::{families, set_grad_scatter, uses_float_atomics};
pub use lgaa_tensor::wgpu::GradScatter;

const OP: &str = "rasterize";

static FAMILY: Family = Family::new(
    "mesh_raster.wgsl",
    include_str!("../../../../shaders/mesh_raster.wgsl"),
);

/// The composed kernel source (the engine's prelude + `mesh_raster.wgsl`), for validation tests.
pub fn family_source() -> String {
    FAMILY.source()
}

/// `Tri` in mesh_raster.wgsl: the planes `a`, `b`, `c` and `info`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Tri {
    planes: [[f32; 4]; 3],
    info: [u32; 4],
}

/// The entry of triangle `id` in the tile whose first pixel centre has the ray `r0`.
fn tri(cam: &Camera, r0: DVec3, id: u32, s: &Setup) -> Tri {
    let plane = |f: &dyn Fn(DVec3) -> f64, w: f64| {
        [
            f(s.c[0]) as f32,
            f(s.c[1]) as f32,
            f(s.c[2]) as f32,
            w as f32,
        ]
    };
    Tri {
        planes: [
            plane(&|c| r0.dot(c), s.det),
            plane(&|c| c.x / cam.fx, 0.0),
            plane(&|c| c.y / cam.fy, 0.0),
        ],
        info: [
            id,
            s.x0 as u32 | (s.x1 as u32) << 16,
            s.y0 as u32 | (s.y1 as u32) << 16,
            0,
        ],
    }
}

/// Bytes of one view's buffers: (triangles, ranges, hits).
fn view_bytes(tiles: &[Vec<u32>], pixels: usize) -> (usize, usize, usize) {
    let entries: usize = tiles.iter().map(Vec::len).sum();
    (
        entries * size_of::<Tri>(),
        (tiles.len() + 1) * 4,
        pixels * 16,
    )
}

/// Rasterizes the binned views (`binned[v]` for `cameras[v]`, all of one size) on `d`.
pub(crate) fn rasterize(
    d: &WgpuDevice,
    cameras: &[Camera],
    binned: &[Binned],
) -> Result<Rasterization> {
    let (w, h) = (cameras[0].width, cameras[0].height);
    if w > 1 << 16 || h > 1 << 16 {
        return Err(Error::arg(
            OP,
            format!("cameras: {w}×{h} pixels, the wgpu rasterizer takes at most 65536 a side"),
        ));
    }
    let (tw, th) = (w.div_ceil(TILE), h.div_ceil(TILE));
    let tiles = tw * th;
    let pixels = w * h;
    // Views in chunks whose buffers each fit one binding (one dispatch and one read per chunk).
    let limit = d.binding_limit() as usize;
    let mut chunks: Vec<std::ops::Range<usize>> = vec![];
    let mut sum = (0, 0, 0);
    for (v, (_, t)) in binned.iter().enumerate() {
        let b = view_bytes(t, pixels);
        let next = (sum.0 + b.0, sum.1 + b.1, sum.2 + b.2);
        match chunks.last_mut() {
            Some(c) if next.0 <= limit && next.1 <= limit && next.2 <= limit => {
                c.end = v + 1;
                sum = next;
            }
            _ => {
                chunks.push(v..v + 1);
                sum = b;
            }
        }
    }
    let mut pending = vec![];
    for chunk in chunks {
        let views = chunk.len();
        let mut tris: Vec<Tri> = vec![];
        let mut ranges: Vec<u32> = Vec::with_capacity(views * tiles + 1);
        for v in chunk.clone() {
            let cam = &cameras[v];
            let (setups, lists) = &binned[v];
            for (t, list) in lists.iter().enumerate() {
                ranges.push(u32_of("tile-list entries", tris.len())?);
                let (bx, by) = ((t % tw) * TILE, (t / tw) * TILE);
                let r0 = pixel_ray(cam, bx as f64 + 0.5, by as f64 + 0.5);
                for &id in list {
                    let s = setups[id as usize].as_ref().unwrap(); // invariant: binned ⇒ set up
                    tris.push(tri(cam, r0, id, s));
                }
            }
        }
        ranges.push(u32_of("tile-list entries", tris.len())?);
        if tris.is_empty() {
            tris.push(bytemuck::Zeroable::zeroed()); // no empty bindings; no range points here
        }
        let params: Vec<u8> = [w, h, tw, th, views, 0, 0, 0]
            .iter()
            .map(|&x| u32_of("image size", x))
            .collect::<Result<Vec<u32>>>()?
            .into_iter()
            .flat_map(u32::to_le_bytes)
            .collect();
        let tri_buf = d.buffer_from_bytes(bytemuck::cast_slice(&tris))?;
        let range_buf = d.buffer_from_bytes(bytemuck::cast_slice(&ranges))?;
        let hits = d.zeroed_buffer(OP, views * pixels * 16)?;
        let groups = d.grid_for(views * tiles)?;
        d.dispatch_family(
            &FAMILY,
            "mesh_raster",
            &params,
            &[Binding(1, &tri_buf), Binding(2, &range_buf)],
            &[Binding(3, &hits)],
            groups,
        )?;
        pending.push((chunk, hits));
    }
    let n = cameras.len() * pixels;
    let mut rast = Rasterization {
        width: w,
        height: h,
        views: cameras.len(),
        tri_id: vec![-1; n],
        bary: vec![[0.0; 2]; n],
        depth: vec![0.0; n],
    };
    for (chunk, hits) in pending {
        let bytes = d.read_bytes(&hits, 0, (chunk.len() * pixels * 16) as u64)?;
        let words: Vec<u32> = bytemuck::pod_collect_to_vec(&bytes);
        let base = chunk.start * pixels;
        for (k, hit) in words.chunks_exact(4).enumerate() {
            let id = hit[0] as i32;
            if id < 0 {
                continue;
            }
            let p = base + k;
            rast.tri_id[p] = id;
            rast.bary[p] = [f32::from_bits(hit[1]) as f64, f32::from_bits(hit[2]) as f64];
            rast.depth[p] = f32::from_bits(hit[3]) as f64;
        }
    }
    Ok(rast)
}

fn u32_of(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| {
        Error::arg(
            OP,
            format!("{what} = {v} exceeds what the wgpu rasterizer addresses (2^32 − 1)"),
        )
    })
}
