//! A dense reference renderer for tests: every pixel × every splat, splats sorted by centre depth,
//! the same rules as the tiled rasterizer (docs/facts.md §6) written again, plainly, without tiles lists,
//! shared helpers or reverse passes.
//!
//! It is generic over [`Real`], so running it on [`Dual`] numbers (forward-mode autodiff, one
//! parameter at a time) gives **exact** derivatives of the same piecewise-smooth function — a
//! reference for the tiled renderer's analytic backward that, unlike finite differences, does not
//! care how close a pixel is to a threshold. Slow by design: tiny scenes only.

use crate::camera::Camera;
use std::ops::{Add, Div, Mul, Neg, Sub};

/// The scalar operations the oracle needs.
pub trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    fn cst(v: f64) -> Self;
    fn val(self) -> f64;
    fn exp(self) -> Self;
    fn sqrt(self) -> Self;
}

impl Real for f64 {
    fn cst(v: f64) -> Self {
        v
    }
    fn val(self) -> f64 {
        self
    }
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
}

/// A dual number `v + d·ε` (ε² = 0): `d` carries the derivative along one direction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dual {
    pub v: f64,
    pub d: f64,
}

impl Add for Dual {
    type Output = Dual;
    fn add(self, o: Dual) -> Dual {
        Dual {
            v: self.v + o.v,
            d: self.d + o.d,
        }
    }
}
impl Sub for Dual {
    type Output = Dual;
    fn sub(self, o: Dual) -> Dual {
        Dual {
            v: self.v - o.v,
            d: self.d - o.d,
        }
    }
}
impl Mul for Dual {
    type Output = Dual;
    fn mul(self, o: Dual) -> Dual {
        Dual {
            v: self.v * o.v,
            d: self.d * o.v + self.v * o.d,
        }
    }
}
impl Div for Dual {
    type Output = Dual;
    fn div(self, o: Dual) -> Dual {
        Dual {
            v: self.v / o.v,
            d: (self.d * o.v - self.v * o.d) / (o.v * o.v),
        }
    }
}
impl Neg for Dual {
    type Output = Dual;
    fn neg(self) -> Dual {
        Dual {
            v: -self.v,
            d: -self.d,
        }
    }
}
impl Real for Dual {
    fn cst(v: f64) -> Self {
        Dual { v, d: 0.0 }
    }
    fn val(self) -> f64 {
        self.v
    }
    fn exp(self) -> Self {
        let e = self.v.exp();
        Dual {
            v: e,
            d: self.d * e,
        }
    }
    fn sqrt(self) -> Self {
        let s = self.v.sqrt();
        Dual {
            v: s,
            d: self.d / (2.0 * s),
        }
    }
}

/// Splat parameters of one object as flat arrays (layouts as [`crate::Splats`]).
#[derive(Clone, Debug)]
pub struct Scene<R> {
    pub positions: Vec<R>,
    pub quaternions: Vec<R>,
    pub scales: Vec<R>,
    pub opacity: Vec<R>,
    pub features: Vec<R>,
    pub channels: usize,
    pub background: Vec<R>,
}

/// Dense images, `[C,H,W]` / `[H,W]` / `[3,H,W]` as [`crate::ViewImages`].
#[derive(Clone, Debug)]
pub struct Images<R> {
    pub features: Vec<R>,
    pub alpha: Vec<R>,
    pub depth: Vec<R>,
    pub median_depth: Vec<R>,
    pub normal_cam: Vec<R>,
    pub normal_world: Vec<R>,
    pub distortion: Vec<R>,
}

type V3<R> = [R; 3];

