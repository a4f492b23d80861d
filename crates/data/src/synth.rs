//! Synthetic G-Objaverse: procedural PBR objects written in exactly the on-disk layout and encodings
//! of docs/facts.md §5, so the whole pipeline runs (and is tested) without the 6.5 TB download.
//!
//! Objects are unions of one to three spheres, boxes (cubes), tori and capsules scaled into
//! `[−0.45, 0.45]³`, each part with a procedural albedo (solid, checker or stripes of two palette
//! colours), a glossy or matte spatially varying roughness and a metal or non-metal material; each
//! object's caption names those properties as a prompt would ([`random_object`]). They are rendered by analytic ray casting (closed-form for spheres, boxes
//! and capsules; bracketing + bisection to f64 round-off on the torus quartic), so the G-buffers are
//! exact at every sub-sample. Each pixel averages `supersample²` sub-samples, which anti-aliases the
//! edges as the real renders are.
//!
//! Per view the files hold:
//! - `NNNNN.png`: RGBA8, RGB = sRGB encoding of the mean *linear* shaded colour of the sub-samples
//!   that hit (straight colour), A = coverage;
//! - `NNNNN_albedo.png`: RGB8, mean albedo of the hits (albedo is authored sRGB-encoded, as textures
//!   are; the shader gets it decoded), black background;
//! - `NNNNN_mr.png`: RGB8, R = metallic, G = roughness (linear), B = 0;
//! - `NNNNN_nd.exr`: float RGBA, RGB = coverage-weighted mean world normal in the G-Objaverse
//!   channel convention (world `(x, y, z)` is stored as `(R, G, B) = (−x, z, −y)`, so that
//!   `(−R, −B, G)` gives it back), A = mean planar camera-z depth of the hits, 0 for the background;
//! - `NNNNN_ng.exr`: float RGBA, the geometry normal in the same encoding as `_nd`'s (and the same
//!   depth in A); the procedural surfaces have no normal maps, so it equals `_nd`;
//! - `NNNNN_hdr.exr`: float RGBA, RGB = the mean *linear* shaded colour of the hits (before the sRGB
//!   encoding and quantisation of `NNNNN.png`), A = coverage;
//! - `NNNNN.json`: `x`, `y`, `z`, `origin` (the OpenCV camera-to-world columns), `x_fov`, `y_fov`,
//!   `bbox`, `scale`, `max_depth` (5.0) and `format_version` (6), the values of the shap-e camera
//!   format G-Objaverse was rendered with.
//!
//! A dataset is written into a hidden sibling folder (`.<name>.partial`) and renamed into place when
//! complete, so an interrupted write (Ctrl-C, a crash) never leaves a half dataset that looks whole.
//!
//! Cameras (docs/facts.md §5): views 0–23 on a ring at one elevation in 5–30° (per object), 15° azimuth
//! steps; 24 duplicates 0; 25 top; 26 bottom; 27–38 a ring at one elevation in −5…5°, 30° steps;
//! 39 duplicates 27. One distance in 1.4–2.2 per object, FoV 0.6911 rad.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use glam::{DMat3, DQuat, DVec3, Vec3};
use image::ImageFormat;
use lgaa_autodiff::Var;
use lgaa_render::camera::Camera;
use lgaa_shading::{shade, BrdfLut, EnvLight, EnvOptions, GBuffer, LatLong};
use lgaa_tensor::{rng, Error, Result, Tensor};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crate::gobjaverse::{view_file, VIEWS_PER_OBJECT};

/// G-Objaverse field of view (docs/facts.md §5).
pub const FOV: f64 = 0.6911;

/// The G-buffer sub-samples of one view, to be shaded in one batch (all vectors of one length).
#[derive(Clone, Debug, Default)]
pub struct ShadeBatch {
    /// Linear base colour (decoded from the authored sRGB albedo).
    pub albedo: Vec<[f32; 3]>,
    pub metallic: Vec<f32>,
    pub roughness: Vec<f32>,
    /// Unit world normal (z-up).
    pub normal: Vec<[f32; 3]>,
    /// Unit direction from the surface towards the camera.
    pub view: Vec<[f32; 3]>,
}

impl ShadeBatch {
    pub fn len(&self) -> usize {
        self.metallic.len()
    }

    pub fn is_empty(&self) -> bool {
        self.metallic.is_empty()
    }
}

/// The shading callback: linear RGB per sub-sample. The result is clamped to [0, 1] and
/// sRGB-encoded into the PNG.
pub type Shade = dyn Fn(&ShadeBatch) -> Result<Vec<[f32; 3]>> + Sync;

/// Face size of the environment's base cube when shading a synthetic dataset (levels 128 … 16).
pub const SYNTH_ENV_RESOLUTION: usize = 128;

/// Split-sum image-based shading (`lgaa_shading`, docs/facts.md §7) under one environment, as the
/// synthetic dataset's ground truth: no occlusion, no indirect light.
pub struct SplitSum {
    pub env: EnvLight,
    pub lut: Arc<BrdfLut>,
}

impl SplitSum {
    /// Preprocesses a lat-long environment (z-up world, base cube [`SYNTH_ENV_RESOLUTION`]²).
    pub fn new(latlong: &LatLong) -> Result<SplitSum> {
        let opts = EnvOptions {
            resolution: SYNTH_ENV_RESOLUTION,
            ..EnvOptions::default()
        };
        Ok(SplitSum {
            env: EnvLight::from_latlong(latlong, &opts)?,
            lut: BrdfLut::global(),
        })
    }

