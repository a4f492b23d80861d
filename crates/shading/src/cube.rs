//! Cube maps: face geometry, seamless texel addressing, texel solid angles, and the environment
//! preprocessing of docs/facts.md §7 (2×2 mips, cosine-convolved irradiance, GGX-prefiltered specular levels).
//!
//! Conventions (nvdiffrec's `cube_to_dir`, i.e. the OpenGL cube-map table, y up):
//! faces in the order +X, −X, +Y, −Y, +Z, −Z; a face texel at row `j`, column `i` of an `S×S` face
//! has face coordinates `sc = 2(i + ½)/S − 1`, `tc = 2(j + ½)/S − 1` and direction
//! `+X: (1, −tc, −sc)`, `−X: (−1, −tc, sc)`, `+Y: (sc, 1, tc)`, `−Y: (sc, −1, −tc)`,
//! `+Z: (sc, −tc, 1)`, `−Z: (−sc, −tc, −1)`. A direction belongs to the face of its largest
//! absolute component; ties go to x, then y, then z. Data is stored `[6, S, S, C]`, row-major.
//!
//! Seams. A bilinear footprint that leaves a face reads the neighbouring face: a texel one step past
//! an edge is the neighbour's edge texel at the same position along the shared edge (found by
//! projecting the virtual texel centre onto the cube, which lands inside that texel), and a texel
//! past a corner (outside in both axes) is the mean of the three texels that meet at the cube corner
//! (as nvdiffrast's seamless cube sampling). The sampled value is therefore continuous across edges.

use lgaa_tensor::{Error, Result};
use rayon::prelude::*;

pub const FACES: usize = 6;

/// Face axes: major axis `k` with sign `sign`; `sc = a·d[p] / |d[k]|`, `tc = b·d[q] / |d[k]|`.
#[derive(Clone, Copy)]
pub(crate) struct FaceAxes {
    pub k: usize,
    pub sign: f64,
    pub p: usize,
    pub a: f64,
    pub q: usize,
    pub b: f64,
}

pub(crate) const AXES: [FaceAxes; 6] = [
    FaceAxes {
        k: 0,
        sign: 1.0,
        p: 2,
        a: -1.0,
        q: 1,
        b: -1.0,
    },
    FaceAxes {
        k: 0,
        sign: -1.0,
        p: 2,
        a: 1.0,
        q: 1,
        b: -1.0,
    },
    FaceAxes {
        k: 1,
        sign: 1.0,
        p: 0,
        a: 1.0,
        q: 2,
        b: 1.0,
    },
    FaceAxes {
        k: 1,
        sign: -1.0,
        p: 0,
        a: 1.0,
        q: 2,
        b: -1.0,
    },
    FaceAxes {
        k: 2,
        sign: 1.0,
        p: 0,
        a: 1.0,
        q: 1,
        b: -1.0,
    },
    FaceAxes {
        k: 2,
        sign: -1.0,
        p: 0,
        a: -1.0,
        q: 1,
        b: -1.0,
    },
];

/// The (unnormalised) direction of face `f` at face coordinates `(sc, tc)`.
pub fn face_dir(f: usize, sc: f64, tc: f64) -> [f64; 3] {
    let ax = AXES[f];
    let mut d = [0.0; 3];
    d[ax.k] = ax.sign;
    d[ax.p] = ax.a * sc;
    d[ax.q] = ax.b * tc;
    d
}

/// The face of a non-zero direction and its face coordinates `(sc, tc)` in [−1, 1].
pub fn dir_to_face(d: [f64; 3]) -> (usize, f64, f64) {
    let (x, y, z) = (d[0].abs(), d[1].abs(), d[2].abs());
    let k = if x >= y && x >= z {
        0
    } else if y >= z {
        1
    } else {
        2
    };
    let f = 2 * k + usize::from(d[k] < 0.0);
    let ax = AXES[f];
    let ma = d[k].abs();
    (f, ax.a * d[ax.p] / ma, ax.b * d[ax.q] / ma)
}

