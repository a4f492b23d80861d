//! The split-sum BRDF lookup table (FACTS §7), generated here by numerical integration.
//!
//! `LUT[r][n·v] = (A, B)` with `∫ f_spec(v, l)·(n·l) dl = F0·A + B` for GGX with α = r²,
//! height-correlated Smith `G2 = 1 / (1 + Λ(v) + Λ(l))`, `Λ(c) = (√(1 + α²·tan²θ) − 1)/2`, and
//! Schlick Fresnel `F = F0 + (1 − F0)·(1 − v·h)⁵`, so `A = ∫ (1 − Fc)·…`, `B = ∫ Fc·…` with
//! `Fc = (1 − v·h)⁵`. 256×256 texels: rows are roughness, columns n·v, texel centres at
//! `(i + ½)/256`; in each texel `v = (√(1 − (n·v)²), 0, n·v)` and `n = z`.
//!
//! Integration: importance-sampled GGX half vectors on a Hammersley set of [`LUT_SAMPLES`] points
//! (`cos²θh = (1 − ξ₁)/(1 + (α² − 1)ξ₁)`, `φ = 2πξ₂`), each sample weighted by
//! `G2·(v·h)/((n·h)(n·v))` when `n·l > 0`. Against the independent Gauss–Legendre quadrature of
//! `tests/reference/shading_reference.py` the table is accurate to about 1e-4 (see the parity test).
//!
//! Caching: [`BrdfLut::global`] generates the table once per process (about a second on two cores)
//! and keeps it; nothing is written to disk.
//!
//! Lookup ([`lut_lookup`]): bilinear with clamp-to-edge, `x = (n·v)·256 − ½` (column),
//! `y = r·256 − ½` (row), as nvdiffrast's `texture(…, filter_mode='linear', boundary_mode='clamp')`.
//! Outside the texel-centre range the value is the edge value and the gradient is zero.

use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_tensor::{Error, Result, Tensor};
use rayon::prelude::*;
use std::sync::{Arc, OnceLock};

pub const LUT_SIZE: usize = 256;
pub const LUT_SAMPLES: usize = 4096;

/// The table, `[256 (roughness), 256 (n·v), 2 (A, B)]` row-major, f64.
#[derive(Clone, Debug)]
pub struct BrdfLut {
    pub data: Vec<f64>,
}

fn radical_inverse(mut i: u32) -> f64 {
    i = i.reverse_bits();
    i as f64 / 4294967296.0
}

/// Height-correlated Smith Λ for a direction at cosine `c` to the normal.
fn smith_lambda(c: f64, a2: f64) -> f64 {
    let c2 = c * c;
    0.5 * ((1.0 + a2 * (1.0 - c2) / c2).sqrt() - 1.0)
}

/// `(A, B)` at one (n·v, roughness) by importance-sampled GGX on `samples` Hammersley points.
pub fn integrate_brdf(nv: f64, roughness: f64, samples: usize) -> [f64; 2] {
    let alpha = roughness * roughness;
    let a2 = alpha * alpha;
    let v = [(1.0 - nv * nv).max(0.0).sqrt(), 0.0, nv];
    let lv = smith_lambda(nv, a2);
    let (mut sa, mut sb) = (0.0, 0.0);
    for i in 0..samples {
        let xi1 = (i as f64 + 0.5) / samples as f64;
        let phi = 2.0 * std::f64::consts::PI * radical_inverse(i as u32);
        let cos2 = (1.0 - xi1) / (1.0 + (a2 - 1.0) * xi1);
        let (ct, st) = (cos2.sqrt(), (1.0 - cos2).max(0.0).sqrt());
        let h = [st * phi.cos(), st * phi.sin(), ct];
        let vh = v[0] * h[0] + v[2] * h[2];
        let nl = 2.0 * vh * h[2] - nv;
        if nl <= 0.0 {
            continue;
        }
        let g2 = 1.0 / (1.0 + lv + smith_lambda(nl, a2));
        let g_vis = g2 * vh / (ct * nv);
        let fc = (1.0 - vh).powi(5);
        sa += (1.0 - fc) * g_vis;
        sb += fc * g_vis;
    }
    [sa / samples as f64, sb / samples as f64]
}

impl BrdfLut {
    /// Generates the table with `samples` Hammersley points per texel.
    pub fn generate(samples: usize) -> BrdfLut {
        let n = LUT_SIZE;
        let mut data = vec![0.0; n * n * 2];
        data.par_chunks_mut(n * 2).enumerate().for_each(|(row, out)| {
            let r = (row as f64 + 0.5) / n as f64;
            for col in 0..n {
                let nv = (col as f64 + 0.5) / n as f64;
                let ab = integrate_brdf(nv, r, samples);
                out[col * 2] = ab[0];
                out[col * 2 + 1] = ab[1];
            }
        });
        BrdfLut { data }
    }

    /// The table with [`LUT_SAMPLES`] samples, generated once per process.
    pub fn global() -> Arc<BrdfLut> {
        static LUT: OnceLock<Arc<BrdfLut>> = OnceLock::new();
        LUT.get_or_init(|| Arc::new(BrdfLut::generate(LUT_SAMPLES))).clone()
    }

