//! TSDF fusion of depth and colour images into a sparse voxel volume: the semantics of Open3D's
//! legacy `ScalableTSDFVolume` (the volume the paper fuses its renders with), reproduced down to
//! its float32 evaluation order so that the same images give the same voxels.
//!
//! The volume is a sparse set of cubic *units* of `unit_resolution³` voxels, keyed by integer
//! unit coordinates; unit `u` spans `[u·L, (u + 1)·L)` per axis with `L = unit_resolution·voxel`.
//!
//! Per frame ([`ScalableTsdf::integrate`]):
//! 1. **Depth cut-off.** A pixel whose depth is not in `(0, depth_max)` is empty (Open3D zeroes
//!    depths at or beyond `depth_trunc` when it builds the RGBD image).
//! 2. **Touched units.** Every `depth_stride`-th pixel in each direction (pixel rows and columns
//!    `0, s, 2s, …`) that is not empty is back-projected through its centre, in float64:
//!    `p_c = ((j + ½ − cx)·d/fx, (i + ½ − cy)·d/fy, d)`, `p = R_cwᵀ·(p_c − t_cw)`. It touches every
//!    unit from `floor((p − trunc)/L)` to `floor((p + trunc)/L)` per axis. Missing units are
//!    created (empty, weight 0), and the frame is integrated into **the units it touched only**: a
//!    unit created by a later frame never sees the earlier ones.
//! 3. **Per voxel** `(x, y, z)` of a touched unit, in float32 as Open3D computes it:
//!    - the voxel centre `c = u·L + (i + ½)·v` per axis, with the unit's voxel length
//!      `v = L/unit_resolution`;
//!    - the camera-space point `q = R_cw·c + t_cw` (the rows of the float32 matrix applied to
//!      `(c, 1)` summed left to right; along z the point is advanced by adding `v·R_cw[:, 2]`
//!      voxel after voxel, as Open3D does); skip if `q.z ≤ 0`;
//!    - the pixel `u_f = (fx·q.x)/q.z + (cx − ½) + ½` (Open3D's principal point is ours minus
//!      half a pixel: it puts pixel centres on integers), likewise `v_f`; keep
//!      `0.0001 ≤ u_f < W − 0.0001` and `0.0001 ≤ v_f < H − 0.0001`, then `u = ⌊u_f⌋`, `v = ⌊v_f⌋`;
//!    - `d = depth[v][u]`, skip if empty;
//!    - `sdf = (d − q.z)·m(u, v)` with `m = sqrt(1 + ((u + ½ − cx)/fx)² + ((v + ½ − cy)/fy)²)`,
//!      the factor that turns planar depth into distance along the ray through the pixel centre;
//!    - if `sdf > −trunc`: `tsdf = min(1, sdf/trunc)`, `F ← (F·W + tsdf)/(W + 1)`, the colour
//!      (float64, 0..255) `C ← (C·W + rgb)/(W + 1)`, `W ← W + 1`.
//!
//! Units are processed in sorted key order (Open3D's hash-map order is arbitrary); each unit is
//! independent, so the result does not depend on the number of threads.
//!
//! Mesh extraction ([`ScalableTsdf::extract_mesh`]) is marching cubes ([`crate::mc`]) over every
//! cube whose base voxel lies in a unit; corners beyond the unit are read from the neighbouring
//! unit, a missing unit counting as weight 0; a cube with any corner of weight 0 is skipped. The
//! lattice point of global voxel index `g` (unit·resolution + local) is at `(g + ½)·voxel`; an edge
//! vertex is `p0 + |F0|/(|F0| + |F1|)·voxel` along the edge, its colour `(|F1|·c0 + |F0|·c1) /
//! (|F0| + |F1|)` of the corner colours scaled to [0, 1]. Vertices are shared through their edge
//! key, triangles wound so that normals point to `F > 0` (outside).
//!
//! Open3D 0.20's own `ScalableTSDFVolume` cannot serve as the reference: its back-projection of
//! step 2 now divides float depth by a hard-wired scale of 1000, so it touches units near the
//! camera and integrates nothing near the surface. The test drives Open3D's per-unit integration
//! (`UniformTSDFVolume`, the class the scalable volume instantiates per unit) and its marching
//! cubes instead (tests/reference/mesh_tsdf_reference.py).