/// Face coordinate of texel centre `i` on an `s`-texel face.
#[inline]
pub fn texel_coord(i: isize, s: usize) -> f64 {
    2.0 * (i as f64 + 0.5) / s as f64 - 1.0
}

/// Up to three texels (flat `face·S² + row·S + col` indices) whose mean is the value of texel
/// (`row`, `col`) of face `f`, where `row` and `col` may lie one step outside the face.
pub(crate) fn seamless_texel(f: usize, row: isize, col: isize, s: usize) -> ([usize; 3], usize) {
    let si = s as isize;
    let inside = |v: isize| (0..si).contains(&v);
    let flat = |f: usize, r: isize, c: isize| f * s * s + r as usize * s + c as usize;
    match (inside(row), inside(col)) {
        (true, true) => ([flat(f, row, col), 0, 0], 1),
        (true, false) | (false, true) => ([across_edge(f, row, col, s), 0, 0], 1),
        (false, false) => {
            let (rc, cc) = (row.clamp(0, si - 1), col.clamp(0, si - 1));
            (
                [
                    flat(f, rc, cc),
                    across_edge(f, rc, col, s),
                    across_edge(f, row, cc, s),
                ],
                3,
            )
        }
    }
}

/// The neighbour-face texel for a texel one step past exactly one edge of face `f`. The virtual
/// centre lies 1/S past the edge, so its projection onto the neighbour is inside the neighbour's edge
/// texel and within a third of a texel of its centre along the edge (exact for any S).
fn across_edge(f: usize, row: isize, col: isize, s: usize) -> usize {
    let d = face_dir(f, texel_coord(col, s), texel_coord(row, s));
    let (g, sc, tc) = dir_to_face(d);
    let idx =
        |c: f64| (((c + 1.0) * 0.5 * s as f64).floor() as isize).clamp(0, s as isize - 1) as usize;
    g * s * s + idx(tc) * s + idx(sc)
}

/// Solid angle of texel (`row`, `col`) of an `s`-texel face (exact: ∫ dx dy / (1 + x² + y²)^{3/2}).
pub fn texel_solid_angle(row: usize, col: usize, s: usize) -> f64 {
    let area = |x: f64, y: f64| (x * y).atan2((x * x + y * y + 1.0).sqrt());
    let h = 2.0 / s as f64;
    let (x0, y0) = (col as f64 * h - 1.0, row as f64 * h - 1.0);
    let (x1, y1) = (x0 + h, y0 + h);
    area(x0, y0) - area(x0, y1) - area(x1, y0) + area(x1, y1)
}

