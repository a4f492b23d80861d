//! Recovering the lighting of a dataset (the paper's preprocessing for stage 2, `lgaa prep-shading`).
//!
//! Per instance, an environment base cube and per-view occlusion `I_o` and indirect irradiance
//! `I_irr` images are optimised so that split-sum shading ([`lgaa_shading::shade_srgb`]) of
//! the **ground-truth** G-buffers reproduces the ground-truth RGB. Parameterisation: base cube
//! `exp(θ)` (radiance stays positive and spans orders of magnitude; θ starts at `ln 0.5`),
//! `I_o = sigmoid(o)` (starts at 0.047) and `I_irr = exp(ι)` (starts at 0.5), over the pixels with a
//! valid ground-truth normal only. Loss: the valid-normal-weighted MSE of the sRGB colours plus
//! `occlusion_weight · mean(I_o)`, which prefers the environment over per-pixel terms wherever the
//! environment can explain the image. AdamW without weight decay; the learning rate decays
//! linearly to a tenth; each step sees `batch_pixels` pixels (a fresh random subset, every pixel once
//! per pass).
//!
//! Output, in [`shading_dir`] of each instance: `env.safetensors` (`base`, `[6, S, S, 3]` f32
//! linear radiance, y-up cube of the z-up world as `lgaa_shading::Frame::ZUp`),
//! `NNNNN_occlusion.png` (8-bit) and `NNNNN_indirect.exr` (float RGB) at the preprocessing
//! resolution for every processed view (0 outside the object), and `result.json` (PSNR, settings),
//! written last, atomically: an instance with a `result.json` is done and skipped on the next run.
//! At the dataset root: `shading_report.jsonl` (one line per processed instance) and
//! `shading_selected.txt`, the instances at or above the PSNR threshold (the paper keeps ≥ 35 dB).

use std::path::{Path, PathBuf};

use lgaa_autodiff::Var;
use lgaa_data::gobjaverse::VIEWS_PER_OBJECT;
use lgaa_data::gobjaverse::{object_path, view_file, Object, View, ViewConfig, DUPLICATE_VIEWS};
use lgaa_data::image_ops::Image;
use lgaa_shading::{shade_srgb, BrdfLut, EnvBuilder, EnvOptions, Frame, GBuffer};
use lgaa_tensor::{safetensors, DType, Device, Error, Result, Tensor};

use crate::optim::{AdamW, AdamWConfig};

/// Settings of the recovery.
#[derive(Clone, Debug)]
pub struct PrepShadingConfig {
    /// Resolution the views are read at (square).
    pub resolution: usize,
    /// Face size of the optimised base cube.
    pub env_resolution: usize,
    /// Face size of the last mip / irradiance cube (`env_resolution / env_min_resolution` is a
    /// power of two ≥ 4).
    pub env_min_resolution: usize,
    pub steps: usize,
    /// Pixels per optimisation step (a fresh random subset each step, every pixel once per pass);
    /// 0 = all of them every step. The PSNR is always measured on all pixels.
    pub batch_pixels: usize,
    pub lr: f64,
    pub occlusion_weight: f64,
    /// Instances at or above this PSNR (dB) are selected for stage 2.
    pub threshold_db: f64,
    /// Views to use; empty = all 40 but the duplicates 24 and 39.
    pub views: Vec<usize>,
    /// Decode `_mr.png` as sRGB (see `ViewConfig::mr_srgb`).
    pub mr_srgb: bool,
    /// Redo instances that already have a `result.json`.
    pub force: bool,
}

impl Default for PrepShadingConfig {
    fn default() -> Self {
        PrepShadingConfig {
            resolution: 128,
            env_resolution: 64,
            env_min_resolution: 16,
            steps: 200,
            batch_pixels: 65536,
            lr: 0.05,
            occlusion_weight: 0.01,
            threshold_db: 35.0,
            views: vec![],
            mr_srgb: false,
            force: false,
        }
    }
}