use glam::{DVec3, Vec3};
use lgaa_render::Camera;
use lgaa_tensor::{Error, Result};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};

use crate::mc::{cube_index, emit_cube, CORNERS, EDGE_AXIS, EDGE_CORNERS};
use crate::TriMesh;

/// Settings of the volume; the defaults are the paper's (voxel 0.008, truncation 0.02) and
/// Open3D's (units of 16³ voxels, every 4th pixel for the unit allocation, depth cut-off 3).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TsdfParams {
    /// Voxel edge length (world units).
    pub voxel: f64,
    /// Truncation distance of the signed distance (world units).
    pub trunc: f64,
    /// Voxels per unit edge.
    pub unit_resolution: usize,
    /// Pixel stride of the back-projection that decides which units a frame touches.
    pub depth_stride: usize,
    /// Depths at or beyond this are empty.
    pub depth_max: f64,
}

impl Default for TsdfParams {
    fn default() -> Self {
        TsdfParams {
            voxel: 0.008,
            trunc: 0.02,
            unit_resolution: 16,
            depth_stride: 4,
            depth_max: 3.0,
        }
    }
}

impl TsdfParams {
    /// Finite positive lengths, a unit resolution in 1..=1024, a stride of at least 1.
    pub fn validate(&self) -> Result<()> {
        const OP: &str = "TsdfParams";
        for (name, v) in [
            ("voxel", self.voxel),
            ("trunc", self.trunc),
            ("depth_max", self.depth_max),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::arg(
                    OP,
                    format!("{name} is {v}, expected finite and positive"),
                ));
            }
        }
        if !(1..=1024).contains(&self.unit_resolution) {
            return Err(Error::arg(
                OP,
                format!(
                    "unit_resolution is {}, expected 1..=1024",
                    self.unit_resolution
                ),
            ));
        }
        if self.depth_stride == 0 {
            return Err(Error::arg(OP, "depth_stride is 0, expected at least 1"));
        }
        Ok(())
    }
}

/// One image to integrate: the camera, planar camera-space depth (`H·W`, row-major, 0 = empty)
/// and RGB8 colour (`H·W·3`).
#[derive(Clone, Copy, Debug)]
pub struct TsdfFrame<'a> {
    pub camera: &'a Camera,
    pub depth: &'a [f32],
    pub color: &'a [u8],
}

/// The voxels of one unit, in `x·r² + y·r + z` order.
#[derive(Clone, Debug)]
struct Unit {
    tsdf: Vec<f32>,
    weight: Vec<f32>,
    color: Vec<[f64; 3]>,
}

impl Unit {
    fn new(n: usize) -> Unit {
        Unit {
            tsdf: vec![0.0; n],
            weight: vec![0.0; n],
            color: vec![[0.0; 3]; n],
        }
    }
}

type Key = [i32; 3];

/// The sparse TSDF volume (module docs).
#[derive(Clone, Debug)]
pub struct ScalableTsdf {
    params: TsdfParams,
    /// Unit edge length `L`.
    unit_len: f64,
    units: BTreeMap<Key, Unit>,
}

/// A frame checked and reduced to what the voxel loop reads.
struct Prepared<'a> {
    cam: &'a Camera,
    width: usize,
    height: usize,
    /// Depth with the cut-off applied (0 = empty).
    depth: Vec<f32>,
    color: &'a [u8],
    /// Open3D's depth-to-distance factor per pixel.
    multiplier: Vec<f32>,
}

impl ScalableTsdf {
    pub fn new(params: TsdfParams) -> Result<Self> {
        params.validate()?;
        Ok(ScalableTsdf {
            params,
            unit_len: params.voxel * params.unit_resolution as f64,
            units: BTreeMap::new(),
        })
    }