    /// The split-sum under [`default_environment`] at [`DEFAULT_ENV_WIDTH`], preprocessed once per
    /// process.
    pub fn builtin() -> Result<Arc<SplitSum>> {
        static BUILTIN: std::sync::OnceLock<Arc<SplitSum>> = std::sync::OnceLock::new();
        if let Some(s) = BUILTIN.get() {
            return Ok(s.clone());
        }
        let s = Arc::new(SplitSum::new(&default_environment(DEFAULT_ENV_WIDTH)?)?);
        Ok(BUILTIN.get_or_init(|| s).clone())
    }

    /// Shades a batch through [`lgaa_shading::shade`] in f32, in chunks to bound memory.
    pub fn shade(&self, b: &ShadeBatch) -> Result<Vec<[f32; 3]>> {
        const CHUNK: usize = 1 << 16;
        let mut out = Vec::with_capacity(b.len());
        for start in (0..b.len()).step_by(CHUNK) {
            let end = (start + CHUNK).min(b.len());
            let n = end - start;
            let planar = |v: &[[f32; 3]]| -> Result<Var> {
                let mut d = vec![0.0f32; 3 * n];
                for (i, p) in v[start..end].iter().enumerate() {
                    for c in 0..3 {
                        d[c * n + i] = p[c];
                    }
                }
                Ok(Var::constant(Tensor::from_vec(d, &[1, 3, n, 1])?))
            };
            let scalar = |v: &[f32]| -> Result<Var> {
                Ok(Var::constant(Tensor::from_vec(
                    v[start..end].to_vec(),
                    &[1, 1, n, 1],
                )?))
            };
            let g = GBuffer {
                albedo: planar(&b.albedo)?,
                metallic: scalar(&b.metallic)?,
                roughness: scalar(&b.roughness)?,
                normal: planar(&b.normal)?,
                view_dir: planar(&b.view)?,
                alpha: None,
                occlusion: None,
                indirect: None,
            };
            let rgb = lgaa_autodiff::no_grad(|| shade(&g, &self.env, &self.lut, [0.0; 3]))?
                .value()
                .to_dtype(lgaa_tensor::DType::F32)?
                .to_vec::<f32>()?;
            out.extend((0..n).map(|i| [rgb[i], rgb[n + i], rgb[2 * n + i]]));
        }
        Ok(out)
    }
}

/// The built-in environment, `width × width/2` lat-long in the map's y-up frame (docs/facts.md §7): a sky
/// from a warm horizon `(1.0, 0.95, 0.85)` to a blue zenith `(0.3, 0.5, 1.0)`, a darker ground
/// `(0.25, 0.2, 0.15)` below the horizon (blended over ±3°), and a sun of radiance 40 and 3° radius
/// (1° smooth edge) at map direction `normalize(0.5, 0.7, 0.3)`, i.e. about 45° above the z-up
/// world's horizon.
pub fn default_environment(width: usize) -> Result<LatLong> {
    let h = (width / 2).max(1);
    let sun = DVec3::new(0.5, 0.7, 0.3).normalize();
    let (r_sun, edge) = (3f64.to_radians(), 1f64.to_radians());
    let mut data = Vec::with_capacity(3 * width * h);
    for row in 0..h {
        let theta = (row as f64 + 0.5) / h as f64 * std::f64::consts::PI;
        for col in 0..width {
            let phi = ((col as f64 + 0.5) / width as f64 - 0.5) * std::f64::consts::TAU;
            // Inverse of u = atan2(d.x, −d.z)/2π + ½, v = acos(d.y)/π.
            let d = DVec3::new(
                theta.sin() * phi.sin(),
                theta.cos(),
                -theta.sin() * phi.cos(),
            );
            let up = d.y.max(0.0).sqrt();
            let sky = DVec3::new(1.0, 0.95, 0.85).lerp(DVec3::new(0.3, 0.5, 1.0), up);
            let ground = DVec3::new(0.25, 0.2, 0.15);
            let blend = ((d.y / 3f64.to_radians().sin()) * 0.5 + 0.5).clamp(0.0, 1.0);
            let mut c = ground.lerp(sky, blend);
            let ang = d.dot(sun).clamp(-1.0, 1.0).acos();
            let disc = ((r_sun + edge - ang) / edge).clamp(0.0, 1.0);
            c += DVec3::splat(40.0 * disc);
            data.extend([c.x, c.y, c.z]);
        }
    }
    LatLong::new(width, h, data, "built-in environment")
}

/// Writes a lat-long environment as a float RGB OpenEXR (what `LatLong::load` reads back exactly).
pub fn write_environment(path: &Path, ll: &LatLong) -> Result<()> {
    let data: Vec<f32> = ll.data.iter().map(|&v| v as f32).collect();
    let img = image::Rgb32FImage::from_raw(ll.width as u32, ll.height as u32, data)
        .expect("lat-long buffer size");
    image::DynamicImage::from(img)
        .save_with_format(path, ImageFormat::OpenExr)
        .map_err(|e| Error::file(path.display(), format!("cannot write the environment: {e}")))
}

