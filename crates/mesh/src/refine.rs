//! Texture refinement against the multi-view diffusion images [paper]: the baked textures are
//! optimised so that the mesh, rendered from the MV images' cameras, reproduces those images —
//! only inside the 2DGS's alpha masks [paper, robustness rule 2].
//!
//! The geometry is fixed, so it is rasterized once: per pixel of each view its uv, interpolated
//! normal and direction to the camera. The parameters are the texels as logits; each step samples
//! the textures at the cached uvs ([`crate::raster::texture`]), shades them (split-sum shading of
//! `lgaa-shading` under a uniform white environment, or no shading at all: the albedo itself is
//! compared), and takes an Adam step on
//!
//! `masked MSE(sRGB image, MV image) + lpips·LPIPS(masked image, MV image) + tv·TV(textures)
//!  + pull·mean((mr − mr₀)²)`,
//!
//! where the mask is (2DGS alpha > 0.5) ∩ (mesh covers the pixel). Texels that no masked pixel
//! samples (the four bilinear taps of every masked pixel's uv) are held at their initial values by
//! construction — the texture is `t₀ + touched·(σ(θ) − t₀)` — so they come out byte for byte as
//! baked, whatever the regularisers do. A view whose 2DGS mask disagrees with the MV image's
//! foreground (IoU below `min_mask_iou`) is skipped and reported.

use crate::raster::{interpolate, rasterize, texture};
use crate::uv::SplitMesh;
use glam::DVec3;
use image::RgbImage;
use lgaa_autodiff::Var;
use lgaa_render::Camera;
use lgaa_tensor::ops::optim::AdamWStep;
use lgaa_tensor::{DType, Device, Error, Result, Tensor};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// How the refinement shades the textures before comparing with the MV images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RefineLight {
    /// Split-sum shading under a uniform white environment (radiance 1).
    Uniform,
    /// The sRGB albedo is compared directly (lighting gets baked into the albedo; for comparison).
    None,
    /// Split-sum shading under an environment optimised jointly with the textures (a base cube of
    /// `env_resolution`², log-radiance, starting uniform white), as `lgaa prep-shading` recovers
    /// lighting. Albedo and light trade off in overall scale; the baked albedo is the start.
    Recover,
}

/// Settings of [`refine`] (the `[refine]` section of the mesh config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefineSettings {
    pub steps: usize,
    /// Adam learning rate on the logits.
    pub lr: f64,
    pub light: RefineLight,
    /// Weight of the L1 total variation of every texture.
    pub tv_weight: f64,
    /// Weight of the L2 pull of metallic and roughness toward their baked values.
    pub mr_pull: f64,
    /// Weight of LPIPS-VGG between the rendered and the MV images (masked: pixels outside the
    /// mask are the MV image's own); 0 turns it off. Needs `lgaa weights lpips`.
    pub lpips_weight: f64,
    /// Views whose 2DGS mask has a lower IoU with the MV image's foreground are skipped.
    pub min_mask_iou: f64,
    /// A pixel is MV foreground when a channel differs from the background by at least this.
    pub foreground_threshold: f64,
    /// Threshold on the 2DGS alpha for the masks [paper].
    pub alpha_threshold: f64,
    /// Face size of the recovered environment's base cube (`light = "recover"`; a power of two
    /// from 32, its coarsest level is 1/4 of it).
    pub env_resolution: usize,
}

impl Default for RefineSettings {
    fn default() -> Self {
        RefineSettings {
            steps: 200,
            lr: 0.01,
            // In `lgaa bench mesh-light` it fit the MV images best and relit better than
            // `Uniform` (docs/mesh.md §9).
            light: RefineLight::Recover,
            tv_weight: 1e-4,
            mr_pull: 0.1,
            lpips_weight: 0.0,
            min_mask_iou: 0.8,
            foreground_threshold: 0.02,
            alpha_threshold: 0.5,
            env_resolution: 32,
        }
    }
}