impl PrepShadingConfig {
    fn check(&self) -> Result<()> {
        let bad =
            |field: &str, why: String| Err(Error::arg("prep-shading", format!("{field}: {why}")));
        if self.resolution == 0 {
            return bad("resolution", "must be positive".into());
        }
        if self.steps == 0 {
            return bad("steps", "must be positive".into());
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr", format!("must be a positive number, got {}", self.lr));
        }
        if !(self.occlusion_weight >= 0.0 && self.occlusion_weight.is_finite()) {
            return bad(
                "occlusion_weight",
                format!("must be ≥ 0, got {}", self.occlusion_weight),
            );
        }
        self.env_options().levels()?;
        if let Some(v) = self.views.iter().find(|&&v| v >= VIEWS_PER_OBJECT) {
            return bad("views", format!("view {v} is not in 0..{VIEWS_PER_OBJECT}"));
        }
        Ok(())
    }

    fn view_list(&self) -> Vec<usize> {
        if self.views.is_empty() {
            (0..VIEWS_PER_OBJECT)
                .filter(|v| !DUPLICATE_VIEWS.contains(v))
                .collect()
        } else {
            self.views.clone()
        }
    }

    fn env_options(&self) -> EnvOptions {
        EnvOptions {
            resolution: self.env_resolution,
            min_resolution: self.env_min_resolution,
            cutoff: 0.99,
            frame: Frame::ZUp,
            dtype: DType::F32,
        }
    }
}

/// Where the recovered lighting of instance `id` lives: inside the object folder
/// (`<root>/<id>/shading/`) for the folder layout, next to the tar (`<root>/<id>.shading/`) for the
/// tar layout.
pub fn shading_dir(root: &Path, id: &str) -> PathBuf {
    match object_path(root, id) {
        Some(p) if p.is_dir() => p.join("shading"),
        _ => root.join(format!("{id}.shading")),
    }
}

/// What one instance gave.
#[derive(Clone, Debug, PartialEq)]
pub struct InstanceResult {
    pub id: String,
    /// PSNR (dB) of the sRGB colours over the valid-normal pixels, before and after optimising.
    pub psnr_initial: f64,
    pub psnr: f64,
    /// PSNR after optimising with the occlusion switched off: how much the environment alone explains.
    pub psnr_env_only: f64,
    pub pixels: usize,
    pub seconds: f64,
}

impl InstanceResult {
    fn to_json(&self, cfg: &PrepShadingConfig, views: &[usize]) -> serde_json::Value {
        serde_json::json!({
            "id": self.id, "psnr": self.psnr, "psnr_initial": self.psnr_initial,
            "psnr_env_only": self.psnr_env_only,
            "pixels": self.pixels, "seconds": self.seconds, "steps": cfg.steps,
            "batch_pixels": cfg.batch_pixels,
            "resolution": cfg.resolution, "env_resolution": cfg.env_resolution,
            "env_min_resolution": cfg.env_min_resolution, "views": views,
        })
    }

    fn from_json(v: &serde_json::Value, path: &Path) -> Result<InstanceResult> {
        let num = |k: &str| {
            v.get(k).and_then(|x| x.as_f64()).ok_or_else(|| {
                Error::file(
                    path.display(),
                    format!("field `{k}` missing or not a number"),
                )
            })
        };
        Ok(InstanceResult {
            id: v
                .get("id")
                .and_then(|x| x.as_str())
                .ok_or_else(|| Error::file(path.display(), "field `id` missing"))?
                .to_string(),
            psnr: num("psnr")?,
            psnr_initial: num("psnr_initial")?,
            psnr_env_only: num("psnr_env_only")?,
            pixels: num("pixels")? as usize,
            seconds: num("seconds")?,
        })
    }
}

/// The recovered lighting of one instance, as read back for training.
pub struct RecoveredShading {
    /// `[6, S, S, 3]` linear radiance.
    pub base: Tensor,
    pub env_min_resolution: usize,
    /// Per processed view: (view index, occlusion `[1, H, W]`, indirect `[3, H, W]`).
    pub views: Vec<(usize, Image, Image)>,
}

/// The flattened ground truth of the valid pixels of all views, planar `[1, C, P, 1]`.
struct Pixels {
    albedo: Vec<f32>,
    metallic: Vec<f32>,
    roughness: Vec<f32>,
    normal: Vec<f32>,
    view: Vec<f32>,
    target: Vec<f32>,
    weight: Vec<f32>,
    /// (view slot, x, y) of each pixel.
    at: Vec<(usize, usize, usize)>,
}