/// A primitive. Rotations map local to world.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    Sphere {
        centre: DVec3,
        radius: f64,
    },
    Box {
        centre: DVec3,
        half: DVec3,
        rot: DMat3,
    },
    /// Axis = local z; `major` is the ring radius, `minor` the tube radius.
    Torus {
        centre: DVec3,
        major: f64,
        minor: f64,
        rot: DMat3,
    },
    Capsule {
        a: DVec3,
        b: DVec3,
        radius: f64,
    },
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    Solid,
    Checker,
    Stripes,
}

/// A procedural material. Colours are sRGB-encoded (as stored in the albedo PNG).
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub colours: [Vec3; 2],
    pub pattern: Pattern,
    /// Pattern cells per unit length.
    pub frequency: f64,
    /// Metallic in the two pattern cells.
    pub metallic: [f32; 2],
    /// Roughness varies smoothly between these.
    pub roughness: [f32; 2],
}

/// Surface values at a point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Surface {
    pub albedo: Vec3,
    pub metallic: f32,
    pub roughness: f32,
}

impl Material {
    pub fn solid(colour: Vec3, metallic: f32, roughness: f32) -> Material {
        Material {
            colours: [colour; 2],
            pattern: Pattern::Solid,
            frequency: 1.0,
            metallic: [metallic; 2],
            roughness: [roughness; 2],
        }
    }

    pub fn at(&self, p: DVec3) -> Surface {
        let f = self.frequency;
        let cell = match self.pattern {
            Pattern::Solid => 0,
            Pattern::Checker => {
                ((f * p.x).floor() + (f * p.y).floor() + (f * p.z).floor()).rem_euclid(2.0) as usize
            }
            Pattern::Stripes => {
                (f * (p.x + 0.5 * p.y + 0.25 * p.z)).floor().rem_euclid(2.0) as usize
            }
        };
        let s = (0.5
            + 0.5
                * (std::f64::consts::TAU * 0.7 * f * p.z).sin()
                * (std::f64::consts::TAU * 0.5 * f * p.x).cos()) as f32;
        Surface {
            albedo: self.colours[cell],
            metallic: self.metallic[cell],
            roughness: self.roughness[0] + (self.roughness[1] - self.roughness[0]) * s,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Part {
    pub shape: Shape,
    pub material: Material,
}

/// A union of parts.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub parts: Vec<Part>,
}

/// A ray hit: distance along the (unit) ray, point, outward unit normal, and the part.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub point: DVec3,
    pub normal: DVec3,
    pub part: usize,
}

/// Hits closer than this are ignored (self-intersection guard; cameras are ≥ 1.4 away).
const T_MIN: f64 = 1e-9;

fn smallest_positive(t0: f64, t1: f64) -> Option<f64> {
    if t0 > T_MIN {
        Some(t0)
    } else if t1 > T_MIN {
        Some(t1)
    } else {
        None
    }
}

fn sphere_t(o: DVec3, d: DVec3, c: DVec3, r: f64) -> Option<f64> {
    let oc = o - c;
    let b = oc.dot(d);
    let h = b * b - (oc.length_squared() - r * r);
    if h < 0.0 {
        return None;
    }
    let s = h.sqrt();
    smallest_positive(-b - s, -b + s)
}

/// The torus implicit `(|p|² + R² − r²)² − 4R²(x² + y²)`: positive outside, negative in the tube.
fn torus_f(p: DVec3, big: f64, small: f64) -> f64 {
    let k = p.length_squared() + big * big - small * small;
    k * k - 4.0 * big * big * (p.x * p.x + p.y * p.y)
}

impl Shape {
    /// Axis-aligned bounds (exact for all four shapes).
    pub fn bounds(&self) -> (DVec3, DVec3) {
        match *self {
            Shape::Sphere { centre, radius } => (centre - radius, centre + radius),
            Shape::Box { centre, half, rot } => {
                let a = DMat3::from_cols(rot.x_axis.abs(), rot.y_axis.abs(), rot.z_axis.abs());
                let e = a * half;
                (centre - e, centre + e)
            }
            Shape::Torus {
                centre,
                major,
                minor,
                rot,
            } => {
                let n = rot.z_axis;
                let e = DVec3::new(
                    major * (1.0 - n.x * n.x).max(0.0).sqrt() + minor,
                    major * (1.0 - n.y * n.y).max(0.0).sqrt() + minor,
                    major * (1.0 - n.z * n.z).max(0.0).sqrt() + minor,
                );
                (centre - e, centre + e)
            }
            Shape::Capsule { a, b, radius } => (a.min(b) - radius, a.max(b) + radius),
        }
    }

    /// `p ↦ s·(p − c)` applied to the shape.
    pub fn transformed(&self, c: DVec3, s: f64) -> Shape {
        let m = |p: DVec3| s * (p - c);
        match *self {
            Shape::Sphere { centre, radius } => Shape::Sphere {
                centre: m(centre),
                radius: s * radius,
            },
            Shape::Box { centre, half, rot } => Shape::Box {
                centre: m(centre),
                half: s * half,
                rot,
            },
            Shape::Torus {
                centre,
                major,
                minor,
                rot,
            } => Shape::Torus {
                centre: m(centre),
                major: s * major,
                minor: s * minor,
                rot,
            },
            Shape::Capsule { a, b, radius } => Shape::Capsule {
                a: m(a),
                b: m(b),
                radius: s * radius,
            },
        }
    }