impl RefineSettings {
    pub fn validate(&self) -> Result<()> {
        const WHAT: &str = "mesh config";
        let fields = [
            ("refine.lr", self.lr, false),
            ("refine.tv_weight", self.tv_weight, true),
            ("refine.mr_pull", self.mr_pull, true),
            ("refine.lpips_weight", self.lpips_weight, true),
        ];
        for (key, v, zero_ok) in fields {
            if !(v.is_finite() && (v > 0.0 || (zero_ok && v == 0.0))) {
                return Err(Error::arg(
                    WHAT,
                    format!("{key}: {v} is not a valid weight"),
                ));
            }
        }
        for (key, v) in [
            ("refine.min_mask_iou", self.min_mask_iou),
            ("refine.foreground_threshold", self.foreground_threshold),
            ("refine.alpha_threshold", self.alpha_threshold),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::arg(WHAT, format!("{key}: {v} is outside [0, 1]")));
            }
        }
        if !self.env_resolution.is_power_of_two() || !(32..=512).contains(&self.env_resolution) {
            return Err(Error::arg(
                WHAT,
                format!(
                    "refine.env_resolution: {} is not a power of two from 32 to 512",
                    self.env_resolution
                ),
            ));
        }
        if self.steps > 100_000 {
            return Err(Error::arg(
                WHAT,
                format!("refine.steps: {} is above 100000", self.steps),
            ));
        }
        Ok(())
    }
}