fn gather(views: &[View]) -> Pixels {
    let mut p = Pixels {
        albedo: vec![],
        metallic: vec![],
        roughness: vec![],
        normal: vec![],
        view: vec![],
        target: vec![],
        weight: vec![],
        at: vec![],
    };
    let mut rows: [Vec<f32>; 9] = Default::default();
    for (slot, v) in views.iter().enumerate() {
        let (w, h) = (v.alpha.width, v.alpha.height);
        let o = v.camera.centre();
        for y in 0..h {
            for x in 0..w {
                let wn = v.normal_mask.get(x, y, 0);
                let a = v.alpha.get(x, y, 0);
                if wn <= 1e-3 || a <= 1e-3 {
                    continue;
                }
                let ray = (v.camera.unproject(x as f64 + 0.5, y as f64 + 0.5, 1.0) - o).normalize();
                for c in 0..3 {
                    rows[c].push(lgaa_shading::srgb::decode_f32(v.albedo.get(x, y, c)));
                    rows[3 + c].push(v.normal.get(x, y, c));
                    rows[6 + c].push(-ray[c] as f32);
                    p.target.push(v.rgb.get(x, y, c));
                }
                p.metallic.push(v.metallic.get(x, y, 0) / a);
                p.roughness.push(v.roughness.get(x, y, 0) / a);
                p.weight.push(wn);
                p.at.push((slot, x, y));
            }
        }
    }
    // target was pushed interleaved; make it planar like the others.
    let n = p.at.len();
    let mut planar = vec![0.0; 3 * n];
    for (i, px) in p.target.chunks(3).enumerate() {
        for c in 0..3 {
            planar[c * n + i] = px[c];
        }
    }
    p.target = planar;
    p.albedo = [&rows[0][..], &rows[1], &rows[2]].concat();
    p.normal = [&rows[3][..], &rows[4], &rows[5]].concat();
    p.view = [&rows[6][..], &rows[7], &rows[8]].concat();
    p
}

fn planar(data: &[f32], c: usize) -> Result<Var> {
    let n = data.len() / c;
    Ok(Var::constant(Tensor::from_vec(
        data.to_vec(),
        &[1, c, n, 1],
    )?))
}

fn psnr(mse: f64) -> f64 {
    10.0 * (1.0 / mse.max(1e-20)).log10()
}