fn dot<R: Real>(a: V3<R>, b: V3<R>) -> R {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross<R: Real>(a: V3<R>, b: V3<R>) -> V3<R> {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `m · v` with a constant (camera) matrix given by rows.
fn mat_vec<R: Real>(m: [[f64; 3]; 3], v: V3<R>) -> V3<R> {
    let row = |r: [f64; 3]| R::cst(r[0]) * v[0] + R::cst(r[1]) * v[1] + R::cst(r[2]) * v[2];
    [row(m[0]), row(m[1]), row(m[2])]
}

struct Prepared<R> {
    tu: V3<R>,
    tv: V3<R>,
    tw: V3<R>,
    centre: [R; 2],
    normal_cam: V3<R>,
    normal_world: V3<R>,
    /// Tile rectangle [x0, x1) × [y0, y1).
    rect: [i64; 4],
    index: usize,
}

fn prepare<R: Real>(s: &Scene<R>, i: usize, cam: &Camera) -> Option<Prepared<R>> {
    let q = &s.quaternions[4 * i..4 * i + 4];
    let qn2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    // A zero quaternion is the identity rotation (as the tiled renderer documents).
    let (w, x, y, z) = if qn2.val() == 0.0 {
        (R::cst(1.0), R::cst(0.0), R::cst(0.0), R::cst(0.0))
    } else {
        let n = qn2.sqrt();
        (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
    };
    let one = R::cst(1.0);
    let two = R::cst(2.0);
    // Rotation matrix by rows.
    let rot = [
        [
            one - two * (y * y + z * z),
            two * (x * y - w * z),
            two * (x * z + w * y),
        ],
        [
            two * (x * y + w * z),
            one - two * (x * x + z * z),
            two * (y * z - w * x),
        ],
        [
            two * (x * z - w * y),
            two * (y * z + w * x),
            one - two * (x * x + y * y),
        ],
    ];
    let column = |j: usize| [rot[0][j], rot[1][j], rot[2][j]];
    let (su, sv) = (s.scales[2 * i], s.scales[2 * i + 1]);
    let t_u = column(0).map(|v| v * su);
    let t_v = column(1).map(|v| v * sv);
    let mut nw = column(2);
    let rcw = [
        cam.r_cw.row(0).to_array(),
        cam.r_cw.row(1).to_array(),
        cam.r_cw.row(2).to_array(),
    ];
    let mu = [
        s.positions[3 * i],
        s.positions[3 * i + 1],
        s.positions[3 * i + 2],
    ];
    let mut pc = mat_vec(rcw, mu);
    for k in 0..3 {
        pc[k] = pc[k] + R::cst(cam.t_cw[k]);
    }
    if pc[2].val() <= 0.2 {
        return None;
    }
    let mut nc = mat_vec(rcw, nw);
    let cos = -dot(pc, nc).val();
    if cos == 0.0 {
        return None;
    }
    if cos < 0.0 {
        nc = nc.map(|v| -v);
        nw = nw.map(|v| -v);
    }
    // Columns of the splat-to-camera matrix, then M = K · W by rows.
    let a = mat_vec(rcw, t_u);
    let b = mat_vec(rcw, t_v);
    let wcols = [a, b, pc];
    let k = [
        [cam.fx, 0.0, cam.cx],
        [0.0, cam.fy, cam.cy],
        [0.0, 0.0, 1.0],
    ];
    let mrow = |r: usize| -> V3<R> {
        let e = |c: usize| {
            R::cst(k[r][0]) * wcols[c][0]
                + R::cst(k[r][1]) * wcols[c][1]
                + R::cst(k[r][2]) * wcols[c][2]
        };
        [e(0), e(1), e(2)]
    };
    let (tu, tv, tw) = (mrow(0), mrow(1), mrow(2));
    let tvec = [R::cst(9.0), R::cst(9.0), R::cst(-1.0)];
    let d = tvec[0] * tw[0] * tw[0] + tvec[1] * tw[1] * tw[1] + tvec[2] * tw[2] * tw[2];
    if d.val() == 0.0 {
        return None;
    }
    let f = tvec.map(|t| t / d);
    let cx = f[0] * tu[0] * tw[0] + f[1] * tu[1] * tw[1] + f[2] * tu[2] * tw[2];
    let cy = f[0] * tv[0] * tw[0] + f[1] * tv[1] * tw[1] + f[2] * tv[2] * tw[2];
    let ex = f[0] * tu[0] * tu[0] + f[1] * tu[1] * tu[1] + f[2] * tu[2] * tu[2];
    let ey = f[0] * tv[0] * tv[0] + f[1] * tv[1] * tv[1] + f[2] * tv[2] * tv[2];
    let hx = (cx.val() * cx.val() - ex.val()).max(1e-4).sqrt();
    let hy = (cy.val() * cy.val() - ey.val()).max(1e-4).sqrt();
    #[allow(clippy::approx_constant)] // the official FilterSize literal, not 1/√2
    let radius = hx.max(hy).max(3.0 * 0.707106).ceil();
    let finite = [tu, tv, tw, nc]
        .iter()
        .all(|v| v.iter().all(|c| c.val().is_finite()))
        && cx.val().is_finite()
        && cy.val().is_finite();
    if !finite {
        return None;
    }
    let gx = cam.width.div_ceil(16) as i64;
    let gy = cam.height.div_ceil(16) as i64;
    let clampi = |v: f64, g: i64| -> i64 { (v.trunc().max(0.0).min(g as f64)) as i64 };
    let rect = [
        clampi((cx.val() - radius) / 16.0, gx),
        clampi((cx.val() + radius + 15.0) / 16.0, gx),
        clampi((cy.val() - radius) / 16.0, gy),
        clampi((cy.val() + radius + 15.0) / 16.0, gy),
    ];
    Some(Prepared {
        tu,
        tv,
        tw,
        centre: [cx, cy],
        normal_cam: nc,
        normal_world: nw,
        rect,
        index: i,
    })
}

/// Renders one view densely.
pub fn render<R: Real>(s: &Scene<R>, cam: &Camera) -> Images<R> {
    let n = s.positions.len() / 3;
    let (w, h, c) = (cam.width, cam.height, s.channels);
    let hw = w * h;
    let mut prepared: Vec<Prepared<R>> = (0..n).filter_map(|i| prepare(s, i, cam)).collect();
    prepared.sort_by(|a, b| {
        a.tw[2]
            .val()
            .total_cmp(&b.tw[2].val())
            .then(a.index.cmp(&b.index))
    });
    let zero = R::cst(0.0);
    let mut img = Images {
        features: vec![zero; c * hw],
        alpha: vec![zero; hw],
        depth: vec![zero; hw],
        median_depth: vec![zero; hw],
        normal_cam: vec![zero; 3 * hw],
        normal_world: vec![zero; 3 * hw],
        distortion: vec![zero; hw],
    };
    let m_of = |d: R| R::cst(100.0 / (100.0 - 0.2)) * (R::cst(1.0) - R::cst(0.2) / d);
    for py in 0..h {
        for px in 0..w {
            let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
            let (tile_x, tile_y) = ((px / 16) as i64, (py / 16) as i64);
            let mut t = R::cst(1.0);
            let mut acc_f = vec![zero; c];
            let (mut acc_d, mut m1, mut m2, mut dist, mut median) = (zero, zero, zero, zero, zero);
            let mut nc = [zero; 3];
            let mut nw = [zero; 3];
            for sp in &prepared {
                if tile_x < sp.rect[0]
                    || tile_x >= sp.rect[1]
                    || tile_y < sp.rect[2]
                    || tile_y >= sp.rect[3]
                {
                    continue;
                }
                let kk = [
                    R::cst(x) * sp.tw[0] - sp.tu[0],
                    R::cst(x) * sp.tw[1] - sp.tu[1],
                    R::cst(x) * sp.tw[2] - sp.tu[2],
                ];
                let ll = [
                    R::cst(y) * sp.tw[0] - sp.tv[0],
                    R::cst(y) * sp.tw[1] - sp.tv[1],
                    R::cst(y) * sp.tw[2] - sp.tv[2],
                ];
                let p = cross(kk, ll);
                if p[2].val() == 0.0 {
                    continue;
                }
                let u = p[0] / p[2];
                let v = p[1] / p[2];
                let rho3d = u * u + v * v;
                let dx = sp.centre[0] - R::cst(x);
                let dy = sp.centre[1] - R::cst(y);
                let rho2d = R::cst(2.0) * (dx * dx + dy * dy);
                let (rho, depth) = if rho3d.val() <= rho2d.val() {
                    (rho3d, u * sp.tw[0] + v * sp.tw[1] + sp.tw[2])
                } else {
                    (rho2d, sp.tw[2])
                };
                if !(depth.val() >= 0.2) || !rho.val().is_finite() {
                    continue;
                }
                let o = s.opacity[sp.index];
                let raw = o * (R::cst(-0.5) * rho).exp();
                let alpha = if raw.val() > 0.99 { R::cst(0.99) } else { raw };
                if !(alpha.val() >= 1.0 / 255.0) {
                    continue;
                }
                let next_t = t * (R::cst(1.0) - alpha);
                if next_t.val() < 1e-4 {
                    break;
                }
                let wgt = alpha * t;
                let m = m_of(depth);
                dist = dist + (m * m * (R::cst(1.0) - t) + m2 - R::cst(2.0) * m * m1) * wgt;
                m1 = m1 + m * wgt;
                m2 = m2 + m * m * wgt;
                if t.val() > 0.5 {
                    median = depth;
                }
                for ch in 0..c {
                    acc_f[ch] = acc_f[ch] + wgt * s.features[sp.index * c + ch];
                }
                acc_d = acc_d + wgt * depth;
                for k in 0..3 {
                    nc[k] = nc[k] + wgt * sp.normal_cam[k];
                    nw[k] = nw[k] + wgt * sp.normal_world[k];
                }
                t = next_t;
            }
            let pix = py * w + px;
            for ch in 0..c {
                img.features[ch * hw + pix] = if ch < s.background.len() {
                    acc_f[ch] + t * s.background[ch]
                } else {
                    acc_f[ch]
                };
            }
            let a = R::cst(1.0) - t;
            img.alpha[pix] = a;
            img.depth[pix] = if a.val() > 0.0 { acc_d / a } else { zero };
            img.median_depth[pix] = median;
            for k in 0..3 {
                img.normal_cam[k * hw + pix] = nc[k];
                img.normal_world[k * hw + pix] = nw[k];
            }
            img.distortion[pix] = dist;
        }
    }
    img
}

impl Scene<f64> {
    /// The scene as dual numbers with derivative 1 on parameter `which` (flat index over positions,
    /// quaternions, scales, opacity, features, background, in that order) and 0 elsewhere.
    pub fn seeded(&self, which: usize) -> Scene<Dual> {
        let mut k = 0usize;
        let mut lift = |v: &[f64]| -> Vec<Dual> {
            v.iter()
                .map(|&x| {
                    let d = if k == which { 1.0 } else { 0.0 };
                    k += 1;
                    Dual { v: x, d }
                })
                .collect()
        };
        Scene {
            positions: lift(&self.positions),
            quaternions: lift(&self.quaternions),
            scales: lift(&self.scales),
            opacity: lift(&self.opacity),
            features: lift(&self.features),
            channels: self.channels,
            background: lift(&self.background),
        }
    }

    pub fn num_params(&self) -> usize {
        self.positions.len()
            + self.quaternions.len()
            + self.scales.len()
            + self.opacity.len()
            + self.features.len()
            + self.background.len()
    }
}