    /// First hit of the ray `o + t·d` (`d` unit) with `t > 0`: `(t, outward normal)`.
    pub fn intersect(&self, o: DVec3, d: DVec3) -> Option<(f64, DVec3)> {
        match *self {
            Shape::Sphere { centre, radius } => {
                sphere_t(o, d, centre, radius).map(|t| (t, (o + t * d - centre) / radius))
            }
            Shape::Box { centre, half, rot } => {
                let (lo, ld) = (rot.transpose() * (o - centre), rot.transpose() * d);
                let (mut t_near, mut t_far, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
                for k in 0..3 {
                    if ld[k] == 0.0 {
                        if lo[k].abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let (a, b) = ((-half[k] - lo[k]) / ld[k], (half[k] - lo[k]) / ld[k]);
                    let (a, b) = (a.min(b), a.max(b));
                    if a > t_near {
                        t_near = a;
                        axis = k;
                    }
                    t_far = t_far.min(b);
                }
                if t_near > t_far || t_near <= T_MIN {
                    return None; // miss, or the camera is inside the box (never for a dataset camera)
                }
                let mut n = DVec3::ZERO;
                n[axis] = -ld[axis].signum();
                Some((t_near, rot * n))
            }
            Shape::Torus {
                centre,
                major,
                minor,
                rot,
            } => {
                let t_range = {
                    let oc = o - centre;
                    let (b, r) = (oc.dot(d), major + minor);
                    let h = b * b - (oc.length_squared() - r * r);
                    if h < 0.0 {
                        return None;
                    }
                    ((-b - h.sqrt()).max(T_MIN), -b + h.sqrt())
                };
                let (lo, ld) = (rot.transpose() * (o - centre), rot.transpose() * d);
                let f = |t: f64| torus_f(lo + t * ld, major, minor);
                // Bracket the first root by marching at a fraction of the tube radius, then bisect.
                let step = (0.25 * minor).max(1e-4);
                let (mut a, mut fa) = (t_range.0, f(t_range.0));
                while a < t_range.1 {
                    let b = (a + step).min(t_range.1);
                    let fb = f(b);
                    if fa > 0.0 && fb <= 0.0 {
                        let (mut x0, mut x1) = (a, b);
                        for _ in 0..80 {
                            let m = 0.5 * (x0 + x1);
                            if f(m) > 0.0 {
                                x0 = m
                            } else {
                                x1 = m
                            }
                        }
                        let t = 0.5 * (x0 + x1);
                        let p = lo + t * ld;
                        let k = p.length_squared() + major * major - minor * minor;
                        let g = 4.0 * k * p - 8.0 * major * major * DVec3::new(p.x, p.y, 0.0);
                        return Some((t, rot * g.normalize()));
                    }
                    a = b;
                    fa = fb;
                }
                None
            }
            Shape::Capsule { a, b, radius } => {
                // Closed form after Inigo Quilez's capsule intersection (cylinder body, sphere caps).
                let (ba, oa) = (b - a, o - a);
                let (baba, bard, baoa, rdoa, oaoa) =
                    (ba.dot(ba), ba.dot(d), ba.dot(oa), d.dot(oa), oa.dot(oa));
                let qa = baba - bard * bard;
                let qb = baba * rdoa - baoa * bard;
                let qc = baba * oaoa - baoa * baoa - radius * radius * baba;
                let h = qb * qb - qa * qc;
                let mut best: Option<f64> = None;
                if h >= 0.0 && qa > 1e-12 {
                    let t = (-qb - h.sqrt()) / qa;
                    let y = baoa + t * bard;
                    if y > 0.0 && y < baba && t > T_MIN {
                        best = Some(t);
                    }
                }
                for c in [a, b] {
                    if let Some(t) = sphere_t(o, d, c, radius) {
                        if best.is_none_or(|bt| t < bt) {
                            best = Some(t);
                        }
                    }
                }
                best.map(|t| {
                    let p = o + t * d;
                    let s = ((p - a).dot(ba) / baba).clamp(0.0, 1.0);
                    (t, (p - (a + s * ba)).normalize())
                })
            }
        }
    }
}

impl Scene {
    /// The nearest hit of the ray `o + t·d` (`d` unit) over all parts.
    pub fn intersect(&self, o: DVec3, d: DVec3) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for (i, part) in self.parts.iter().enumerate() {
            if let Some((t, n)) = part.shape.intersect(o, d) {
                if best.is_none_or(|b| t < b.t) {
                    best = Some(Hit {
                        t,
                        point: o + t * d,
                        normal: n,
                        part: i,
                    });
                }
            }
        }
        best
    }

    pub fn surface(&self, hit: &Hit) -> Surface {
        self.parts[hit.part].material.at(hit.point)
    }

    pub fn bounds(&self) -> (DVec3, DVec3) {
        self.parts.iter().fold(
            (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
            |(lo, hi), p| {
                let (a, b) = p.shape.bounds();
                (lo.min(a), hi.max(b))
            },
        )
    }

    /// Centres the scene's bounds at the origin and scales its largest extent to `2·half`.
    pub fn fitted(&self, half: f64) -> Scene {
        let (lo, hi) = self.bounds();
        let (c, s) = (0.5 * (lo + hi), 2.0 * half / (hi - lo).max_element());
        Scene {
            parts: self
                .parts
                .iter()
                .map(|p| Part {
                    shape: p.shape.transformed(c, s),
                    material: p.material.clone(),
                })
                .collect(),
        }
    }
}

const PALETTE: [(&str, [f32; 3]); 10] = [
    ("red", [0.80, 0.15, 0.12]),
    ("green", [0.20, 0.65, 0.25]),
    ("blue", [0.15, 0.30, 0.80]),
    ("yellow", [0.90, 0.80, 0.20]),
    ("orange", [0.95, 0.50, 0.10]),
    ("purple", [0.55, 0.25, 0.70]),
    ("white", [0.92, 0.92, 0.90]),
    ("grey", [0.50, 0.50, 0.50]),
    ("brown", [0.45, 0.30, 0.18]),
    ("teal", [0.10, 0.60, 0.60]),
];

/// A random object and its caption, deterministic in `seed`: one part (60%), two (30%) or three
/// (10%), each a primitive with a colour, a pattern, a finish and a metal or non-metal material.
/// The caption says what a prompt would, part by part: finish, colour (and pattern), material,
/// shape — "a glossy red metal torus", "a matte blue and white striped plastic box and a glossy
/// green plastic sphere" — so that a text-conditioned prior trained on these objects can learn the
/// words ([`caption_words`] lists them).
pub fn random_object(seed: u64) -> (Scene, String) {
    let mut k = 0u64;
    let mut u = || {
        k += 1;
        rng::uniform(seed, k)
    };
    let n_parts = match u() {
        x if x < 0.6 => 1,
        x if x < 0.9 => 2,
        _ => 3,
    };
    let mut parts = Vec::new();
    let mut words = Vec::new();
    for _ in 0..n_parts {
        let centre = DVec3::new(u() - 0.5, u() - 0.5, u() - 0.5) * 0.5;
        let rot = DMat3::from_quat(DQuat::from_euler(
            glam::EulerRot::ZYX,
            u() * 6.3,
            u() * 6.3,
            u() * 6.3,
        ));
        let (shape, name) = match (u() * 4.0) as usize {
            0 => (
                Shape::Sphere {
                    centre,
                    radius: 0.15 + 0.2 * u(),
                },
                "sphere",
            ),
            1 => {
                // A cube (equal sides) half the time, else a box of three random sides.
                let cube = u() < 0.5;
                let side = 0.08 + 0.2 * u();
                let half = if cube {
                    DVec3::splat(side)
                } else {
                    DVec3::new(side, 0.08 + 0.2 * u(), 0.08 + 0.2 * u())
                };
                (
                    Shape::Box { centre, half, rot },
                    if cube { "cube" } else { "box" },
                )
            }
            2 => {
                let major = 0.15 + 0.15 * u();
                (
                    Shape::Torus {
                        centre,
                        major,
                        minor: major * (0.25 + 0.3 * u()),
                        rot,
                    },
                    "torus",
                )
            }
            _ => {
                let half_len = 0.1 + 0.2 * u();
                (
                    Shape::Capsule {
                        a: centre - half_len * rot.z_axis,
                        b: centre + half_len * rot.z_axis,
                        radius: 0.06 + 0.12 * u(),
                    },
                    "capsule",
                )
            }
        };
        let c0 = (u() * PALETTE.len() as f64) as usize % PALETTE.len();
        let c1 = (c0 + 1 + (u() * (PALETTE.len() - 1) as f64) as usize) % PALETTE.len();
        // Solid half the time, else checkered or striped.
        let pattern = match u() {
            x if x < 0.5 => Pattern::Solid,
            x if x < 0.75 => Pattern::Checker,
            _ => Pattern::Stripes,
        };
        let metal = u() < 0.4;
        let glossy = u() < 0.5;
        let (r0, r1) = if glossy {
            (0.08 + 0.1 * u() as f32, 0.2 + 0.15 * u() as f32)
        } else {
            (0.65 + 0.1 * u() as f32, 0.85 + 0.15 * u() as f32)
        };
        let m = if metal { 1.0 } else { 0.0 };
        let material = Material {
            colours: [Vec3::from(PALETTE[c0].1), Vec3::from(PALETTE[c1].1)],
            pattern,
            frequency: 4.0 + 6.0 * u(),
            metallic: [m, m],
            roughness: [r0, r1],
        };
        let colour = match pattern {
            Pattern::Solid => PALETTE[c0].0.to_string(),
            Pattern::Checker => format!("{} and {} checkered", PALETTE[c0].0, PALETTE[c1].0),
            Pattern::Stripes => format!("{} and {} striped", PALETTE[c0].0, PALETTE[c1].0),
        };
        let finish = if glossy { "glossy" } else { "matte" };
        let stuff = if metal { "metal" } else { "plastic" };
        words.push(format!("a {finish} {colour} {stuff} {name}"));
        parts.push(Part { shape, material });
    }
    (Scene { parts }.fitted(0.45), words.join(" and "))
}

/// The words [`random_object`]'s captions are made of, by kind: finishes, colours, patterns,
/// materials, shapes (and the joining words `a`, `and`).
pub fn caption_words() -> [(&'static str, Vec<&'static str>); 5] {
    [
        ("finish", vec!["glossy", "matte"]),
        ("colour", PALETTE.iter().map(|p| p.0).collect()),
        ("pattern", vec!["checkered", "striped"]),
        ("material", vec!["metal", "plastic"]),
        ("shape", vec!["sphere", "cube", "box", "torus", "capsule"]),
    ]
}

/// The 40 cameras of an object (see the module docs), deterministic in `seed`.
pub fn object_cameras(seed: u64, res: usize) -> Result<Vec<Camera>> {
    let deg = std::f64::consts::PI / 180.0;
    let high = (5.0 + 25.0 * rng::uniform(seed, 1)) * deg;
    let low = (-5.0 + 10.0 * rng::uniform(seed, 2)) * deg;
    let radius = 1.4 + 0.8 * rng::uniform(seed, 3);
    (0..VIEWS_PER_OBJECT)
        .map(|v| {
            let (e, a) = match v {
                0..=23 => (high, v as f64 * 15.0 * deg),
                24 => (high, 0.0),
                25 => (std::f64::consts::FRAC_PI_2, 0.0),
                26 => (-std::f64::consts::FRAC_PI_2, 0.0),
                27..=38 => (low, (v - 27) as f64 * 30.0 * deg),
                _ => (low, 0.0),
            };
            Camera::orbit(e, a, radius, FOV, res, res)
        })
        .collect()
}

/// The depth range of the shap-e camera format (its depth images are fixed-point over `[0, 5]`).
pub const MAX_DEPTH: f64 = lgaa_render::camera::GOBJAVERSE_MAX_DEPTH;
/// The shap-e camera format's version in G-Objaverse's view files.
pub const FORMAT_VERSION: u64 = lgaa_render::camera::GOBJAVERSE_FORMAT_VERSION;

/// The shap-e style camera JSON of a camera ([`Camera::to_gobjaverse_value`]).
pub fn camera_json(cam: &Camera) -> serde_json::Value {
    cam.to_gobjaverse_value()
}

/// The rendered buffers of one view, at the camera's size.
pub struct ViewBuffers {
    pub rgba: Vec<u8>,
    pub albedo: Vec<u8>,
    pub mr: Vec<u8>,
    /// Float RGBA in the file convention (see the module docs).
    pub nd: Vec<f32>,
    /// Float RGBA: linear colour, coverage.
    pub hdr: Vec<f32>,
}

fn quantise(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Renders one view with `ss × ss` sub-samples per pixel: ray casting first, then every hit shaded
/// in one batch.
pub fn render_view(scene: &Scene, cam: &Camera, ss: usize, shade: &Shade) -> Result<ViewBuffers> {
    let (w, h) = (cam.width, cam.height);
    let ss = ss.max(1);
    let o = cam.centre();
    let mut out = ViewBuffers {
        rgba: vec![0; 4 * w * h],
        albedo: vec![0; 3 * w * h],
        mr: vec![0; 3 * w * h],
        nd: vec![0.0; 4 * w * h],
        hdr: vec![0.0; 4 * w * h],
    };
    let mut batch = ShadeBatch::default();
    // Per pixel with hits: (pixel, first sub-sample in the batch, hits).
    let mut pixels: Vec<(usize, usize, usize)> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let first = batch.len();
            let (mut alb, mut met, mut rough, mut nrm, mut dep) =
                (Vec3::ZERO, 0.0f32, 0.0f32, DVec3::ZERO, 0.0f64);
            for sy in 0..ss {
                for sx in 0..ss {
                    let u = x as f64 + (sx as f64 + 0.5) / ss as f64;
                    let v = y as f64 + (sy as f64 + 0.5) / ss as f64;
                    let d = (cam.unproject(u, v, 1.0) - o).normalize();
                    let Some(hit) = scene.intersect(o, d) else {
                        continue;
                    };
                    let s = scene.surface(&hit);
                    batch.albedo.push([
                        lgaa_shading::srgb::decode_f32(s.albedo.x),
                        lgaa_shading::srgb::decode_f32(s.albedo.y),
                        lgaa_shading::srgb::decode_f32(s.albedo.z),
                    ]);
                    batch.metallic.push(s.metallic);
                    batch.roughness.push(s.roughness);
                    batch.normal.push(hit.normal.as_vec3().to_array());
                    batch.view.push((-d).as_vec3().to_array());
                    alb += s.albedo;
                    met += s.metallic;
                    rough += s.roughness;
                    nrm += hit.normal;
                    dep += cam.to_camera(hit.point).z;
                }
            }
            let hits = batch.len() - first;
            if hits == 0 {
                continue;
            }
            let (i, hf) = (y * w + x, hits as f32);
            out.rgba[4 * i + 3] = quantise(hits as f32 / (ss * ss) as f32);
            let a = alb / hf;
            out.albedo[3 * i..3 * i + 3].copy_from_slice(&[
                quantise(a.x),
                quantise(a.y),
                quantise(a.z),
            ]);
            out.mr[3 * i..3 * i + 3].copy_from_slice(&[
                quantise(met / hf),
                quantise(rough / hf),
                0,
            ]);
            let n = nrm / (ss * ss) as f64;
            // World (x, y, z) → EXR (R, G, B) = (−x, z, −y), the inverse of docs/facts.md §5's (−R, −B, G).
            out.nd[4 * i..4 * i + 4].copy_from_slice(&[
                -n.x as f32,
                n.z as f32,
                -n.y as f32,
                (dep / hits as f64) as f32,
            ]);
            pixels.push((i, first, hits));
        }
    }
    let colours = shade(&batch)?;
    if colours.len() != batch.len() {
        return Err(Error::arg(
            "synth::render_view",
            format!(
                "the shader returned {} colours for {} samples",
                colours.len(),
                batch.len()
            ),
        ));
    }
    for (i, first, hits) in pixels {
        let mut c = [0.0f32; 3];
        for rgb in &colours[first..first + hits] {
            for k in 0..3 {
                c[k] += rgb[k];
            }
        }
        for k in 0..3 {
            let linear = c[k] / hits as f32;
            out.rgba[4 * i + k] = quantise(lgaa_shading::srgb::encode_f32(linear));
            out.hdr[4 * i + k] = linear;
        }
        out.hdr[4 * i + 3] = hits as f32 / (ss * ss) as f32;
    }
    Ok(out)
}

/// Encodes `(file path relative to the object, bytes)` for every file of one object.
pub fn encode_object(
    scene: &Scene,
    cameras: &[Camera],
    ss: usize,
    shade: &Shade,
) -> Result<Vec<(String, Vec<u8>)>> {
    let per_view: Vec<Result<_>> = cameras
        .par_iter()
        .enumerate()
        .map(|(v, cam)| {
            let b = render_view(scene, cam, ss, shade)?;
            let (w, h) = (cam.width as u32, cam.height as u32);
            let enc = |what: &str, img: image::DynamicImage, fmt: ImageFormat| -> Result<Vec<u8>> {
                let mut buf = Cursor::new(Vec::new());
                img.write_to(&mut buf, fmt).map_err(|e| {
                    Error::arg(
                        "synth::encode_object",
                        format!("encoding {what} of view {v}: {e}"),
                    )
                })?;
                Ok(buf.into_inner())
            };
            // The buffers have exactly w·h·channels elements by construction, so from_raw succeeds.
            let rgba = image::RgbaImage::from_raw(w, h, b.rgba).expect("rgba buffer size");
            let albedo = image::RgbImage::from_raw(w, h, b.albedo).expect("albedo buffer size");
            let mr = image::RgbImage::from_raw(w, h, b.mr).expect("mr buffer size");
            let nd = image::Rgba32FImage::from_raw(w, h, b.nd).expect("nd buffer size");
            let hdr = image::Rgba32FImage::from_raw(w, h, b.hdr).expect("hdr buffer size");
            Ok(vec![
                (
                    view_file(v, ".json"),
                    serde_json::to_vec_pretty(&camera_json(cam)).expect("JSON of numbers"),
                ),
                (
                    view_file(v, ".png"),
                    enc("RGBA", rgba.into(), ImageFormat::Png)?,
                ),
                (
                    view_file(v, "_albedo.png"),
                    enc("albedo", albedo.into(), ImageFormat::Png)?,
                ),
                (
                    view_file(v, "_mr.png"),
                    enc("MR", mr.into(), ImageFormat::Png)?,
                ),
                (
                    view_file(v, "_ng.exr"),
                    enc("NG", nd.clone().into(), ImageFormat::OpenExr)?,
                ),
                (
                    view_file(v, "_nd.exr"),
                    enc("ND", nd.into(), ImageFormat::OpenExr)?,
                ),
                (
                    view_file(v, "_hdr.exr"),
                    enc("HDR", hdr.into(), ImageFormat::OpenExr)?,
                ),
            ])
        })
        .collect();
    let mut files = Vec::new();
    for f in per_view {
        files.extend(f?);
    }
    Ok(files)
}

/// How to write a synthetic dataset.
#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub objects: usize,
    /// Image size (G-Objaverse: 512).
    pub resolution: usize,
    pub seed: u64,
    /// Sub-samples per pixel per axis (anti-aliasing); 1 gives exact G-buffers at pixel centres.
    pub supersample: usize,
    /// Write one `<dir_id>/<instance_id>.tar` per object (inner paths `<instance_id>/campos_512_v4/…`)
    /// instead of folders.
    pub tar: bool,
    /// Lat-long `.hdr`/`.exr` to light the objects with; `None`: [`default_environment`].
    pub environment: Option<PathBuf>,
    /// Checked between objects: once set, the write stops, removes what it wrote and returns an
    /// error (Ctrl-C).
    pub stop: Option<Arc<AtomicBool>>,
}

impl SynthConfig {
    pub fn new(objects: usize, resolution: usize, seed: u64) -> SynthConfig {
        SynthConfig {
            objects,
            resolution,
            seed,
            supersample: 2,
            tar: false,
            environment: None,
            stop: None,
        }
    }
}

/// What was written.
#[derive(Clone, Debug)]
pub struct SynthSummary {
    /// `dir_id/instance_id` of every object.
    pub ids: Vec<String>,
    /// `index.json`: the id list, as `gobjaverse_280k.json`.
    pub index: PathBuf,
    /// `captions.json`: id → caption.
    pub captions: PathBuf,
    /// `environment.exr`: the lat-long environment every object was shaded under.
    pub environment: PathBuf,
}

/// The id of synthetic object `i`: 1000 objects per `dir_id`, as the real release groups them.
pub fn object_id(i: usize) -> String {
    format!("{}/obj_{i:05}", i / 1000)
}

/// The per-object seed of object `i`.
pub fn object_seed(seed: u64, i: usize) -> u64 {
    rng::bits(seed, i as u64)
}

/// Width of [`default_environment`] when writing a dataset.
pub const DEFAULT_ENV_WIDTH: usize = 256;

/// Where a dataset bound for `out_dir` is written until it is complete: `.<name>.partial` beside it.
pub fn partial_dir(out_dir: &Path) -> PathBuf {
    let name = out_dir
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "dataset".into());
    out_dir.with_file_name(format!(".{name}.partial"))
}

