//! The split-sum BRDF lookup table (docs/facts.md §7), generated here by numerical integration.
//!
//! `LUT[r][n·v] = (A, B)` with `∫ f_spec(v, l)·(n·l) dl = F0·A + B` for GGX with α = r²,
//! height-correlated Smith `G2 = 1 / (1 + Λ(v) + Λ(l))`, `Λ(c) = (√(1 + α²·tan²θ) − 1)/2`, and
//! Schlick Fresnel `F = F0 + (1 − F0)·(1 − v·h)⁵`, so `A = ∫ (1 − Fc)·…`, `B = ∫ Fc·…` with
//! `Fc = (1 − v·h)⁵`. 256×256 texels: rows are roughness, columns n·v, texel centres at
//! `(i + ½)/256`; in each texel `v = (√(1 − (n·v)²), 0, n·v)` and `n = z`.
//!
//! Integration: GGX visible-normal sampling ([`integrate_brdf`]) on a Hammersley set of
//! [`LUT_SAMPLES`] = 4096 points per texel (`ξ₁ = (i + ½)/N`, `ξ₂` = base-2 radical inverse of i).
//! Against the independent Gauss–Legendre quadrature of `tests/reference/shading_reference.py`
//! (converged to ~1e-9) the worst texel error is about 2.6e-4, at grazing n·v (column 0); 16384
//! samples would give ~8e-5 at four times the cost.
//!
//! Caching: generating takes about 25 s on two (shared) cores, so [`BrdfLut::global`] keeps the table
//! in `$LGAA_HOME/weights/brdf_lut_256_vndf4096.safetensors` (next to the LPIPS weights) and in
//! memory for the process; a missing or malformed cache file is regenerated.
//!
//! Lookup ([`lut_lookup`]): bilinear with clamp-to-edge, `x = (n·v)·256 − ½` (column),
//! `y = r·256 − ½` (row), as nvdiffrast's `texture(…, filter_mode='linear', boundary_mode='clamp')`.
//! Outside the texel-centre range the value is the edge value and the gradient is zero.

use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_tensor::{DType, Device, Error, Result, Tensor};
use rayon::prelude::*;
use std::sync::{Arc, Mutex, OnceLock};

pub const LUT_SIZE: usize = 256;
pub const LUT_SAMPLES: usize = 4096;

/// The table, `[256 (roughness), 256 (n·v), 2 (A, B)]` row-major, f64.
pub struct BrdfLut {
    pub data: Vec<f64>,
    /// f32 copies on the devices the table was looked up on (uploaded once per device).
    on_device: Mutex<Vec<Tensor>>,
}

impl Clone for BrdfLut {
    fn clone(&self) -> Self {
        BrdfLut::new(self.data.clone())
    }
}

impl std::fmt::Debug for BrdfLut {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "BrdfLut({LUT_SIZE}×{LUT_SIZE}×2)")
    }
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

/// `(A, B)` at one (n·v, roughness) by sampling GGX visible normals (Heitz 2018, "Sampling the GGX
/// distribution of visible normals") on `samples` Hammersley points. With `pdf(l) = G1(v)·(v·h)·D(h)
/// / (4·(n·v)·(v·h))` each sample's weight is `G2/G1(v) = (1 + Λ(v))/(1 + Λ(v) + Λ(l))` when
/// `n·l > 0`: bounded by 1, so grazing n·v converges as well as normal incidence (plain
/// importance sampling of D has weights up to ~1/(n·v)² there and was off by 1e-2 at 4096 samples).
pub fn integrate_brdf(nv: f64, roughness: f64, samples: usize) -> [f64; 2] {
    let alpha = roughness * roughness;
    let a2 = alpha * alpha;
    let v = [(1.0 - nv * nv).max(0.0).sqrt(), 0.0, nv];
    let lv = smith_lambda(nv, a2);
    // The view direction in the hemisphere configuration (stretched by α); v.y = 0, so T1 = y.
    let vh = {
        let (x, z) = (alpha * v[0], v[2]);
        let n = (x * x + z * z).sqrt();
        [x / n, 0.0, z / n]
    };
    let t1v = [0.0, 1.0, 0.0];
    let t2v = [-vh[2] * t1v[1], 0.0, vh[0] * t1v[1]]; // cross(vh, T1)
    let s = 0.5 * (1.0 + vh[2]);
    let (mut sa, mut sb) = (0.0, 0.0);
    for i in 0..samples {
        let u1 = (i as f64 + 0.5) / samples as f64;
        let phi = 2.0 * std::f64::consts::PI * radical_inverse(i as u32);
        let r = u1.sqrt();
        let t1 = r * phi.cos();
        let t2 = (1.0 - s) * (1.0 - t1 * t1).max(0.0).sqrt() + s * r * phi.sin();
        let tz = (1.0 - t1 * t1 - t2 * t2).max(0.0).sqrt();
        let nh = [0, 1, 2].map(|k| t1 * t1v[k] + t2 * t2v[k] + tz * vh[k]);
        let h = {
            let (x, y, z) = (alpha * nh[0], alpha * nh[1], nh[2].max(0.0));
            let n = (x * x + y * y + z * z).sqrt();
            [x / n, y / n, z / n]
        };
        let vdh = v[0] * h[0] + v[2] * h[2];
        let nl = 2.0 * vdh * h[2] - nv;
        if nl <= 0.0 {
            continue;
        }
        let w = (1.0 + lv) / (1.0 + lv + smith_lambda(nl, a2));
        let fc = (1.0 - vdh).max(0.0).powi(5);
        sa += (1.0 - fc) * w;
        sb += fc * w;
    }
    [sa / samples as f64, sb / samples as f64]
}