fn normalize(d: [f64; 3]) -> [f64; 3] {
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    [d[0] / n, d[1] / n, d[2] / n]
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// A cube map `[6, S, S, C]` in f64.
#[derive(Clone, Debug)]
pub struct CubeMap {
    pub size: usize,
    pub channels: usize,
    pub data: Vec<f64>,
}

/// Unit texel-centre directions and solid angles of an `s`-texel cube, face-major.
struct TexelTable {
    dirs: Vec<[f64; 3]>,
    omega: Vec<f64>,
}

impl TexelTable {
    fn new(s: usize) -> TexelTable {
        let mut dirs = Vec::with_capacity(FACES * s * s);
        let mut omega = Vec::with_capacity(FACES * s * s);
        for f in 0..FACES {
            for r in 0..s {
                for c in 0..s {
                    dirs.push(normalize(face_dir(
                        f,
                        texel_coord(c as isize, s),
                        texel_coord(r as isize, s),
                    )));
                    omega.push(texel_solid_angle(r, c, s));
                }
            }
        }
        TexelTable { dirs, omega }
    }
}

impl CubeMap {
    pub fn new(size: usize, channels: usize, data: Vec<f64>) -> Result<CubeMap> {
        if size == 0 || channels == 0 || data.len() != FACES * size * size * channels {
            return Err(Error::shape(
                "CubeMap",
                format!("{} values for [6, {size}, {size}, {channels}]", data.len()),
            ));
        }
        Ok(CubeMap {
            size,
            channels,
            data,
        })
    }

    /// Cube of `size` by evaluating `f(unit direction)` at every texel centre.
    pub fn from_fn(
        size: usize,
        channels: usize,
        f: impl Fn([f64; 3], &mut [f64]) + Sync,
    ) -> CubeMap {
        let mut data = vec![0.0; FACES * size * size * channels];
        data.par_chunks_mut(size * channels)
            .enumerate()
            .for_each(|(fr, row)| {
                let (face, r) = (fr / size, fr % size);
                for c in 0..size {
                    let d = normalize(face_dir(
                        face,
                        texel_coord(c as isize, size),
                        texel_coord(r as isize, size),
                    ));
                    f(d, &mut row[c * channels..(c + 1) * channels]);
                }
            });
        CubeMap {
            size,
            channels,
            data,
        }
    }

    /// The next mip level by 2×2 averaging within each face (docs/facts.md §7).
    pub fn downsample(&self) -> Result<CubeMap> {
        let (s, ch) = (self.size, self.channels);
        if s < 2 || s % 2 != 0 {
            return Err(Error::arg(
                "CubeMap::downsample",
                format!("face size {s} is not even"),
            ));
        }
        let h = s / 2;
        let mut data = vec![0.0; FACES * h * h * ch];
        for f in 0..FACES {
            for r in 0..h {
                for c in 0..h {
                    for k in 0..ch {
                        let at = |rr: usize, cc: usize| self.data[((f * s + rr) * s + cc) * ch + k];
                        data[((f * h + r) * h + c) * ch + k] = 0.25
                            * (at(2 * r, 2 * c)
                                + at(2 * r, 2 * c + 1)
                                + at(2 * r + 1, 2 * c)
                                + at(2 * r + 1, 2 * c + 1));
                    }
                }
            }
        }
        Ok(CubeMap {
            size: h,
            channels: ch,
            data,
        })
    }

    /// Diffuse irradiance at this cube's resolution (see [`SphericalFilter::irradiance`]).
    pub fn irradiance(&self) -> CubeMap {
        self.filtered(&SphericalFilter::irradiance(self.size))
    }

    /// GGX-prefiltered radiance for roughness `roughness` (see [`SphericalFilter::ggx`]).
    pub fn prefilter_ggx(&self, roughness: f64, cutoff: f64) -> Result<CubeMap> {
        Ok(self.filtered(&SphericalFilter::ggx(self.size, roughness, cutoff)?))
    }

    fn filtered(&self, f: &SphericalFilter) -> CubeMap {
        CubeMap {
            size: self.size,
            channels: self.channels,
            data: f.apply(&self.data, self.channels),
        }
    }
}

/// The kernel of a [`SphericalFilter`], a function of `n·l` only.
#[derive(Clone, Copy, Debug)]
enum Kernel {
    /// `max(n·l, 0)`.
    Cosine,
    /// GGX `D(α; n·h)·(n·l)` with `(n·h)² = (1 + n·l)/2`, zero below `cos_cut`.
    Ggx { a2: f64, cos_cut: f64 },
}

impl Kernel {
    #[inline]
    fn weight(self, nl: f64) -> f64 {
        match self {
            Kernel::Cosine => nl.max(0.0),
            Kernel::Ggx { a2, cos_cut } => {
                if nl <= 0.0 || nl < cos_cut {
                    return 0.0;
                }
                let nh2 = 0.5 * (1.0 + nl);
                let den = (a2 - 1.0) * nh2 + 1.0;
                a2 / (std::f64::consts::PI * den * den) * nl
            }
        }
    }

    /// Below this `n·l` the kernel is zero (−1: nowhere).
    fn cos_cut(self) -> f64 {
        match self {
            Kernel::Cosine => 0.0,
            Kernel::Ggx { cos_cut, .. } => cos_cut,
        }
    }
}

/// A source tile of the prefilter: face, rows r0..=r1, cols c0..=c1, centre direction, angular
/// radius.
type SourceTile = (usize, usize, usize, usize, usize, [f64; 3], f64);

/// A normalised spherical convolution on an `S`-texel cube, a fixed linear map of the texels:
/// `out_i = Σ_j k(n_i·l_j)·Ω_j·x_j / W_i` with `W_i = Σ_j k(n_i·l_j)·Ω_j` (texel-centre directions `n`,
/// `l`, solid angles `Ω`). Normalising by the discrete weight sum makes a uniform map a fixed point.
/// [`SphericalFilter::apply_transpose`] is the exact adjoint, which back-propagates through the
/// environment preprocessing into the base cube.
pub struct SphericalFilter {
    size: usize,
    kernel: Kernel,
    table: TexelTable,
    tiles: Vec<SourceTile>,
    theta_cut: f64,
    wsum: Vec<f64>,
    /// The non-zero kernel values `k(n_i·l_j)` by row `i` (CSR), when cached. The kernel is
    /// symmetric, so the same rows serve the adjoint.
    cached: Option<Csr>,
}

/// A sparse matrix by rows.
struct Csr {
    offsets: Vec<usize>,
    cols: Vec<u32>,
    values: Vec<f32>,
}

impl SphericalFilter {
    /// Diffuse irradiance: `k = max(n·l, 0)`, π-normalised by `W_i` (uniform `L` gives `L`; docs/facts.md §7).
    pub fn irradiance(size: usize) -> SphericalFilter {
        SphericalFilter::new(size, Kernel::Cosine)
    }

    /// GGX prefilter for roughness `roughness` (α = r²) under the split-sum assumption n = v = r:
    /// `k = D(α; n·h)·(n·l)`, `h = ‖n + l‖`. Texels outside the cone holding `cutoff` of the GGX mass
    /// are skipped: with `cos²θh = (1 − q)/(1 + (α² − 1)q)` at `q = cutoff`, texels need
    /// `n·l ≥ max(cos 2θh, 0)` (and `n·l > 0`). nvdiffrec uses the same 0.99 cutoff.
    pub fn ggx(size: usize, roughness: f64, cutoff: f64) -> Result<SphericalFilter> {
        if !(roughness > 0.0 && roughness <= 1.0 && cutoff > 0.0 && cutoff < 1.0) {
            return Err(Error::arg(
                "prefilter_ggx",
                format!("roughness {roughness} must be in (0, 1], cutoff {cutoff} in (0, 1)"),
            ));
        }
        Ok(SphericalFilter::new(
            size,
            Kernel::Ggx {
                a2: roughness.powi(4),
                cos_cut: ggx_cone_cos(roughness, cutoff),
            },
        ))
    }

    fn new(s: usize, kernel: Kernel) -> SphericalFilter {
        let table = TexelTable::new(s);
        let tile = s.min(16);
        let tiles_per_axis = s.div_ceil(tile);
        // Tile centre direction and its angular radius (corners bound a gnomonic rectangle).
        let mut tiles = vec![];
        for f in 0..FACES {
            for tr in 0..tiles_per_axis {
                for tc in 0..tiles_per_axis {
                    let (r0, c0) = (tr * tile, tc * tile);
                    let (r1, c1) = ((r0 + tile).min(s) - 1, (c0 + tile).min(s) - 1);
                    let centre = normalize(face_dir(
                        f,
                        0.5 * (texel_coord(c0 as isize, s) + texel_coord(c1 as isize, s)),
                        0.5 * (texel_coord(r0 as isize, s) + texel_coord(r1 as isize, s)),
                    ));
                    let radius = [(r0, c0), (r0, c1), (r1, c0), (r1, c1)]
                        .iter()
                        .map(|&(r, c)| {
                            dot(&centre, &table.dirs[(f * s + r) * s + c])
                                .clamp(-1.0, 1.0)
                                .acos()
                        })
                        .fold(0.0f64, f64::max);
                    tiles.push((f, r0, c0, r1, c1, centre, radius));
                }
            }
        }
        let cut = kernel.cos_cut();
        let theta_cut = if cut > -1.0 {
            cut.clamp(-1.0, 1.0).acos()
        } else {
            f64::INFINITY
        };
        let mut me = SphericalFilter {
            size: s,
            kernel,
            table,
            tiles,
            theta_cut,
            wsum: vec![],
            cached: None,
        };
        let omega = me.table.omega.clone();
        // The texel itself always has weight > 0 (n·l = 1), so every W_i > 0.
        me.wsum = me.kernel_sum(&omega, 1, None);
        me
    }

    /// Face size `S`.
    pub fn size(&self) -> usize {
        self.size
    }

    /// Stores the kernel's non-zero values (f32, ~8 bytes each) so that [`SphericalFilter::apply`]
    /// and [`SphericalFilter::apply_transpose`] become sparse products instead of re-evaluating the
    /// kernel: for filters applied many times (optimising an environment). Results agree with the
    /// uncached filter to f32 rounding of the kernel values.
    pub fn cached(mut self) -> SphericalFilter {
        let rows: Vec<Vec<(u32, f32)>> = (0..FACES * self.size * self.size)
            .into_par_iter()
            .map(|i| {
                let mut row = vec![];
                self.visit(i, |j, k| row.push((j as u32, k as f32)));
                row
            })
            .collect();
        let mut csr = Csr {
            offsets: Vec::with_capacity(rows.len() + 1),
            cols: vec![],
            values: vec![],
        };
        csr.offsets.push(0);
        for r in rows {
            for (j, k) in r {
                csr.cols.push(j);
                csr.values.push(k);
            }
            csr.offsets.push(csr.cols.len());
        }
        self.cached = Some(csr);
        // Normalise by the stored values, so the cached filter is exactly its own adjoint too.
        let omega = self.table.omega.clone();
        self.wsum = self.kernel_sum(&omega, 1, None);
        self
    }

    /// Calls `f(j, k(n_i·l_j))` for every source texel `j` with a non-zero kernel value.
    #[inline]
    fn visit(&self, i: usize, mut f: impl FnMut(usize, f64)) {
        let (s, dirs) = (self.size, &self.table.dirs);
        let n = &dirs[i];
        for &(face, r0, c0, r1, c1, ref centre, radius) in &self.tiles {
            if self.theta_cut.is_finite()
                && dot(n, centre).clamp(-1.0, 1.0).acos() - radius > self.theta_cut + 1e-9
            {
                continue;
            }
            for r in r0..=r1 {
                for c in c0..=c1 {
                    let j = (face * s + r) * s + c;
                    let k = self.kernel.weight(dot(n, &dirs[j]));
                    if k != 0.0 {
                        f(j, k);
                    }
                }
            }
        }
    }

    /// `y_i = Σ_j k(n_i·l_j)·w_j·x_j` (`w = None`: 1) for every texel `i`; `x` is `[6·S², ch]`.
    /// Source tiles entirely outside the kernel's cone are skipped, which only removes zero terms;
    /// the kernel is symmetric in `(n, l)`, so the same loop computes the adjoint.
    fn kernel_sum(&self, x: &[f64], ch: usize, w: Option<&[f64]>) -> Vec<f64> {
        let mut out = vec![0.0; FACES * self.size * self.size * ch];
        out.par_chunks_mut(ch).enumerate().for_each(|(i, o)| {
            let mut add = |j: usize, k: f64| {
                let k = match w {
                    Some(w) => k * w[j],
                    None => k,
                };
                for (acc, v) in o.iter_mut().zip(&x[j * ch..(j + 1) * ch]) {
                    *acc += k * v;
                }
            };
            match &self.cached {
                Some(m) => {
                    for e in m.offsets[i]..m.offsets[i + 1] {
                        add(m.cols[e] as usize, m.values[e] as f64);
                    }
                }
                None => self.visit(i, add),
            }
        });
        out
    }

    /// The filtered cube, `[6, S, S, ch]` row-major in and out.
    pub fn apply(&self, x: &[f64], ch: usize) -> Vec<f64> {
        let mut y = self.kernel_sum(x, ch, Some(&self.table.omega));
        for (o, w) in y.chunks_mut(ch).zip(&self.wsum) {
            o.iter_mut().for_each(|v| *v /= w);
        }
        y
    }

    /// The adjoint of [`SphericalFilter::apply`]: `x̄_j = Ω_j·Σ_i k(n_i·l_j)·ȳ_i / W_i`.
    pub fn apply_transpose(&self, g: &[f64], ch: usize) -> Vec<f64> {
        let scaled: Vec<f64> = g
            .chunks(ch)
            .zip(&self.wsum)
            .flat_map(|(o, w)| o.iter().map(move |v| v / w))
            .collect();
        let mut x = self.kernel_sum(&scaled, ch, None);
        for (o, w) in x.chunks_mut(ch).zip(&self.table.omega) {
            o.iter_mut().for_each(|v| *v *= w);
        }
        x
    }
}

/// `max(cos 2θh, 0)` for the half-angle cone holding `cutoff` of the GGX mass at roughness `r`.
pub fn ggx_cone_cos(roughness: f64, cutoff: f64) -> f64 {
    let a2 = roughness.powi(4);
    let cos2_h = (1.0 - cutoff) / (1.0 + (a2 - 1.0) * cutoff);
    (2.0 * cos2_h - 1.0).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn face_coordinates_round_trip() {
        for f in 0..FACES {
            for &(sc, tc) in &[(0.3, -0.7), (-0.99, 0.5), (0.0, 0.0)] {
                let (g, a, b) = dir_to_face(face_dir(f, sc, tc));
                assert_eq!(g, f);
                assert!(
                    (a - sc).abs() < 1e-15 && (b - tc).abs() < 1e-15,
                    "face {f}: ({sc}, {tc}) -> ({a}, {b})"
                );
            }
        }
    }

    #[test]
    fn solid_angles_cover_the_sphere() {
        for s in [1, 3, 8] {
            let total: f64 = (0..s)
                .flat_map(|r| (0..s).map(move |c| texel_solid_angle(r, c, s)))
                .sum::<f64>()
                * 6.0;
            assert!(
                (total - 4.0 * std::f64::consts::PI).abs() < 1e-12,
                "S = {s}: {total}"
            );
        }
    }

    #[test]
    fn texels_across_an_edge_are_edge_neighbours() {
        // Every edge texel's out-of-face neighbour is an edge texel whose own out-of-face neighbour
        // in the opposite direction is the original texel (the adjacency is an involution).
        let s = 5;
        for f in 0..FACES {
            for j in 0..s as isize {
                for (r, c) in [(-1, j), (s as isize, j), (j, -1), (j, s as isize)] {
                    let ([n, ..], _) = seamless_texel(f, r, c, s);
                    let (g, nr, nc) = (n / (s * s), (n / s) % s, n % s);
                    assert_ne!(g, f);
                    assert!(nr == 0 || nr == s - 1 || nc == 0 || nc == s - 1);
                    // The neighbour's direction is the closest texel of face g to the virtual centre.
                    let own = normalize(face_dir(
                        f,
                        texel_coord(c.clamp(0, s as isize - 1), s),
                        texel_coord(r.clamp(0, s as isize - 1), s),
                    ));
                    let nd = normalize(face_dir(
                        g,
                        texel_coord(nc as isize, s),
                        texel_coord(nr as isize, s),
                    ));
                    assert!(
                        dot(&own, &nd) > (2.5 * 2.0 / s as f64).cos(),
                        "face {f} ({r}, {c}) -> face {g} ({nr}, {nc})"
                    );
                }
            }
        }
    }
}
