//! Initial textures: the 2DGS's straight albedo, metallic and roughness renders unprojected onto
//! the UV-mapped mesh [paper], with the paper's conservative prior — albedo 0, metallic 0,
//! roughness 1 — for what no view saw and for surface the geometry stages created.
//!
//! Per texel covered by a face in UV space (texel `k` of `N` centred at `(k + 0.5)/N`; a texel
//! inside several faces' closures goes to the lowest face index; texels within one texel of a face
//! take its closest point, see [`cover_texels`]), with surface point `p` and interpolated unit
//! normal `n`:
//! - a rig view counts when `p` projects into it in front of the camera, the mesh's own depth at
//!   that pixel is within `visibility_eps` of `p`'s depth (the mesh is not hiding `p`), and the
//!   2DGS alpha there (bilinear) is at least `alpha_threshold`;
//! - its weight is `max(0, n·d)²` with `d` the unit vector from `p` to the camera, its value the
//!   bilinear sample of the straight renders; the texel gets the weighted mean;
//! - a texel with no weight, or whose `p` is farther than `new_surface_distance` from the surface
//!   the splats' own depths produced (the cleaned TSDF mesh: anything else was invented by the hull
//!   and remeshing, e.g. a filled hole), gets the prior, byte for byte: albedo (0, 0, 0),
//!   metallic-roughness (255, 255, 0).
//!
//! Texels outside every face are filled by `dilate_texels` passes of the mean of their filled
//! 8-neighbours (so bilinear and mip sampling at chart borders does not pull in black) and are
//! the prior where the passes do not reach; dilation never writes a covered texel.
//! `valid_mask` marks the texels whose value came from observations.

use crate::raster::rasterize;
use crate::rig::RigView;
use crate::uv::{vertex_normals, UvAtlas};
use crate::TriMesh;
use glam::{DVec2, DVec3};
use image::{GrayImage, RgbImage};
use lgaa_tensor::{Error, Result, Tensor};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The prior's bytes [paper]: albedo black.
pub const PRIOR_ALBEDO: [u8; 3] = [0, 0, 0];
/// The prior's bytes [paper]: occlusion unused (255), roughness 1 (255), metallic 0.
pub const PRIOR_MR: [u8; 3] = [255, 255, 0];

/// Settings of [`bake`] (the `[bake]` section of the mesh config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BakeSettings {
    /// Largest |mesh depth − point depth| at which a view sees a texel's point (1.25 voxels).
    pub visibility_eps: f64,
    /// Smallest 2DGS alpha at the projected point for a view to count.
    pub alpha_threshold: f64,
    /// Points farther than this from the TSDF surface are new surface and get the prior (2 voxels).
    pub new_surface_distance: f64,
    /// Passes of dilation into the texels outside every face.
    pub dilate_texels: usize,
}

impl Default for BakeSettings {
    fn default() -> Self {
        BakeSettings {
            visibility_eps: 0.01,
            alpha_threshold: 0.5,
            new_surface_distance: 0.016,
            dilate_texels: 8,
        }
    }
}