impl BrdfLut {
    /// A table from its `[256, 256, 2]` values (row-major).
    pub fn new(data: Vec<f64>) -> BrdfLut {
        BrdfLut {
            data,
            on_device: Mutex::new(vec![]),
        }
    }

    /// The table as an f32 tensor `[256, 256, 2]` on `device` (kept, so each device gets one
    /// upload).
    pub fn table_on(&self, device: &Device) -> Result<Tensor> {
        let mut cache = self
            .on_device
            .lock()
            .map_err(|_| Error::arg("brdf_lut", "the device-table cache lock is poisoned"))?;
        if let Some(t) = cache.iter().find(|t| t.device().same(device)) {
            return Ok(t.clone());
        }
        let t = Tensor::from_vec(self.data.clone(), &[LUT_SIZE, LUT_SIZE, 2])?
            .to_dtype(DType::F32)?
            .to_device(device)?;
        cache.push(t.clone());
        Ok(t)
    }

    /// Generates the table with `samples` Hammersley points per texel.
    pub fn generate(samples: usize) -> BrdfLut {
        let n = LUT_SIZE;
        let mut data = vec![0.0; n * n * 2];
        data.par_chunks_mut(n * 2)
            .enumerate()
            .for_each(|(row, out)| {
                let r = (row as f64 + 0.5) / n as f64;
                for col in 0..n {
                    let nv = (col as f64 + 0.5) / n as f64;
                    let ab = integrate_brdf(nv, r, samples);
                    out[col * 2] = ab[0];
                    out[col * 2 + 1] = ab[1];
                }
            });
        BrdfLut::new(data)
    }

    /// The table with [`LUT_SAMPLES`] samples: read from the disk cache [`BrdfLut::cache_path`] when
    /// present and well-formed, else generated and written there (best effort: an unwritable
    /// directory only costs the regeneration next time); kept in memory for the process.
    pub fn global() -> Arc<BrdfLut> {
        static LUT: OnceLock<Arc<BrdfLut>> = OnceLock::new();
        LUT.get_or_init(|| {
            let path = BrdfLut::cache_path();
            if let Some(lut) = BrdfLut::read(&path) {
                return Arc::new(lut);
            }
            let lut = BrdfLut::generate(LUT_SAMPLES);
            let _ = lut.write(&path);
            Arc::new(lut)
        })
        .clone()
    }

    /// `$LGAA_HOME/weights/brdf_lut_256_vndf4096.safetensors` (default home `~/.cache/lgaa`); the
    /// name carries the method and sample count, so a change of either never reads a stale table.
    pub fn cache_path() -> std::path::PathBuf {
        lgaa_weights::default_weights_dir()
            .join(format!("brdf_lut_{LUT_SIZE}_vndf{LUT_SAMPLES}.safetensors"))
    }

    fn read(path: &std::path::Path) -> Option<BrdfLut> {
        let st = lgaa_tensor::safetensors::load(path).ok()?;
        let t = st.get("lut").ok()?;
        if t.shape() != [LUT_SIZE, LUT_SIZE, 2] {
            return None;
        }
        let data = t.to_vec_f64().ok()?;
        data.iter()
            .all(|v| v.is_finite())
            .then(|| BrdfLut::new(data))
    }