/// Recovers the lighting of one instance (see the module docs) and writes it; returns the result.
pub fn prep_instance(
    root: &Path,
    id: &str,
    cfg: &PrepShadingConfig,
    progress: &mut dyn FnMut(usize),
) -> Result<InstanceResult> {
    cfg.check()?;
    let start = std::time::Instant::now();
    let views = cfg.view_list();
    let obj = Object::open(root, id, &views)?;
    let vc = ViewConfig {
        resolution: cfg.resolution,
        mr_srgb: cfg.mr_srgb,
    };
    let read: Vec<View> = views
        .iter()
        .map(|&v| obj.read_view(v, &vc))
        .collect::<Result<_>>()?;
    let px = gather(&read);
    let n = px.at.len();
    if n == 0 {
        return Err(Error::arg(
            "prep-shading",
            format!("{id}: no pixel with a valid normal in the chosen views"),
        ));
    }
    let builder = EnvBuilder::cached(&cfg.env_options())?;
    let lut = BrdfLut::global();
    let s = cfg.env_resolution;
    let g0 = GBuffer {
        albedo: planar(&px.albedo, 3)?,
        metallic: planar(&px.metallic, 1)?,
        roughness: planar(&px.roughness, 1)?,
        normal: planar(&px.normal, 3)?,
        view_dir: planar(&px.view, 3)?,
        alpha: None,
        occlusion: None,
        indirect: None,
    };
    let target = planar(&px.target, 3)?;
    let weight = Tensor::from_vec(px.weight.clone(), &[1, 1, n, 1])?;
    let mut params = vec![
        (
            "env".to_string(),
            Var::param(Tensor::full(
                0.5f64.ln(),
                &[6, s, s, 3],
                DType::F32,
                &Device::Cpu,
            )?),
        ),
        (
            "occlusion".to_string(),
            Var::param(Tensor::full(-3.0, &[1, 1, n, 1], DType::F32, &Device::Cpu)?),
        ),
        (
            "indirect".to_string(),
            Var::param(Tensor::full(
                0.5f64.ln(),
                &[1, 3, n, 1],
                DType::F32,
                &Device::Cpu,
            )?),
        ),
    ];
    let mut opt = AdamW::new(AdamWConfig {
        weight_decay: 0.0,
        ..AdamWConfig::default()
    });
    // Colour MSE and total loss under the current parameters, on the pixels `idx` (None: all).
    let evaluate = |params: &[(String, Var)],
                    with_occlusion: bool,
                    idx: Option<&Tensor>|
     -> Result<(Var, Var)> {
        let pick = |v: &Var| match idx {
            Some(i) => v.index_select(i, 2),
            None => Ok(v.clone()),
        };
        let env = builder.build(&params[0].1.exp()?)?;
        let occ = pick(&params[1].1)?.sigmoid()?;
        let base = GBuffer {
            albedo: pick(&g0.albedo)?,
            metallic: pick(&g0.metallic)?,
            roughness: pick(&g0.roughness)?,
            normal: pick(&g0.normal)?,
            view_dir: pick(&g0.view_dir)?,
            ..g0.clone()
        };
        let g = if with_occlusion {
            GBuffer {
                occlusion: Some(occ.clone()),
                indirect: Some(pick(&params[2].1)?.exp()?),
                ..base
            }
        } else {
            base
        };
        let pred = shade_srgb(&g, &env, &lut, [0.0; 3])?;
        let w = match idx {
            Some(i) => weight.index_select(i, 2)?,
            None => weight.clone(),
        };
        let colour = lgaa_losses::mse(&pred, &pick(&target)?, Some(&w))?;
        let total = colour.add(&occ.mean_all()?.scale(cfg.occlusion_weight)?)?;
        Ok((colour, total))
    };
    let mut psnr_initial = f64::NAN;
    let batch = if cfg.batch_pixels == 0 {
        n
    } else {
        cfg.batch_pixels.min(n)
    };
    let passes = n.div_ceil(batch);
    let mut order = vec![];
    for step in 0..cfg.steps {
        let idx = if batch == n {
            None
        } else {
            let (pass, chunk) = (step / passes, step % passes);
            if chunk == 0 {
                order = lgaa_data::dataset::epoch_order(n, 0x005a_d1e9, pass as u64);
            }
            let part: Vec<u32> = order[chunk * batch..((chunk + 1) * batch).min(n)]
                .iter()
                .map(|&i| i as u32)
                .collect();
            let len = part.len();
            Some(Tensor::from_vec(part, &[len])?)
        };
        if step == 0 {
            let (c, _) = lgaa_autodiff::no_grad(|| evaluate(&params, true, None))?;
            psnr_initial = psnr(c.value().to_scalar_f64()?);
        }
        let (colour, total) = evaluate(&params, true, idx.as_ref())?;
        let c = colour.value().to_scalar_f64()?;
        if !c.is_finite() {
            return Err(Error::arg(
                "prep-shading",
                format!("{id}: the colour loss became {c} at step {step}"),
            ));
        }
        let grads = total.backward()?;
        let lr = cfg.lr * (1.0 - 0.9 * step as f64 / cfg.steps as f64);
        opt.step(&mut params, &grads, lr)?;
        progress(step + 1);
    }
    let final_psnr = |with_occlusion| -> Result<f64> {
        let (colour, _) = lgaa_autodiff::no_grad(|| evaluate(&params, with_occlusion, None))?;
        Ok(psnr(colour.value().to_scalar_f64()?))
    };
    let result = InstanceResult {
        id: id.to_string(),
        psnr_initial,
        psnr: final_psnr(true)?,
        psnr_env_only: final_psnr(false)?,
        pixels: n,
        seconds: start.elapsed().as_secs_f64(),
    };
    write_instance(root, id, cfg, &views, &read, &px, &params, &result)?;
    Ok(result)
}

fn io(p: &Path, e: impl std::fmt::Display) -> Error {
    Error::file(p.display(), format!("cannot write: {e}"))
}

/// Writes `bytes` to `path` through a temporary file and a rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
}