impl BakeSettings {
    pub fn validate(&self) -> Result<()> {
        const WHAT: &str = "mesh config";
        let positive = [
            ("bake.visibility_eps", self.visibility_eps),
            ("bake.new_surface_distance", self.new_surface_distance),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::arg(
                    WHAT,
                    format!("{key}: {v} is not a positive number"),
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.alpha_threshold) {
            return Err(Error::arg(
                WHAT,
                format!(
                    "bake.alpha_threshold: {} is outside [0, 1]",
                    self.alpha_threshold
                ),
            ));
        }
        if self.dilate_texels > 1024 {
            return Err(Error::arg(
                WHAT,
                format!("bake.dilate_texels: {} is above 1024", self.dilate_texels),
            ));
        }
        Ok(())
    }
}

/// The baked textures and what `mesh.json` records of them.
#[derive(Clone, Debug)]
pub struct Baked {
    /// sRGB base colour (the splats' albedo as stored).
    pub albedo: RgbImage,
    /// Linear; G roughness, B metallic, R 255.
    pub mr: RgbImage,
    /// 255 where the texel's value came from observations, 0 elsewhere.
    pub valid_mask: GrayImage,
    pub report: BakeReport,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BakeReport {
    pub size: usize,
    /// Texels inside a face.
    pub covered_texels: usize,
    /// Covered texels with observations.
    pub seen_texels: usize,
    /// Covered texels given the prior because no view saw them.
    pub unseen_texels: usize,
    /// Covered texels given the prior as new surface (far from the TSDF mesh).
    pub new_surface_texels: usize,
    /// `seen_texels / covered_texels`.
    pub seen_fraction: f64,
    pub s: f64,
}

/// Per texel of the atlas, the face whose UV triangle holds its centre and the barycentrics there.
pub struct TexelCover {
    pub size: usize,
    /// `−1` outside every face.
    pub face: Vec<i32>,
    pub bary: Vec<[f64; 3]>,
}

/// Rasterizes the atlas's UV triangles at `size × size` texel centres (closed triangles; the
/// lowest face index wins a texel on a shared edge), then gives every texel still empty whose
/// centre lies within [`RING`] texels of a face the nearest face's closest point (the lowest index
/// among equally near faces). The ring matters twice: a chart smaller than a texel holds no texel
/// centre and would otherwise show whatever dilation brings from the chart next to it in the
/// atlas, and bilinear lookups at a chart's border read surface values instead of dilated ones.
/// Charts are `2·margin_texels` apart, so with the default margin of 2 no ring reaches another
/// chart.
pub fn cover_texels(atlas: &UvAtlas, size: usize) -> TexelCover {
    let n = size as f64;
    let rows: Vec<(Vec<i32>, Vec<[f64; 3]>)> = (0..size)
        .into_par_iter()
        .map(|y| {
            let mut face = vec![-1i32; size];
            let mut bary = vec![[0.0; 3]; size];
            let yc = (y as f64 + 0.5) / n;
            for (f, tri) in atlas.corner_uv.iter().enumerate() {
                let lo = tri[0].y.min(tri[1].y).min(tri[2].y);
                let hi = tri[0].y.max(tri[1].y).max(tri[2].y);
                if yc < lo || yc > hi {
                    continue;
                }
                let area = (tri[1] - tri[0]).perp_dot(tri[2] - tri[0]);
                if area == 0.0 || !area.is_finite() {
                    continue;
                }
                let xl = tri[0].x.min(tri[1].x).min(tri[2].x);
                let xh = tri[0].x.max(tri[1].x).max(tri[2].x);
                let x0 = ((xl * n - 0.5).ceil().max(0.0)) as usize;
                let x1 = ((xh * n - 0.5).floor().min(n - 1.0)) as i64;
                for x in x0 as i64..=x1 {
                    let x = x as usize;
                    if face[x] >= 0 {
                        continue;
                    }
                    let c = DVec2::new((x as f64 + 0.5) / n, yc);
                    // Barycentric k is the signed area opposite corner k over the whole.
                    let b = [0, 1, 2].map(|k| {
                        let (p, q) = (tri[(k + 1) % 3], tri[(k + 2) % 3]);
                        (q - p).perp_dot(c - p) / area
                    });
                    if b.iter().all(|&v| v >= 0.0) {
                        face[x] = f as i32;
                        bary[x] = b;
                    }
                }
            }
            ring(atlas, y, size, &mut face, &mut bary);
            (face, bary)
        })
        .collect();
    let mut cover = TexelCover {
        size,
        face: Vec::with_capacity(size * size),
        bary: Vec::with_capacity(size * size),
    };
    for (f, b) in rows {
        cover.face.extend(f);
        cover.bary.extend(b);
    }
    cover
}

/// Texels a chart's texels reach beyond its faces (see [`cover_texels`]).
pub const RING: f64 = 1.0;

/// The closest point of the 2D triangle `t` to `c`: its distance and barycentrics.
fn closest_on_triangle(t: &[DVec2; 3], c: DVec2) -> (f64, [f64; 3]) {
    let mut best = (f64::INFINITY, [0.0; 3]);
    for k in 0..3 {
        let (a, b) = (t[k], t[(k + 1) % 3]);
        let e = b - a;
        let len2 = e.length_squared();
        let s = if len2 > 0.0 {
            ((c - a).dot(e) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let d = (a + e * s - c).length();
        if d < best.0 {
            let mut w = [0.0; 3];
            w[k] = 1.0 - s;
            w[(k + 1) % 3] = s;
            best = (d, w);
        }
    }
    best
}

/// The ring pass of [`cover_texels`] over row `y`.
fn ring(atlas: &UvAtlas, y: usize, size: usize, face: &mut [i32], bary: &mut [[f64; 3]]) {
    let n = size as f64;
    let r = RING / n;
    let yc = (y as f64 + 0.5) / n;
    if face.iter().all(|&f| f >= 0) {
        return;
    }
    let mut dist = vec![f64::INFINITY; size];
    for (f, tri) in atlas.corner_uv.iter().enumerate() {
        let lo = tri[0].min(tri[1]).min(tri[2]) - DVec2::splat(r);
        let hi = tri[0].max(tri[1]).max(tri[2]) + DVec2::splat(r);
        if yc < lo.y || yc > hi.y {
            continue;
        }
        let x0 = ((lo.x * n - 0.5).ceil().max(0.0)) as usize;
        let x1 = ((hi.x * n - 0.5).floor().min(n - 1.0)) as i64;
        for x in x0 as i64..=x1 {
            let x = x as usize;
            if face[x] >= 0 && dist[x].is_infinite() {
                continue; // a face's own texel
            }
            let c = DVec2::new((x as f64 + 0.5) / n, yc);
            let (d, b) = closest_on_triangle(tri, c);
            if d <= r && d < dist[x] {
                dist[x] = d;
                face[x] = f as i32;
                bary[x] = b;
            }
        }
    }
}

/// Bilinear sample of channel-planar `img` (`[C, H, W]`) at continuous pixel coordinates (pixel
/// `(i, j)` centred at `(i + 0.5, j + 0.5)`), clamped to the edge.
pub(crate) fn bilinear(img: &[f32], c: usize, w: usize, h: usize, x: f64, y: f64) -> f64 {
    let tap = |t: f64, n: usize| {
        let s = t - 0.5;
        let f0 = s.floor();
        let i0 = (f0.clamp(-1.0, n as f64) as i64).clamp(0, n as i64 - 1) as usize;
        let i1 = ((f0.clamp(-1.0, n as f64) as i64) + 1).clamp(0, n as i64 - 1) as usize;
        (i0, i1, s - f0)
    };
    let (x0, x1, fx) = tap(x, w);
    let (y0, y1, fy) = tap(y, h);
    let base = c * w * h;
    let at = |xx: usize, yy: usize| img[base + yy * w + xx] as f64;
    (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x1, y0))
        + fy * ((1.0 - fx) * at(x0, y1) + fx * at(x1, y1))
}

/// A uniform grid over a mesh's triangles for "is any face within `r` of `p`" queries.
pub struct NearSurface {
    tris: Vec<[DVec3; 3]>,
    lo: DVec3,
    cell: f64,
    dims: [usize; 3],
    /// Per cell, the triangles whose bounding boxes (grown by the cell size) touch it.
    cells: Vec<Vec<u32>>,
}

impl NearSurface {
    /// Indexes `mesh` for queries of radius up to `radius`.
    pub fn new(mesh: &TriMesh, radius: f64) -> NearSurface {
        let tris: Vec<[DVec3; 3]> = mesh
            .faces
            .iter()
            .map(|f| f.map(|i| mesh.vertices[i as usize]))
            .collect();
        let (lo, hi) = mesh.bounds().unwrap_or((DVec3::ZERO, DVec3::ZERO));
        // At least twice the radius, and coarse enough for at most ~MAX_CELLS per axis: a cell
        // holds every face within the radius of it, so any size is correct, only slower.
        const MAX_CELLS: f64 = 128.0;
        let extent = (hi - lo).max_element();
        let cell = (radius.max(1e-9) * 2.0).max(extent / MAX_CELLS);
        let lo = lo - DVec3::splat(cell);
        let span = hi + DVec3::splat(cell) - lo;
        let dims = [span.x, span.y, span.z].map(|s| ((s / cell).ceil() as usize).max(1));
        let mut cells = vec![vec![]; dims[0] * dims[1] * dims[2]];
        let idx = |p: DVec3, d: &[usize; 3]| -> [usize; 3] {
            let q = (p - lo) / cell;
            [q.x, q.y, q.z]
                .iter()
                .zip(d)
                .map(|(v, n)| (v.floor().max(0.0) as usize).min(n - 1))
                .collect::<Vec<_>>()
                .try_into()
                .unwrap_or([0; 3])
        };
        for (t, [a, b, c]) in tris.iter().enumerate() {
            let r = DVec3::splat(radius);
            let i0 = idx(a.min(*b).min(*c) - r, &dims);
            let i1 = idx(a.max(*b).max(*c) + r, &dims);
            for i in i0[0]..=i1[0] {
                for j in i0[1]..=i1[1] {
                    for k in i0[2]..=i1[2] {
                        cells[(i * dims[1] + j) * dims[2] + k].push(t as u32);
                    }
                }
            }
        }
        NearSurface {
            tris,
            lo,
            cell,
            dims,
            cells,
        }
    }

    /// Whether a face lies within `r` (at most the radius given to [`NearSurface::new`]) of `p`.
    pub fn within(&self, p: DVec3, r: f64) -> bool {
        let q = (p - self.lo) / self.cell;
        let ijk = [q.x, q.y, q.z];
        if ijk
            .iter()
            .zip(&self.dims)
            .any(|(v, &n)| !(*v >= 0.0 && *v < n as f64))
        {
            return false;
        }
        let [i, j, k] = [0, 1, 2].map(|a| ijk[a] as usize);
        self.cells[(i * self.dims[1] + j) * self.dims[2] + k]
            .iter()
            .any(|&t| {
                let [a, b, c] = self.tris[t as usize];
                crate::metrics::point_triangle_distance(p, a, b, c) <= r
            })
    }
}

/// Bakes the textures of `mesh` with `atlas` from the rig `views` (see the module doc).
/// `tsdf_surface` is the surface the splats' depths produced; `None` treats every point as seen
/// surface (no new-surface detection).
pub fn bake(
    mesh: &TriMesh,
    atlas: &UvAtlas,
    views: &[RigView],
    tsdf_surface: Option<&TriMesh>,
    size: usize,
    settings: &BakeSettings,
) -> Result<Baked> {
    const OP: &str = "mesh bake";
    settings.validate()?;
    mesh.validate(OP)?;
    if atlas.corner_uv.len() != mesh.faces.len() {
        return Err(Error::arg(
            OP,
            format!(
                "the UV atlas has {} faces, the mesh {}",
                atlas.corner_uv.len(),
                mesh.faces.len()
            ),
        ));
    }
    if !size.is_power_of_two() || !(16..=16384).contains(&size) {
        return Err(Error::arg(
            OP,
            format!("texture size {size} is not a power of two from 16 to 16384"),
        ));
    }
    if views.is_empty() {
        return Err(Error::arg(OP, "no rig views to bake from"));
    }
    let t0 = std::time::Instant::now();
    let cameras: Vec<_> = views.iter().map(|v| v.camera).collect();
    let flat: Vec<f64> = mesh.vertices.iter().flat_map(|v| v.to_array()).collect();
    let positions = Tensor::from_vec(flat, &[mesh.vertices.len(), 3])?;
    let rast = rasterize(&positions, &mesh.faces, &cameras)?;
    let normals = vertex_normals(&mesh.vertices, &mesh.faces);
    let cover = cover_texels(atlas, size);
    let near = tsdf_surface.map(|s| NearSurface::new(s, settings.new_surface_distance));

    /// What a covered texel gets: observations, or the prior and why.
    #[derive(Clone, Copy)]
    enum Texel {
        Empty,
        Seen([f64; 5]),
        Unseen,
        New,
    }
    let (w, h) = (rast.width, rast.height);
    let texels: Vec<Texel> = (0..size * size)
        .into_par_iter()
        .map(|t| {
            let f = cover.face[t];
            if f < 0 {
                return Texel::Empty;
            }
            let face = mesh.faces[f as usize];
            let b = cover.bary[t];
            let p: DVec3 = (0..3).map(|k| mesh.vertices[face[k] as usize] * b[k]).sum();
            if let Some(near) = &near {
                if !near.within(p, settings.new_surface_distance) {
                    return Texel::New;
                }
            }
            let nsum: DVec3 = (0..3).map(|k| normals[face[k] as usize] * b[k]).sum();
            let n = nsum.normalize_or(
                mesh.face_normal_unnormalised(f as usize)
                    .normalize_or_zero(),
            );
            let (mut acc, mut wsum) = ([0.0f64; 5], 0.0f64);
            for (v, view) in views.iter().enumerate() {
                let cam = &view.camera;
                let pc = cam.to_camera(p);
                if pc.z <= 0.0 {
                    continue;
                }
                let x = cam.fx * pc.x / pc.z + cam.cx;
                let y = cam.fy * pc.y / pc.z + cam.cy;
                if !(x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64) {
                    continue;
                }
                let pix = v * w * h + (y as usize) * w + x as usize;
                if rast.tri_id[pix] < 0 || (rast.depth[pix] - pc.z).abs() >= settings.visibility_eps
                {
                    continue;
                }
                if bilinear(&view.alpha, 0, w, h, x, y) < settings.alpha_threshold {
                    continue;
                }
                let d = (cam.centre() - p).normalize();
                let wt = n.dot(d).max(0.0).powi(2);
                if wt == 0.0 {
                    continue;
                }
                for c in 0..3 {
                    acc[c] += wt * bilinear(&view.albedo, c, w, h, x, y);
                }
                acc[3] += wt * bilinear(&view.metallic, 0, w, h, x, y);
                acc[4] += wt * bilinear(&view.roughness, 0, w, h, x, y);
                wsum += wt;
            }
            if wsum > 0.0 {
                Texel::Seen(acc.map(|a| a / wsum))
            } else {
                Texel::Unseen
            }
        })
        .collect();

    let byte = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    let mut report = BakeReport {
        size,
        ..BakeReport::default()
    };
    // Values as bytes [albedo r, g, b, roughness, metallic]; `None` = not yet filled.
    let prior = [0u8, 0, 0, PRIOR_MR[1], PRIOR_MR[2]];
    let mut val: Vec<Option<[u8; 5]>> = Vec::with_capacity(size * size);
    let mut valid = vec![0u8; size * size];
    for (t, tex) in texels.iter().enumerate() {
        val.push(match tex {
            Texel::Empty => None,
            Texel::Seen(v) => {
                report.covered_texels += 1;
                report.seen_texels += 1;
                valid[t] = 255;
                Some([byte(v[0]), byte(v[1]), byte(v[2]), byte(v[4]), byte(v[3])])
            }
            Texel::Unseen => {
                report.covered_texels += 1;
                report.unseen_texels += 1;
                Some(prior)
            }
            Texel::New => {
                report.covered_texels += 1;
                report.new_surface_texels += 1;
                Some(prior)
            }
        });
    }
    dilate(&mut val, size, settings.dilate_texels);
    let mut albedo = RgbImage::new(size as u32, size as u32);
    let mut mr = RgbImage::new(size as u32, size as u32);
    for (t, v) in val.iter().enumerate() {
        let v = v.unwrap_or(prior);
        let (x, y) = ((t % size) as u32, (t / size) as u32);
        albedo.put_pixel(x, y, image::Rgb([v[0], v[1], v[2]]));
        mr.put_pixel(x, y, image::Rgb([PRIOR_MR[0], v[3], v[4]]));
    }
    report.seen_fraction = if report.covered_texels > 0 {
        report.seen_texels as f64 / report.covered_texels as f64
    } else {
        0.0
    };
    report.s = t0.elapsed().as_secs_f64();
    let valid_mask = GrayImage::from_raw(size as u32, size as u32, valid)
        .ok_or_else(|| Error::arg(OP, "internal: valid mask size"))?;
    Ok(Baked {
        albedo,
        mr,
        valid_mask,
        report,
    })
}

/// `passes` rounds of filling every empty texel that has filled 8-neighbours with their rounded
/// mean (each round reads the previous round's state, so the result does not depend on order).
fn dilate(val: &mut [Option<[u8; 5]>], size: usize, passes: usize) {
    for _ in 0..passes {
        let prev = val.to_vec();
        let mut changed = false;
        for y in 0..size {
            for x in 0..size {
                let t = y * size + x;
                if prev[t].is_some() {
                    continue;
                }
                let (mut sum, mut n) = ([0u32; 5], 0u32);
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if (dx, dy) == (0, 0)
                            || xx < 0
                            || yy < 0
                            || xx >= size as i64
                            || yy >= size as i64
                        {
                            continue;
                        }
                        if let Some(v) = prev[yy as usize * size + xx as usize] {
                            for c in 0..5 {
                                sum[c] += v[c] as u32;
                            }
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    val[t] = Some(sum.map(|s| ((s + n / 2) / n) as u8));
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_surface_agrees_with_brute_force_at_any_scale() {
        // A tetrahedron-like cap at unit scale and the same 50× larger (where the grid must coarsen
        // its cells), queried at random points near and far from it.
        for scale in [1.0, 50.0] {
            let m = TriMesh::new(
                vec![
                    DVec3::ZERO,
                    DVec3::X * scale,
                    DVec3::Y * scale,
                    DVec3::new(0.3, 0.3, 0.8) * scale,
                ],
                vec![[1, 2, 3], [0, 2, 1], [0, 1, 3]],
            );
            // The same radius at both scales: at 50× the grid's cells are coarser than 2r.
            let r = 0.016;
            let near = NearSurface::new(&m, r);
            let mut state = 0x9E37_79B9_7F4A_7C15u64;
            let mut u = || {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as f64 / (1u64 << 53) as f64
            };
            // Half in the bounding box, half within 2r of the surface.
            let mut pts: Vec<DVec3> = (0..2000)
                .map(|_| DVec3::new(u(), u(), u()) * 1.2 * scale - DVec3::splat(0.1 * scale))
                .collect();
            for q in crate::metrics::sample_surface(&m, 2000, 1) {
                pts.push(q + (DVec3::new(u(), u(), u()) - DVec3::splat(0.5)) * 4.0 * r);
            }
            let exact = crate::metrics::point_mesh_distances(&pts, &m);
            let mut inside = 0;
            for (p, d) in pts.iter().zip(&exact) {
                assert_eq!(
                    near.within(*p, r),
                    *d <= r,
                    "scale {scale}: {p} at distance {d}"
                );
                inside += usize::from(*d <= r);
            }
            assert!(
                inside > 20,
                "scale {scale}: only {inside} points near the surface"
            );
        }
    }
}