    /// Writes the table (f64) through a temporary file and a rename, so concurrent processes never
    /// read a partial file.
    pub fn write(&self, path: &std::path::Path) -> Result<()> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::Io {
                context: format!("creating {}", dir.display()),
                source: e,
            })?;
        }
        let t = Tensor::from_vec(self.data.clone(), &[LUT_SIZE, LUT_SIZE, 2])?;
        let tmp = path.with_extension(format!("tmp{}", std::process::id()));
        let meta = [
            ("samples".to_string(), LUT_SAMPLES.to_string()),
            ("method".to_string(), "GGX VNDF, Hammersley".to_string()),
        ]
        .into();
        lgaa_tensor::safetensors::save(&tmp, &[("lut", &t)], &meta)?;
        std::fs::rename(&tmp, path).map_err(|e| Error::Io {
            context: format!("renaming {} to {}", tmp.display(), path.display()),
            source: e,
        })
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
        let (t00, t01, t10, t11) = (
            self.get(r0, c0),
            self.get(r0, c0 + 1),
            self.get(r0 + 1, c0),
            self.get(r0 + 1, c0 + 1),
        );
        let mut val = [0.0; 2];
        let mut der = [[0.0; 2]; 2];
        for k in 0..2 {
            val[k] = (1.0 - fy) * ((1.0 - fx) * t00[k] + fx * t01[k])
                + fy * ((1.0 - fx) * t10[k] + fx * t11[k]);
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
        return Err(Error::shape(
            op,
            format!(
                "expects n·v and roughness of one shape [B, 1, …], got {:?} and {:?}",
                nv.shape(),
                r.shape()
            ),
        ));
    }
    if nv.dtype() != r.dtype() || !nv.dtype().is_float() {
        return Err(Error::DTypeMismatch {
            op,
            lhs: nv.dtype(),
            rhs: r.dtype(),
        });
    }
    Ok((nv.shape()[0], nv.numel() / nv.shape()[0].max(1)))
}

impl CustomOp for LutOp {
    fn name(&self) -> &'static str {
        "brdf_lut"
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_forward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[&Tensor],
    ) -> Result<Vec<Tensor>> {
        let (_, p) = check("brdf_lut", inputs[0], inputs[1])?;
        let table = self.lut.table_on(inputs[0].device())?;
        Ok(vec![super::gpu::lut_forward(
            d, &table, inputs[0], inputs[1], p,
        )?])
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_backward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grads: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let Some(g) = &grads[0] else {
            return Ok(vec![None, None]);
        };
        let (_, p) = check("brdf_lut", &inputs[0], &inputs[1])?;
        let table = self.lut.table_on(inputs[0].device())?;
        let [gnv, gr] = super::gpu::lut_backward(d, &table, &inputs[0], &inputs[1], g, p)?;
        Ok(vec![Some(gnv), Some(gr)])
    }

    fn cpu_forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let (b, p) = check("brdf_lut", inputs[0], inputs[1])?;
        let (nv, r) = (inputs[0].to_vec_f64()?, inputs[1].to_vec_f64()?);
        if let Some(i) = nv.iter().chain(&r).position(|v| !v.is_finite()) {
            return Err(Error::arg(
                "brdf_lut",
                format!(
                    "non-finite n·v or roughness at element {}",
                    i % nv.len().max(1)
                ),
            ));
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
        Ok(vec![
            Tensor::from_vec(out, &shape)?.to_dtype(inputs[0].dtype())?
        ])
    }

    fn cpu_backward(
        &self,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grads: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let Some(g) = &grads[0] else {
            return Ok(vec![None, None]);
        };
        let (b, p) = check("brdf_lut", &inputs[0], &inputs[1])?;
        let (nv, r, g) = (
            inputs[0].to_vec_f64()?,
            inputs[1].to_vec_f64()?,
            g.to_vec_f64()?,
        );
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
        Ok(vec![
            Some(Tensor::from_vec(gnv, shape)?.to_dtype(dt)?),
            Some(Tensor::from_vec(gr, shape)?.to_dtype(dt)?),
        ])
    }
}

/// `(A, B)` as `[B, 2, …]` from `n·v` and roughness `[B, 1, …]`, differentiable in both.
pub fn lut_lookup(lut: &Arc<BrdfLut>, nv: &Var, roughness: &Var) -> Result<Var> {
    Ok(apply_custom(Arc::new(LutOp { lut: lut.clone() }), &[nv, roughness])?.remove(0))
}