    pub fn params(&self) -> &TsdfParams {
        &self.params
    }

    /// Number of allocated units.
    pub fn units(&self) -> usize {
        self.units.len()
    }

    /// The keys of the allocated units, sorted.
    pub fn unit_keys(&self) -> Vec<[i32; 3]> {
        self.units.keys().copied().collect()
    }

    fn prepare<'a>(&self, frame: &TsdfFrame<'a>) -> Result<Prepared<'a>> {
        const OP: &str = "ScalableTsdf::integrate";
        let cam = frame.camera;
        let (w, h) = (cam.width, cam.height);
        if frame.depth.len() != w * h {
            return Err(Error::arg(
                OP,
                format!(
                    "depth has {} values, the camera's {w}×{h} image needs {}",
                    frame.depth.len(),
                    w * h
                ),
            ));
        }
        if frame.color.len() != w * h * 3 {
            return Err(Error::arg(
                OP,
                format!(
                    "color has {} bytes, the camera's {w}×{h} RGB image needs {}",
                    frame.color.len(),
                    w * h * 3
                ),
            ));
        }
        if let Some(p) = frame.depth.iter().position(|d| !d.is_finite()) {
            return Err(Error::arg(
                OP,
                format!(
                    "depth at pixel (x {}, y {}) is {}, expected a finite value (0 = empty)",
                    p % w,
                    p / w,
                    frame.depth[p]
                ),
            ));
        }
        let depth_max = self.params.depth_max;
        let depth = frame
            .depth
            .iter()
            .map(|&d| {
                if d > 0.0 && (d as f64) < depth_max {
                    d
                } else {
                    0.0
                }
            })
            .collect();
        // Open3D's factor, in its float32 order, with its principal point (ours − ½).
        let inv_fx = 1.0 / cam.fx as f32;
        let inv_fy = 1.0 / cam.fy as f32;
        let (pcx, pcy) = ((cam.cx - 0.5) as f32, (cam.cy - 0.5) as f32);
        let xx: Vec<f32> = (0..w).map(|j| (j as f32 - pcx) * inv_fx).collect();
        let yy: Vec<f32> = (0..h).map(|i| (i as f32 - pcy) * inv_fy).collect();
        let mut multiplier = Vec::with_capacity(w * h);
        for y in &yy {
            for x in &xx {
                multiplier.push((x * x + y * y + 1.0).sqrt());
            }
        }
        Ok(Prepared {
            cam,
            width: w,
            height: h,
            depth,
            color: frame.color,
            multiplier,
        })
    }

    /// The units `frame` touches (module docs, step 2), sorted; integrating it allocates the
    /// missing ones and updates exactly these. Errors as [`ScalableTsdf::integrate`].
    pub fn touched_units(&self, frame: &TsdfFrame) -> Result<Vec<[i32; 3]>> {
        Ok(self.touched(&self.prepare(frame)?))
    }

    fn touched(&self, f: &Prepared) -> Vec<Key> {
        let cam = f.cam;
        let (pcx, pcy) = (cam.cx - 0.5, cam.cy - 0.5);
        let r_wc = cam.r_cw.transpose();
        let centre = -(r_wc * cam.t_cw);
        let s = self.params.depth_stride;
        let t = DVec3::splat(self.params.trunc);
        let locate = |p: DVec3| (p / self.unit_len).floor().as_ivec3().to_array();
        let mut keys = std::collections::BTreeSet::new();
        for i in (0..f.height).step_by(s) {
            for j in (0..f.width).step_by(s) {
                let d = f.depth[i * f.width + j];
                if d <= 0.0 {
                    continue;
                }
                let z = d as f64;
                let pc = DVec3::new(
                    (j as f64 - pcx) * z / cam.fx,
                    (i as f64 - pcy) * z / cam.fy,
                    z,
                );
                let p = r_wc * pc + centre;
                let (lo, hi) = (locate(p - t), locate(p + t));
                for x in lo[0]..=hi[0] {
                    for y in lo[1]..=hi[1] {
                        for z in lo[2]..=hi[2] {
                            keys.insert([x, y, z]);
                        }
                    }
                }
            }
        }
        keys.into_iter().collect()
    }

    /// Integrates one frame (module docs). Errors on a depth or colour buffer whose size is not
    /// the camera's image, and on non-finite depth; the volume is unchanged then.
    pub fn integrate(&mut self, frame: &TsdfFrame) -> Result<()> {
        let f = self.prepare(frame)?;
        let touched = self.touched(&f);
        let n = self.params.unit_resolution.pow(3);
        for k in &touched {
            self.units.entry(*k).or_insert_with(|| Unit::new(n));
        }
        let mut work: Vec<(Key, &mut Unit)> = Vec::with_capacity(touched.len());
        let mut next = touched.iter().peekable();
        for (k, u) in self.units.iter_mut() {
            if next.peek() == Some(&k) {
                next.next();
                work.push((*k, u));
            }
        }
        let (params, unit_len) = (self.params, self.unit_len);
        work.into_par_iter()
            .for_each(|(k, u)| integrate_unit(u, k, &params, unit_len, &f));
        Ok(())
    }

    /// Marching cubes over the sparse volume (module docs); colours in [0, 1].
    pub fn extract_mesh(&self) -> Result<TriMesh> {
        let r = self.params.unit_resolution;
        let ri = r as i64;
        let voxel = self.params.voxel;
        let half = voxel * 0.5;
        let mut mesh = TriMesh::default();
        let mut colors: Vec<[f32; 3]> = Vec::new();
        let mut by_edge: HashMap<([i64; 3], usize), u32> = HashMap::new();
        for (key, unit) in &self.units {
            // The unit and its seven upper neighbours, for the cubes on its upper faces.
            let neighbours: [Option<&Unit>; 8] = CORNERS.map(|[a, b, c]| {
                if a + b + c == 0 {
                    Some(unit)
                } else {
                    self.units
                        .get(&[key[0] + a as i32, key[1] + b as i32, key[2] + c as i32])
                }
            });
            let base = [key[0] as i64 * ri, key[1] as i64 * ri, key[2] as i64 * ri];
            for x in 0..r {
                for y in 0..r {
                    'cube: for z in 0..r {
                        let mut f = [0f32; 8];
                        let mut c = [[0f64; 3]; 8];
                        for (i, [a, b, cc]) in CORNERS.iter().enumerate() {
                            let (mut p, mut which) = ([x + a, y + b, z + cc], 0);
                            for (axis, bit) in [(0, 1), (1, 2), (2, 4)] {
                                if p[axis] >= r {
                                    p[axis] -= r;
                                    which |= bit;
                                }
                            }
                            // `which` is the neighbour's corner number in binary (x, y, z bits),
                            // mapped to Bourke's order.
                            let slot = [0, 1, 3, 2, 4, 5, 7, 6][which];
                            let Some(u) = neighbours[slot] else {
                                continue 'cube;
                            };
                            let idx = (p[0] * r + p[1]) * r + p[2];
                            if u.weight[idx] == 0.0 {
                                continue 'cube;
                            }
                            f[i] = u.tsdf[idx];
                            c[i] = u.color[idx].map(|v| v / 255.0);
                        }
                        let ci = cube_index(&f, 0.0);
                        if ci == 0 || ci == 255 {
                            continue;
                        }
                        let vertices = &mut mesh.vertices;
                        emit_cube(
                            ci,
                            |e| {
                                let [c0, c1] = EDGE_CORNERS[e];
                                let axis = EDGE_AXIS[e];
                                let o = CORNERS[c0];
                                let g = [
                                    base[0] + (x + o[0]) as i64,
                                    base[1] + (y + o[1]) as i64,
                                    base[2] + (z + o[2]) as i64,
                                ];
                                *by_edge.entry((g, axis)).or_insert_with(|| {
                                    let mut pt = DVec3::new(
                                        half + voxel * g[0] as f64,
                                        half + voxel * g[1] as f64,
                                        half + voxel * g[2] as f64,
                                    );
                                    let f0 = (f[c0] as f64).abs();
                                    let f1 = (f[c1] as f64).abs();
                                    pt[axis] += f0 * voxel / (f0 + f1);
                                    vertices.push(pt);
                                    let col = [0, 1, 2].map(|k| {
                                        ((f1 * c[c0][k] + f0 * c[c1][k]) / (f0 + f1)) as f32
                                    });
                                    colors.push(col);
                                    (vertices.len() - 1) as u32
                                })
                            },
                            &mut mesh.faces,
                        );
                    }
                }
            }
        }
        mesh.colors = Some(colors);
        mesh.validate("ScalableTsdf::extract_mesh")?;
        Ok(mesh)
    }
}