#[allow(clippy::too_many_arguments)]
fn write_instance(
    root: &Path,
    id: &str,
    cfg: &PrepShadingConfig,
    views: &[usize],
    read: &[View],
    px: &Pixels,
    params: &[(String, Var)],
    result: &InstanceResult,
) -> Result<()> {
    let dir = shading_dir(root, id);
    std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
    // A stale result.json must not mark a half-rewritten instance as done.
    let result_path = dir.join("result.json");
    if result_path.exists() {
        std::fs::remove_file(&result_path).map_err(|e| io(&result_path, e))?;
    }
    let base = params[0].1.value().exp()?;
    let env_path = dir.join("env.safetensors");
    safetensors::save(&env_path, &[("base", &base)], &Default::default())?;
    let occ: Vec<f32> = params[1].1.value().sigmoid()?.to_vec::<f32>()?;
    let ind: Vec<f32> = params[2].1.value().exp()?.to_vec::<f32>()?;
    let n = px.at.len();
    let r = cfg.resolution;
    let mut occ_img = vec![vec![0u8; r * r]; views.len()];
    let mut ind_img = vec![vec![0f32; 3 * r * r]; views.len()];
    for (i, &(slot, x, y)) in px.at.iter().enumerate() {
        occ_img[slot][y * r + x] = (occ[i].clamp(0.0, 1.0) * 255.0).round() as u8;
        for c in 0..3 {
            ind_img[slot][3 * (y * r + x) + c] = ind[c * n + i];
        }
    }
    for (slot, &v) in views.iter().enumerate() {
        debug_assert_eq!(read[slot].index, v);
        let name = |suffix: &str| {
            let f = view_file(v, suffix);
            dir.join(f.rsplit('/').next().unwrap_or(&f))
        };
        let p = name("_occlusion.png");
        image::GrayImage::from_raw(r as u32, r as u32, std::mem::take(&mut occ_img[slot]))
            .expect("occlusion buffer size")
            .save(&p)
            .map_err(|e| io(&p, e))?;
        let p = name("_indirect.exr");
        image::DynamicImage::from(
            image::Rgb32FImage::from_raw(r as u32, r as u32, std::mem::take(&mut ind_img[slot]))
                .expect("indirect buffer size"),
        )
        .save_with_format(&p, image::ImageFormat::OpenExr)
        .map_err(|e| io(&p, e))?;
    }
    let json = serde_json::to_vec_pretty(&result.to_json(cfg, views)).expect("JSON of numbers");
    write_atomic(&result_path, &json)
}

/// The `result.json` of an instance, if it has been processed.
pub fn read_result(root: &Path, id: &str) -> Result<Option<InstanceResult>> {
    let p = shading_dir(root, id).join("result.json");
    if !p.exists() {
        return Ok(None);
    }
    let text =
        std::fs::read(&p).map_err(|e| Error::file(p.display(), format!("cannot read: {e}")))?;
    let v: serde_json::Value = serde_json::from_slice(&text)
        .map_err(|e| Error::file(p.display(), format!("invalid JSON: {e}")))?;
    InstanceResult::from_json(&v, &p).map(Some)
}

/// Reads the recovered lighting of instance `id` (for the stage-2 loss).
pub fn read_shading(root: &Path, id: &str) -> Result<RecoveredShading> {
    let dir = shading_dir(root, id);
    let rp = dir.join("result.json");
    let text = std::fs::read(&rp).map_err(|e| {
        Error::file(
            rp.display(),
            format!("cannot read ({e}); run `lgaa prep-shading` on this dataset first"),
        )
    })?;
    let meta: serde_json::Value = serde_json::from_slice(&text)
        .map_err(|e| Error::file(rp.display(), format!("invalid JSON: {e}")))?;
    let env_min_resolution = meta
        .get("env_min_resolution")
        .and_then(|v| v.as_u64())
        .ok_or_else(|| Error::file(rp.display(), "field `env_min_resolution` missing"))?
        as usize;
    let views: Vec<usize> = meta
        .get("views")
        .and_then(|v| v.as_array())
        .ok_or_else(|| Error::file(rp.display(), "field `views` missing"))?
        .iter()
        .map(|v| v.as_u64().map(|x| x as usize))
        .collect::<Option<_>>()
        .ok_or_else(|| Error::file(rp.display(), "field `views` must list view indices"))?;
    let env_path = dir.join("env.safetensors");
    let st = safetensors::load(&env_path)?;
    let base = st
        .get("base")
        .map_err(|_| Error::file(env_path.display(), "no tensor `base`"))?
        .to_dtype(DType::F32)?;
    let s = base.shape().to_vec();
    if s.len() != 4 || s[0] != 6 || s[1] != s[2] || s[3] != 3 {
        return Err(Error::file(
            env_path.display(),
            format!("`base` must be [6, S, S, 3], got {s:?}"),
        ));
    }
    let mut out = vec![];
    for v in views {
        let f = view_file(v, "");
        let stem = dir.join(f.rsplit('/').next().unwrap_or(&f));
        let load = |suffix: &str, channels: usize| -> Result<Image> {
            let p = PathBuf::from(format!("{}{suffix}", stem.display()));
            let img = image::open(&p)
                .map_err(|e| Error::file(p.display(), format!("cannot decode: {e}")))?;
            let (w, h) = (img.width() as usize, img.height() as usize);
            let data: Vec<f32> = if channels == 1 {
                img.to_luma32f().into_raw()
            } else {
                img.to_rgb32f().into_raw()
            };
            if data.iter().any(|x| !x.is_finite()) {
                return Err(Error::file(p.display(), "non-finite values"));
            }
            Ok(Image {
                width: w,
                height: h,
                channels,
                data,
            })
        };
        out.push((v, load("_occlusion.png", 1)?, load("_indirect.exr", 3)?));
    }
    Ok(RecoveredShading {
        base,
        env_min_resolution,
        views: out,
    })
}