/// Writes `n_objects` objects at `res²` under the built-in environment with 2×2 anti-aliasing.
pub fn write_dataset(
    out_dir: &Path,
    n_objects: usize,
    res: usize,
    seed: u64,
) -> Result<SynthSummary> {
    write_dataset_with(
        out_dir,
        &SynthConfig::new(n_objects, res, seed),
        &mut |_, _| {},
    )
}

/// Writes a synthetic dataset, split-sum shaded under `cfg.environment` (copied to
/// `environment.exr`); `progress(i, id)` is called after each object.
pub fn write_dataset_with(
    out_dir: &Path,
    cfg: &SynthConfig,
    progress: &mut dyn FnMut(usize, &str),
) -> Result<SynthSummary> {
    let (ll, lighting) = match &cfg.environment {
        Some(p) => {
            let ll = LatLong::load(p)?;
            let lighting = Arc::new(SplitSum::new(&ll)?);
            (ll, lighting)
        }
        None => (
            default_environment(DEFAULT_ENV_WIDTH)?,
            SplitSum::builtin()?,
        ),
    };
    let shade = &move |b: &ShadeBatch| lighting.shade(b);
    if cfg.resolution == 0 {
        return Err(Error::arg(
            "synth::write_dataset",
            "resolution must be positive",
        ));
    }
    let io = |p: &Path, e: std::io::Error| Error::file(p.display(), format!("cannot write: {e}"));
    let final_dir = out_dir;
    let has_entries = |d: &Path| {
        std::fs::read_dir(d)
            .map(|mut r| r.next().is_some())
            .unwrap_or(false)
    };
    if has_entries(final_dir) {
        return Err(Error::file(
            final_dir.display(),
            "exists and is not empty: write a synthetic dataset into a new folder",
        ));
    }
    let partial = partial_dir(final_dir);
    if partial.exists() {
        // What an interrupted earlier write left: never part of a dataset.
        std::fs::remove_dir_all(&partial).map_err(|e| io(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| io(&partial, e))?;
    let out_dir = partial.as_path();
    let mut ids = Vec::with_capacity(cfg.objects);
    let mut captions = serde_json::Map::new();
    for i in 0..cfg.objects {
        if cfg.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst)) {
            std::fs::remove_dir_all(out_dir).map_err(|e| io(out_dir, e))?;
            return Err(Error::arg("synth::write_dataset", format!(
                "interrupted: writing the synthetic dataset {} stopped after {i} of {} objects; nothing was kept",
                final_dir.display(),
                cfg.objects
            )));
        }
        let id = object_id(i);
        let s = object_seed(cfg.seed, i);
        let (scene, caption) = random_object(s);
        let cameras = object_cameras(rng::bits(s, 0xCA3E7A), cfg.resolution)?;
        let files = encode_object(&scene, &cameras, cfg.supersample, shade)?;
        if cfg.tar {
            let path = out_dir.join(format!("{id}.tar"));
            let parent = path.parent().unwrap_or(out_dir);
            std::fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
            let file = std::fs::File::create(&path).map_err(|e| io(&path, e))?;
            let mut builder = tar::Builder::new(std::io::BufWriter::new(file));
            let inst = id.rsplit('/').next().unwrap_or(&id);
            for (rel, bytes) in &files {
                let mut header = tar::Header::new_gnu();
                header.set_size(bytes.len() as u64);
                header.set_mode(0o644);
                header.set_cksum();
                builder
                    .append_data(&mut header, format!("{inst}/{rel}"), bytes.as_slice())
                    .map_err(|e| io(&path, e))?;
            }
            builder
                .into_inner()
                .and_then(|mut w| std::io::Write::flush(&mut w))
                .map_err(|e| io(&path, e))?;
        } else {
            for (rel, bytes) in &files {
                let path = out_dir.join(&id).join(rel);
                if let Some(parent) = path.parent() {
                    std::fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
                }
                std::fs::write(&path, bytes).map_err(|e| io(&path, e))?;
            }
        }
        captions.insert(id.clone(), serde_json::Value::String(caption));
        progress(i, &id);
        ids.push(id);
    }
    std::fs::create_dir_all(out_dir).map_err(|e| io(out_dir, e))?;
    let index = out_dir.join("index.json");
    std::fs::write(
        &index,
        serde_json::to_vec_pretty(&ids).expect("JSON of strings"),
    )
    .map_err(|e| io(&index, e))?;
    let environment = out_dir.join("environment.exr");
    write_environment(&environment, &ll)?;
    let captions_path = out_dir.join("captions.json");
    std::fs::write(
        &captions_path,
        serde_json::to_vec_pretty(&captions).expect("JSON of strings"),
    )
    .map_err(|e| io(&captions_path, e))?;
    // Complete: move it into place (an empty folder there, as `lgaa-train` may leave, goes first).
    if final_dir.exists() {
        std::fs::remove_dir(final_dir).map_err(|e| io(final_dir, e))?;
    }
    std::fs::rename(out_dir, final_dir).map_err(|e| io(final_dir, e))?;
    let (index, environment, captions_path) = (
        final_dir.join("index.json"),
        final_dir.join("environment.exr"),
        final_dir.join("captions.json"),
    );
    Ok(SynthSummary {
        ids,
        index,
        captions: captions_path,
        environment,
    })
}