/// Integrates a prepared frame into one unit (module docs, step 3), in Open3D's float32 order.
fn integrate_unit(u: &mut Unit, key: Key, p: &TsdfParams, unit_len: f64, f: &Prepared) {
    let r = p.unit_resolution;
    let cam = f.cam;
    let fx = cam.fx as f32;
    let fy = cam.fy as f32;
    let pcx = (cam.cx - 0.5) as f32;
    let pcy = (cam.cy - 0.5) as f32;
    // Open3D's unit is a uniform volume of edge L and resolution r: its voxel is L/r.
    let voxel = (unit_len / r as f64) as f32;
    let half = voxel * 0.5;
    let trunc = p.trunc as f32;
    let trunc_inv = 1.0 / trunc;
    let rot: [Vec3; 3] = [0, 1, 2].map(|i| cam.r_cw.row(i).as_vec3());
    let t = cam.t_cw.as_vec3();
    let step = Vec3::new(rot[0].z * voxel, rot[1].z * voxel, rot[2].z * voxel);
    let safe_w = f.width as f32 - 0.0001;
    let safe_h = f.height as f32 - 0.0001;
    let origin = DVec3::new(key[0] as f64, key[1] as f64, key[2] as f64) * unit_len;
    for x in 0..r {
        let px = ((half + voxel * x as f32) as f64 + origin.x) as f32;
        for y in 0..r {
            let py = ((half + voxel * y as f32) as f64 + origin.y) as f32;
            let pz = (half as f64 + origin.z) as f32;
            // Row i of the 4×4 float product: ((m0·x + m1·y) + m2·z) + m3·1.
            let row = |m: Vec3, ti: f32| m.x * px + m.y * py + m.z * pz + ti;
            let mut q = Vec3::new(row(rot[0], t.x), row(rot[1], t.y), row(rot[2], t.z));
            let line = (x * r + y) * r;
            for z in 0..r {
                let here = q;
                q += step;
                if here.z <= 0.0 {
                    continue;
                }
                let u_f = here.x * fx / here.z + pcx + 0.5;
                let v_f = here.y * fy / here.z + pcy + 0.5;
                if !(u_f >= 0.0001 && u_f < safe_w && v_f >= 0.0001 && v_f < safe_h) {
                    continue;
                }
                let pix = v_f as usize * f.width + u_f as usize;
                let d = f.depth[pix];
                if d <= 0.0 {
                    continue;
                }
                let sdf = (d - here.z) * f.multiplier[pix];
                if sdf > -trunc {
                    let tsdf = (sdf * trunc_inv).min(1.0);
                    let i = line + z;
                    let w = u.weight[i];
                    u.tsdf[i] = (u.tsdf[i] * w + tsdf) / (w + 1.0);
                    let rgb = &f.color[pix * 3..pix * 3 + 3];
                    let wd = w as f64;
                    let wn = (w + 1.0) as f64;
                    for k in 0..3 {
                        u.color[i][k] = (u.color[i][k] * wd + rgb[k] as f64) / wn;
                    }
                    u.weight[i] = w + 1.0;
                }
            }
        }
    }
}