/// What a dataset run gave.
#[derive(Clone, Debug, Default)]
pub struct PrepSummary {
    pub done: Vec<InstanceResult>,
    pub skipped: Vec<String>,
    pub failed: Vec<(String, String)>,
    pub selected: Vec<String>,
    pub selected_path: PathBuf,
}

/// Runs [`prep_instance`] over `ids`: instances with a `result.json` are skipped (unless
/// `cfg.force`), a failure is reported through `log` and the run goes on; `progress(id, steps done,
/// skipped)` follows the optimisation; writes
/// `shading_report.jsonl` and `shading_selected.txt` at `root`.
pub fn prep_dataset(
    root: &Path,
    ids: &[String],
    cfg: &PrepShadingConfig,
    log: &mut dyn FnMut(&str),
    progress: &mut dyn FnMut(&str, usize, bool),
) -> Result<PrepSummary> {
    cfg.check()?;
    let mut summary = PrepSummary::default();
    let mut report = String::new();
    let mut all = vec![];
    for id in ids {
        if !cfg.force {
            match read_result(root, id) {
                Ok(Some(r)) => {
                    summary.skipped.push(id.clone());
                    all.push(r);
                    progress(id, cfg.steps, true);
                    continue;
                }
                Ok(None) => {}
                Err(e) => log(&format!("{id}: redoing, unreadable result ({e})")),
            }
        }
        match prep_instance(root, id, cfg, &mut |s| progress(id, s, false)) {
            Ok(r) => {
                log(&format!(
                    "{id}: PSNR {:.2} dB (from {:.2} dB; environment alone {:.2} dB), {} pixels, {:.1} s",
                    r.psnr, r.psnr_initial, r.psnr_env_only, r.pixels, r.seconds
                ));
                report.push_str(&r.to_json(cfg, &cfg.view_list()).to_string());
                report.push('\n');
                all.push(r.clone());
                summary.done.push(r);
            }
            Err(e) => {
                log(&format!("{id}: failed: {e}"));
                summary.failed.push((id.clone(), e.to_string()));
            }
        }
    }
    if !report.is_empty() {
        use std::io::Write;
        let p = root.join("shading_report.jsonl");
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&p)
            .and_then(|mut f| f.write_all(report.as_bytes()))
            .map_err(|e| io(&p, e))?;
    }
    summary.selected = all
        .iter()
        .filter(|r| r.psnr >= cfg.threshold_db)
        .map(|r| r.id.clone())
        .collect();
    summary.selected_path = root.join("shading_selected.txt");
    let mut text = summary.selected.join("\n");
    text.push('\n');
    write_atomic(&summary.selected_path, text.as_bytes())?;
    Ok(summary)
}

/// A preprocessed, constant [`lgaa_shading::EnvLight`] from a recovered base cube.
pub fn env_from_base(base: &Tensor, min_resolution: usize) -> Result<lgaa_shading::EnvLight> {
    let opts = EnvOptions {
        resolution: base.shape()[1],
        min_resolution,
        cutoff: 0.99,
        frame: Frame::ZUp,
        dtype: DType::F32,
    };
    lgaa_autodiff::no_grad(|| EnvBuilder::new(&opts)?.build(&Var::constant(base.clone())))
}