/// One MV image with its camera and the 2DGS alpha rendered from that camera.
#[derive(Clone, Debug)]
pub struct RefineTarget {
    pub camera: Camera,
    /// `[3, H, W]` sRGB values in [0, 1].
    pub image: Vec<f32>,
    /// `[H, W]` the 2DGS alpha.
    pub alpha: Vec<f32>,
    /// The MV image's background colour (sRGB).
    pub background: [f64; 3],
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RefineReport {
    pub steps: usize,
    pub light: Option<RefineLight>,
    /// Loss per step.
    pub loss: Vec<f64>,
    /// `(view, IoU)` of the views skipped by the mask guard.
    pub skipped_views: Vec<(usize, f64)>,
    /// IoU of each view's 2DGS mask with its MV foreground.
    pub mask_iou: Vec<f64>,
    /// Masked pixels over the views used.
    pub masked_pixels: usize,
    /// Texels the masked pixels sample (the only ones that may change).
    pub touched_texels: usize,
    /// With `light = "recover"`: the recovered environment's mean radiance (linear RGB).
    pub recovered_env_mean: Option<[f64; 3]>,
    pub s: f64,
}

/// The refined textures (same layout as the baked ones).
#[derive(Clone, Debug)]
pub struct Refined {
    pub albedo: RgbImage,
    pub mr: RgbImage,
    pub report: RefineReport,
}

fn check_target(v: usize, t: &RefineTarget) -> Result<()> {
    let hw = t.camera.width * t.camera.height;
    if t.image.len() != 3 * hw || t.alpha.len() != hw {
        return Err(Error::arg(
            "mesh refine",
            format!(
                "view {v}: image has {} values and alpha {}, the camera is {}×{} (expected {} and {hw})",
                t.image.len(),
                t.alpha.len(),
                t.camera.width,
                t.camera.height,
                3 * hw
            ),
        ));
    }
    if let Some(i) = t.image.iter().chain(&t.alpha).position(|x| !x.is_finite()) {
        return Err(Error::arg(
            "mesh refine",
            format!("view {v}: value {i} of the image or alpha is not finite"),
        ));
    }
    Ok(())
}

/// IoU of the 2DGS mask (alpha > threshold) with the MV image's foreground.
pub fn mask_iou(t: &RefineTarget, s: &RefineSettings) -> f64 {
    let hw = t.alpha.len();
    let (mut inter, mut union) = (0usize, 0usize);
    for i in 0..hw {
        let a = f64::from(t.alpha[i]) > s.alpha_threshold;
        let fg = (0..3).any(|c| {
            (f64::from(t.image[c * hw + i]) - t.background[c]).abs() >= s.foreground_threshold
        });
        inter += usize::from(a && fg);
        union += usize::from(a || fg);
    }
    if union == 0 {
        0.0
    } else {
        inter as f64 / union as f64
    }
}

/// The bilinear taps of coordinate `t` along an axis of `n` texels, as [`crate::raster::texture`]
/// takes them (clamped to the edge).
fn taps(t: f64, n: usize) -> [usize; 2] {
    let f0 = (t * n as f64 - 0.5).floor().clamp(-1.0, n as f64) as i64;
    let c = |i: i64| i.clamp(0, n as i64 - 1) as usize;
    [c(f0), c(f0 + 1)]
}

/// Textures as channel-planar f32 in [0, 1]: `[3, N, N]` sRGB albedo, and `[2, N, N]` roughness and
/// metallic.
fn planar(img: &RgbImage, channels: &[usize]) -> Vec<f32> {
    let hw = (img.width() * img.height()) as usize;
    let mut out = vec![0f32; channels.len() * hw];
    for (i, p) in img.pixels().enumerate() {
        for (k, &c) in channels.iter().enumerate() {
            out[k * hw + i] = f32::from(p.0[c]) / 255.0;
        }
    }
    out
}

fn logit(v: f32) -> f32 {
    let v = v.clamp(1e-4, 1.0 - 1e-4);
    (v / (1.0 - v)).ln()
}

/// `t₀ + touched·(σ(θ) − t₀)`.
fn held(theta: &Var, init: &Tensor, touched: &Tensor) -> Result<Var> {
    let t0 = Var::constant(init.clone());
    let m = Var::constant(touched.clone());
    t0.add(&theta.sigmoid()?.sub(&t0)?.broadcast_mul(&m)?)
}

/// L1 total variation of `[C, N, N]`, mean over the neighbour pairs.
fn total_variation(x: &Var) -> Result<Var> {
    let s = x.shape();
    let (h, w) = (s[1], s[2]);
    let dx = x.narrow(2, 1, w - 1)?.sub(&x.narrow(2, 0, w - 1)?)?;
    let dy = x.narrow(1, 1, h - 1)?.sub(&x.narrow(1, 0, h - 1)?)?;
    dx.abs()?.mean_all()?.add(&dy.abs()?.mean_all()?)
}

/// Refines `albedo` and `mr` (the baked textures) of the UV-mapped `mesh` (with unit `normals` per
/// vertex) against `targets` (see the module doc).
pub fn refine(
    mesh: &SplitMesh,
    normals: &[DVec3],
    albedo: &RgbImage,
    mr: &RgbImage,
    targets: &[RefineTarget],
    settings: &RefineSettings,
    mut tick: impl FnMut(usize, f64),
) -> Result<Refined> {
    const OP: &str = "mesh refine";
    settings.validate()?;
    let t0 = std::time::Instant::now();
    let n = albedo.width() as usize;
    if albedo.height() as usize != n || mr.width() as usize != n || mr.height() as usize != n {
        return Err(Error::arg(
            OP,
            format!(
                "textures are {}×{} (albedo) and {}×{} (mr): both must be one square size",
                albedo.width(),
                albedo.height(),
                mr.width(),
                mr.height()
            ),
        ));
    }
    if normals.len() != mesh.positions.len() || mesh.uvs.len() != mesh.positions.len() {
        return Err(Error::arg(
            OP,
            format!(
                "{} positions, {} uvs, {} normals: one of each per vertex",
                mesh.positions.len(),
                mesh.uvs.len(),
                normals.len()
            ),
        ));
    }
    if targets.is_empty() {
        return Err(Error::arg(OP, "no MV images to refine against"));
    }
    for (v, t) in targets.iter().enumerate() {
        check_target(v, t)?;
        let first = &targets[0].camera;
        if !t.camera.same_size(first) {
            return Err(Error::arg(
                OP,
                format!(
                    "MV images are {}×{} and {}×{} (view {v}): all must have one size",
                    first.width, first.height, t.camera.width, t.camera.height
                ),
            ));
        }
    }
    let mut report = RefineReport {
        light: Some(settings.light),
        ..RefineReport::default()
    };
    report.mask_iou = targets.iter().map(|t| mask_iou(t, settings)).collect();
    let used: Vec<usize> = (0..targets.len())
        .filter(|&v| {
            let ok = report.mask_iou[v] >= settings.min_mask_iou;
            if !ok {
                report.skipped_views.push((v, report.mask_iou[v]));
            }
            ok
        })
        .collect();
    let init_albedo = planar(albedo, &[0, 1, 2]);
    let init_mr = planar(mr, &[1, 2]);
    if used.is_empty() {
        report.s = t0.elapsed().as_secs_f64();
        return Ok(Refined {
            albedo: albedo.clone(),
            mr: mr.clone(),
            report,
        });
    }
    let cams: Vec<Camera> = used.iter().map(|&v| targets[v].camera).collect();
    let first = &cams[0];
    let (w, h, nv) = (first.width, first.height, cams.len());
    let hw = w * h;

    // The fixed geometry: rasterize once, then interpolate uv and normals per pixel.
    let flat = |v: &[DVec3]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f64>>();
    let nvert = mesh.positions.len();
    let positions = Tensor::from_vec(flat(&mesh.positions), &[nvert, 3])?;
    let rast = Arc::new(rasterize(&positions, &mesh.faces, &cams)?);
    let pos_var = Var::constant(positions);
    let per_pixel = |attr: Vec<f64>, c: usize| -> Result<Tensor> {
        let a = Var::constant(Tensor::from_vec(attr, &[nvert, c])?);
        let img = lgaa_autodiff::no_grad(|| interpolate(&a, &pos_var, &mesh.faces, &rast, &cams))?;
        Ok(img.value().clone())
    };
    let uv_attr: Vec<f64> = mesh.uvs.iter().flat_map(|u| [u.x, u.y]).collect();
    let uv_img = per_pixel(uv_attr, 2)?.to_dtype(DType::F32)?;
    let nrm_img = per_pixel(flat(normals), 3)?.to_vec::<f64>()?;

    // Masks, the touched texels, view directions, background-safe normals, targets.
    let uvs = uv_img.to_vec::<f32>()?;
    let mut mask = vec![0f32; nv * hw];
    let mut touched = vec![0f32; n * n];
    let mut view_dir = vec![0f32; nv * 3 * hw];
    let mut normal = vec![0f32; nv * 3 * hw];
    let mut target = vec![0f32; nv * 3 * hw];
    for (k, &v) in used.iter().enumerate() {
        let t = &targets[v];
        let cam = &cams[k];
        let o = cam.centre();
        for i in 0..hw {
            let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            let d = (o - cam.unproject(x, y, 1.0)).normalize();
            let covered = rast.tri_id[k * hw + i] >= 0;
            let nn = DVec3::from_array([0, 1, 2].map(|c| nrm_img[(k * 3 + c) * hw + i]));
            let nn = if covered && nn.length() > 1e-12 {
                nn
            } else {
                d
            };
            for c in 0..3 {
                view_dir[(k * 3 + c) * hw + i] = d[c] as f32;
                normal[(k * 3 + c) * hw + i] = nn[c] as f32;
                target[(k * 3 + c) * hw + i] = t.image[c * hw + i];
            }
            if covered && f64::from(t.alpha[i]) > settings.alpha_threshold {
                mask[k * hw + i] = 1.0;
                report.masked_pixels += 1;
                let (u, vv) = (uvs[(k * 2) * hw + i], uvs[(k * 2 + 1) * hw + i]);
                for ty in taps(f64::from(vv), n) {
                    for tx in taps(f64::from(u), n) {
                        touched[ty * n + tx] = 1.0;
                    }
                }
            }
        }
    }
    report.touched_texels = touched.iter().filter(|&&t| t > 0.0).count();
    if report.masked_pixels == 0 {
        report.s = t0.elapsed().as_secs_f64();
        return Ok(Refined {
            albedo: albedo.clone(),
            mr: mr.clone(),
            report,
        });
    }
    let f32t = |d: Vec<f32>, s: &[usize]| Tensor::from_vec(d, s);
    let touched_t = f32t(touched.clone(), &[1, n, n])?;
    let init_a = f32t(init_albedo.clone(), &[3, n, n])?;
    let init_m = f32t(init_mr.clone(), &[2, n, n])?;
    let mask_host = mask.clone();
    let mask_t = Var::constant(f32t(mask, &[nv, 1, h, w])?);
    let target_t = Var::constant(f32t(target, &[nv, 3, h, w])?);
    let uv_var = Var::constant(uv_img);
    let normal_var = Var::constant(f32t(normal, &[nv, 3, h, w])?);
    let view_var = Var::constant(f32t(view_dir, &[nv, 3, h, w])?);
    let count = report.masked_pixels as f64 * 3.0;
    let touched_count = report.touched_texels as f64 * 2.0;

    let fixed_env = match settings.light {
        RefineLight::Uniform => Some(uniform_white_env()?),
        RefineLight::None | RefineLight::Recover => None,
    };
    let env_opts = recover_env_options(settings.env_resolution);
    let builder = match settings.light {
        RefineLight::Recover => Some(lgaa_shading::EnvBuilder::cached(&env_opts)?),
        _ => None,
    };
    let se = settings.env_resolution;
    let mut theta_e = Tensor::zeros(&[6, se, se, 3], DType::F32, &Device::Cpu)?;
    let (mut me, mut ve) = (
        Tensor::zeros(theta_e.shape(), DType::F32, &Device::Cpu)?,
        Tensor::zeros(theta_e.shape(), DType::F32, &Device::Cpu)?,
    );
    let lut = lgaa_shading::BrdfLut::global();
    let lpips = if settings.lpips_weight > 0.0 {
        let path =
            lgaa_weights::default_weights_dir().join(lgaa_weights::lpips::Trunk::Vgg16.file_name());
        let net = lgaa_losses::lpips::Lpips::load(&path, lgaa_weights::lpips::Trunk::Vgg16)
            .map_err(|e| Error::arg(OP, format!("refine.lpips_weight > 0: {e}")))?;
        if w.min(h) < net.min_size() {
            return Err(Error::arg(
                OP,
                format!(
                    "refine.lpips_weight > 0: the MV images are {w}×{h}, LPIPS-VGG needs at least \
                     {0}×{0}",
                    net.min_size()
                ),
            ));
        }
        Some(net)
    } else {
        None
    };
    let unmask = Var::constant(f32t(
        mask_host.iter().map(|m| 1.0 - m).collect(),
        &[nv, 1, h, w],
    )?);
    let mut theta_a =
        Tensor::from_vec(init_albedo.iter().map(|&v| logit(v)).collect(), &[3, n, n])?;
    let mut theta_m = Tensor::from_vec(init_mr.iter().map(|&v| logit(v)).collect(), &[2, n, n])?;
    let zeros = |t: &Tensor| Tensor::zeros(t.shape(), DType::F32, &Device::Cpu);
    let (mut ma, mut va, mut mm, mut vm) = (
        zeros(&theta_a)?,
        zeros(&theta_a)?,
        zeros(&theta_m)?,
        zeros(&theta_m)?,
    );
    let forward = |pa: &Var, pm: &Var, pe: &Var| -> Result<Var> {
        let tex_a = held(pa, &init_a, &touched_t)?;
        let tex_m = held(pm, &init_m, &touched_t)?;
        let tex = Var::cat(&[&tex_a, &tex_m], 0)?; // [5, N, N]: albedo sRGB, roughness, metallic
        let s = texture(&tex, &uv_var)?; // [V, 5, H, W]
        let alb = s.narrow(1, 0, 3)?;
        let recovered = match &builder {
            Some(b) => Some(b.build(&pe.exp()?)?),
            None => None,
        };
        let rgb = match fixed_env.as_ref().or(recovered.as_ref()) {
            Some(env) => {
                let g = lgaa_shading::GBuffer {
                    albedo: lgaa_shading::srgb_decode(&alb)?,
                    roughness: s.narrow(1, 3, 1)?,
                    metallic: s.narrow(1, 4, 1)?,
                    normal: normal_var.clone(),
                    view_dir: view_var.clone(),
                    alpha: None,
                    occlusion: None,
                    indirect: None,
                };
                lgaa_shading::shade_srgb(&g, env, &lut, [0.0; 3])?
            }
            None => alb,
        };
        let diff = rgb.sub(&target_t)?.broadcast_mul(&mask_t)?;
        let mut loss = diff.mul(&diff)?.sum_all()?.scale(1.0 / count)?;
        if let Some(net) = &lpips {
            // Outside the mask the rendered image is the MV image itself, so no gradient leaves
            // the mask.
            let composed = rgb
                .broadcast_mul(&mask_t)?
                .add(&target_t.broadcast_mul(&unmask)?)?;
            loss = loss.add(
                &net.loss01(&composed, &target_t)?
                    .scale(settings.lpips_weight)?,
            )?;
        }
        if settings.tv_weight > 0.0 {
            loss = loss.add(&total_variation(&tex)?.scale(settings.tv_weight)?)?;
        }
        if settings.mr_pull > 0.0 {
            let d = tex_m.sub(&Var::constant(init_m.clone()))?;
            loss = loss.add(
                &d.mul(&d)?
                    .sum_all()?
                    .scale(settings.mr_pull / touched_count)?,
            )?;
        }
        Ok(loss)
    };
    for step in 1..=settings.steps {
        let pa = Var::param(theta_a.clone());
        let pm = Var::param(theta_m.clone());
        let pe = Var::param(theta_e.clone());
        let loss = forward(&pa, &pm, &pe)?;
        let lv = loss.value().to_vec_f64()?[0];
        if !lv.is_finite() {
            return Err(Error::arg(OP, format!("step {step}: the loss is {lv}")));
        }
        report.loss.push(lv);
        let grads = loss.backward()?;
        let s = AdamWStep {
            lr: settings.lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
            step: step as u64,
        };
        for (p, th, m, v) in [
            (&pa, &mut theta_a, &mut ma, &mut va),
            (&pm, &mut theta_m, &mut mm, &mut vm),
            (&pe, &mut theta_e, &mut me, &mut ve),
        ] {
            if let Some(g) = grads.get(p) {
                Tensor::adamw_(th, m, v, g, s)?;
            }
        }
        tick(step, lv);
    }
    report.steps = settings.steps;
    if settings.light == RefineLight::Recover {
        let e = theta_e.to_vec::<f32>()?;
        let k = (e.len() / 3) as f64;
        report.recovered_env_mean = Some([0, 1, 2].map(|c| {
            e.iter()
                .skip(c)
                .step_by(3)
                .map(|&x| f64::from(x.exp()))
                .sum::<f64>()
                / k
        }));
    }

    // Back to bytes; untouched texels are copied from the input so they are bit-identical.
    let byte = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    let fa = theta_a.to_vec::<f32>()?;
    let fm = theta_m.to_vec::<f32>()?;
    let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
    let mut out_a = albedo.clone();
    let mut out_m = mr.clone();
    let nn2 = n * n;
    for i in 0..nn2 {
        if touched[i] == 0.0 {
            continue;
        }
        let (x, y) = ((i % n) as u32, (i / n) as u32);
        out_a.put_pixel(
            x,
            y,
            image::Rgb([0, 1, 2].map(|c| byte(sig(fa[c * nn2 + i])))),
        );
        let p = out_m.get_pixel(x, y).0;
        out_m.put_pixel(
            x,
            y,
            image::Rgb([p[0], byte(sig(fm[i])), byte(sig(fm[nn2 + i]))]),
        );
    }
    report.s = t0.elapsed().as_secs_f64();
    Ok(Refined {
        albedo: out_a,
        mr: out_m,
        report,
    })
}

/// The recovered environment's preprocessing: base cube `size`², coarsest level `size/4`.
fn recover_env_options(size: usize) -> lgaa_shading::EnvOptions {
    lgaa_shading::EnvOptions {
        resolution: size,
        min_resolution: (size / 4).max(8),
        ..lgaa_shading::EnvOptions::default()
    }
}

/// A uniform white environment (radiance 1 everywhere), preprocessed at a small size: every
/// prefiltered level of a constant environment is the same constant.
pub fn uniform_white_env() -> Result<lgaa_shading::EnvLight> {
    let cube = lgaa_shading::CubeMap::from_fn(64, 3, |_, out| out.fill(1.0));
    lgaa_shading::EnvLight::from_cube(
        &cube,
        &lgaa_shading::EnvOptions {
            resolution: 64,
            min_resolution: 16,
            ..lgaa_shading::EnvOptions::default()
        },
    )
}