    pub fn get(&self, row: usize, col: usize) -> [f64; 2] {
        let i = (row * LUT_SIZE + col) * 2;
        [self.data[i], self.data[i + 1]]
    }

    /// Bilinear `(A, B)` and its derivatives `(∂/∂(n·v), ∂/∂r)` for each of A and B.
    fn bilinear(&self, nv: f64, r: f64) -> ([f64; 2], [[f64; 2]; 2]) {
        let n = LUT_SIZE as f64;
        let coord = |t: f64| {
            let x = t * n - 0.5;
            let inside = x > 0.0 && x < n - 1.0;
            let x = x.clamp(0.0, n - 1.0);
            let x0 = x.floor().min(n - 2.0);
            (x0 as usize, x - x0, if inside { n } else { 0.0 })
        };
        let (c0, fx, dx) = coord(nv);
        let (r0, fy, dy) = coord(r);
        let (t00, t01, t10, t11) = (self.get(r0, c0), self.get(r0, c0 + 1), self.get(r0 + 1, c0), self.get(r0 + 1, c0 + 1));
        let mut val = [0.0; 2];
        let mut der = [[0.0; 2]; 2];
        for k in 0..2 {
            val[k] = (1.0 - fy) * ((1.0 - fx) * t00[k] + fx * t01[k]) + fy * ((1.0 - fx) * t10[k] + fx * t11[k]);
            der[k][0] = dx * ((1.0 - fy) * (t01[k] - t00[k]) + fy * (t11[k] - t10[k]));
            der[k][1] = dy * ((1.0 - fx) * (t10[k] - t00[k]) + fx * (t11[k] - t01[k]));
        }
        (val, der)
    }
}

struct LutOp {
    lut: Arc<BrdfLut>,
}

/// `[B, 1, …]` inputs → (batch, pixels per image).
fn check(op: &'static str, nv: &Tensor, r: &Tensor) -> Result<(usize, usize)> {
    if nv.shape() != r.shape() || nv.rank() < 2 || nv.shape()[1] != 1 {
        return Err(Error::shape(op, format!("expects n·v and roughness of one shape [B, 1, …], got {:?} and {:?}", nv.shape(), r.shape())));
    }
    if nv.dtype() != r.dtype() || !nv.dtype().is_float() {
        return Err(Error::DTypeMismatch { op, lhs: nv.dtype(), rhs: r.dtype() });
    }
    Ok((nv.shape()[0], nv.numel() / nv.shape()[0].max(1)))
}

impl CustomOp for LutOp {
    fn name(&self) -> &'static str {
        "brdf_lut"
    }

    fn forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let (b, p) = check("brdf_lut", inputs[0], inputs[1])?;
        let (nv, r) = (inputs[0].to_vec_f64()?, inputs[1].to_vec_f64()?);
        if let Some(i) = nv.iter().chain(&r).position(|v| !v.is_finite()) {
            return Err(Error::arg("brdf_lut", format!("non-finite n·v or roughness at element {}", i % nv.len().max(1))));
        }
        let mut out = vec![0.0; b * 2 * p];
        for bi in 0..b {
            for k in 0..p {
                let (v, _) = self.lut.bilinear(nv[bi * p + k], r[bi * p + k]);
                out[(bi * 2) * p + k] = v[0];
                out[(bi * 2 + 1) * p + k] = v[1];
            }
        }
        let mut shape = inputs[0].shape().to_vec();
        shape[1] = 2;
        Ok(vec![Tensor::from_vec(out, &shape)?.to_dtype(inputs[0].dtype())?])
    }

    fn backward(&self, inputs: &[Tensor], _outputs: &[Tensor], grads: &[Option<Tensor>]) -> Result<Vec<Option<Tensor>>> {
        let Some(g) = &grads[0] else { return Ok(vec![None, None]) };
        let (b, p) = check("brdf_lut", &inputs[0], &inputs[1])?;
        let (nv, r, g) = (inputs[0].to_vec_f64()?, inputs[1].to_vec_f64()?, g.to_vec_f64()?);
        let (mut gnv, mut gr) = (vec![0.0; b * p], vec![0.0; b * p]);
        for bi in 0..b {
            for k in 0..p {
                let i = bi * p + k;
                let (_, d) = self.lut.bilinear(nv[i], r[i]);
                let (ga, gb) = (g[(bi * 2) * p + k], g[(bi * 2 + 1) * p + k]);
                gnv[i] = ga * d[0][0] + gb * d[1][0];
                gr[i] = ga * d[0][1] + gb * d[1][1];
            }
        }
        let dt = inputs[0].dtype();
        let shape = inputs[0].shape();
        Ok(vec![Some(Tensor::from_vec(gnv, shape)?.to_dtype(dt)?), Some(Tensor::from_vec(gr, shape)?.to_dtype(dt)?)])
    }
}

/// `(A, B)` as `[B, 2, …]` from `n·v` and roughness `[B, 1, …]`, differentiable in both.
pub fn lut_lookup(lut: &Arc<BrdfLut>, nv: &Var, roughness: &Var) -> Result<Var> {
    Ok(apply_custom(Arc::new(LutOp { lut: lut.clone() }), &[nv, roughness])?.remove(0))
}
